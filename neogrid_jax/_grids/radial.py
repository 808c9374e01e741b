"""Radial feeders: the network data the radial power flow and LinDistFlow read.

A [`neogrid_jax.Feeder`][] holds the tree (parent of each bus), the exact bus admittance
data of the non-slack buses (from which the exact AC power flow is solved), the branch
series impedances (from which LinDistFlow's sensitivities are formed), nominal net loads,
and the DER placement with its var limits.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float, Int

from .._checks import check_var_limits
from .base import AbstractFeeder
from .tree import levels, spanning_tree

# IEEE 33-bus defaults (CONVENTIONS.md section 2).
IEEE33_Q_MIN = -0.1
IEEE33_Q_MAX = 0.6
IEEE33_Q_HAT = 0.6


class Feeder(AbstractFeeder):
    """A radial distribution feeder rooted at the slack (substation) bus.

    Buses are numbered `0..N-1` without the slack, in pandapower bus order. Powers are in
    MW / MVAr, net load (consumption) positive; voltages in p.u.

    **Fields:**

    - `name`: a label.
    - `bus_names`: the pandapower bus index of each feeder bus.
    - `parent`: parent of each bus; `-1` for a bus fed directly by the slack.
    - `r`, `x`: series resistance / reactance (p.u. on `base_mva`) of the branch from
        `parent[i]` to bus `i`.
    - `y_diag`: diagonal of the bus admittance matrix restricted to non-slack buses
        (p.u.), including shunts, line charging and transformer magnetising branches.
    - `y_up`: `Y[i, parent(i)]` (or `Y[i, slack]` when `parent[i] == -1`).
    - `y_down`: `Y[parent(i), i]` (unused when `parent[i] == -1`).
    - `p_nom`, `q_nom`: nominal net loads (MW, MVAr).
    - `base_mva`: the per-unit power base.
    - `v0`: slack voltage magnitude (p.u.); `v0_angle`: its angle (radians).
    - `der_buses`: indices of the DER buses; `q_min`, `q_max`: VVO var limits per DER
        (MVAr, injection positive); `q_hat`: VVC var capacity per DER (MVAr).
    - `order`, `levels`: the breadth-first order of the buses and the offsets of each
        depth level in it (used by the linear-time tree sweeps).
    - `bus_kv`: each bus's nominal voltage (kV, line to line), where the source network
        gives it (pandapower's `vn_kv`), else empty. A label: it changes no result and no
        fingerprint.
    - `der_devices`: per DER, the field devices behind it as `(device, name, kva)`
        (pandapower: `("sgen.12", the sgen's name, its rating in kVA)`), where the reader
        knows them, else empty. A label like `bus_kv`.
    - `bus_labels`: each bus's name in the source network (pandapower's `net.bus.name`),
        where it has one, else empty. A label like `bus_kv`.
    """

    name: str = eqx.field(static=True)
    bus_names: tuple[int, ...] = eqx.field(static=True)
    parent: Int[Array, " n"]
    r: Float[Array, " n"]
    x: Float[Array, " n"]
    y_diag: Complex[Array, " n"]
    y_up: Complex[Array, " n"]
    y_down: Complex[Array, " n"]
    p_nom: Float[Array, " n"]
    q_nom: Float[Array, " n"]
    base_mva: float = eqx.field(static=True)
    v0: float = eqx.field(static=True)
    v0_angle: float = eqx.field(static=True)
    der_buses: Int[Array, " d"]
    q_min: Float[Array, " d"]
    q_max: Float[Array, " d"]
    q_hat: Float[Array, " d"]
    order: tuple[int, ...] = eqx.field(static=True)
    levels: tuple[int, ...] = eqx.field(static=True)
    parent_static: tuple[int, ...] = eqx.field(static=True)
    bus_kv: tuple[float, ...] = eqx.field(static=True, default=(), metadata={"digest": "omit"})
    bus_labels: tuple[str, ...] = eqx.field(static=True, default=(), metadata={"digest": "omit"})
    der_devices: tuple[tuple[tuple[str, str, float], ...], ...] = eqx.field(
        static=True, default=(), metadata={"digest": "omit"}
    )

    @property
    def n_bus(self) -> int:
        """Number of non-slack buses N."""
        return len(self.bus_names)

    @property
    def depth(self) -> int:
        """Number of depth levels of the tree."""
        return len(self.levels) - 1

    @property
    def R(self) -> Float[Array, "n n"]:
        """LinDistFlow sensitivity of voltage to active net load, p.u. per MW.

        `R[i, j]` is the resistance of the path shared by buses i and j from the slack,
        divided by `base_mva`.
        """
        return self._common_path(self.r)

    @property
    def X(self) -> Float[Array, "n n"]:
        """LinDistFlow sensitivity of voltage to reactive net load, p.u. per MVAr."""
        return self._common_path(self.x)

    def _common_path(self, z, rows=None) -> Float[Array, "m m"]:
        """`T diag(z) T^T / base_mva`: entry `(i, j)` sums the branch values `z` on the path
        that buses i and j share from the slack. With `rows`, among those buses only (in
        that order), from their rows of the path matrix: no `(N, N)` array."""
        t = jnp.asarray(_path_matrix(self.parent_static, rows))
        return (t * z) @ t.T / self.base_mva

    def former_fingerprints(self) -> tuple[str, ...]:
        """0.1.0's fingerprint of the same feeder (its defining arrays' bytes and the slack
        and base), kept for one release so that datasets, models and profiles saved by
        0.1.0 still load (see CHANGELOG.md)."""
        h = hashlib.sha256(self.name.encode())
        for a in (
            self.parent,
            self.r,
            self.x,
            self.y_diag,
            self.y_up,
            self.y_down,
            self.p_nom,
            self.q_nom,
            self.der_buses,
            self.q_min,
            self.q_max,
            self.q_hat,
        ):
            h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
        h.update(repr((self.base_mva, self.v0, self.v0_angle)).encode())
        return (h.hexdigest()[:16],)

    def summary(self) -> str:
        """A human-readable summary."""
        return (
            f"Feeder {self.name!r}: {self.n_bus} buses + slack, depth {self.depth}, "
            f"{self.n_der} DERs, base {self.base_mva:g} MVA, v0 = {self.v0:g} p.u., "
            f"load {float(np.sum(self.p_nom)):.4g} MW / {float(np.sum(self.q_nom)):.4g} MVAr"
        )


def _path_matrix(parent: Sequence[int], rows: Sequence[int] | None = None) -> np.ndarray:
    """T[i, k] = 1 if the branch into bus k lies on the path from the slack to bus i.

    The common-path impedance is then `T diag(z) T^T`. With `rows`, only those buses' rows
    of `T`, in that order (`(len(rows), n)`: the DER block without the `(n, n)` matrix).
    """
    parent = np.asarray(parent, dtype=np.int64)
    at = np.arange(parent.size) if rows is None else np.asarray(rows, dtype=np.int64)
    t = np.zeros((at.size, parent.size))
    row = np.arange(at.size)
    while row.size:  # every row one branch up at a time, to the slack
        t[row, at] = 1.0
        up = parent[at]
        row, at = row[up >= 0], up[up >= 0]
    return t


def radial_parents(n_total: int, slack: int, edges: list[tuple[int, int]], names) -> np.ndarray:
    """Each node's parent on the tree of `edges` rooted at `slack` (`-1` there); a
    `ValueError` naming the buses of a loop, or those not connected to the slack."""
    parent, loop = spanning_tree(n_total, edges, slack)
    if loop is not None:
        a, b = loop
        raise ValueError(
            f"The network is meshed: buses {names[a]} and {names[b]} close a loop. "
            "Only radial feeders are supported; open a switch or take a line out of "
            "service to make it radial."
        )
    unreached = [names[k] for k in range(n_total) if parent[k] == -2]
    if unreached:
        raise ValueError(
            f"Buses {unreached[:10]}{'...' if len(unreached) > 10 else ''} are not connected "
            "to the slack bus."
        )
    return parent


def check_der_buses(n: int, der_buses) -> np.ndarray:
    """DER bus indices, checked: in `[0, n)`, no duplicates."""
    der = np.asarray(der_buses, dtype=np.int64).reshape(-1)
    if der.size and (der.min() < 0 or der.max() >= n):
        raise ValueError(f"`der_buses` must be feeder bus indices in [0, {n}); got {der.tolist()}.")
    if len(set(der.tolist())) != der.size:
        raise ValueError(f"`der_buses` contains duplicates: {der.tolist()}.")
    return der


def _make_feeder(
    *,
    name,
    bus_names,
    parent,
    r,
    x,
    y_diag,
    y_up,
    y_down,
    p_nom,
    q_nom,
    base_mva,
    v0,
    v0_angle,
    der_buses,
    q_min,
    q_max,
    q_hat,
    bus_kv=(),
    bus_labels=(),
    der_devices=(),
) -> Feeder:
    parent = np.asarray(parent, dtype=np.int64)
    n = parent.size
    for label, a in (("r", r), ("x", x)):
        a = np.asarray(a)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"Branch impedances `{label}` must be finite.")
        if np.any(a < 0):
            raise ValueError(
                f"Branch impedances `{label}` must be non-negative; got a negative value."
            )
    if np.any(np.asarray(r) ** 2 + np.asarray(x) ** 2 == 0):
        raise ValueError("A branch has zero impedance (r = x = 0); merge its buses instead.")
    for label, a in (("y_diag", y_diag), ("y_up", y_up), ("y_down", y_down)):
        if not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"Admittance data `{label}` must be finite.")
    for label, a in (("p_nom", p_nom), ("q_nom", q_nom)):
        if np.asarray(a).shape != (n,) or not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"`{label}` must be a finite array of shape ({n},).")
    if not (np.isfinite(base_mva) and base_mva > 0):
        raise ValueError(f"`base_mva` must be positive, got {base_mva}.")
    if not (np.isfinite(v0) and v0 > 0):
        raise ValueError(f"`v0` must be positive, got {v0}.")
    der = check_der_buses(n, der_buses)
    qmin, qmax, qhat = check_var_limits(q_min, q_max, q_hat, der.size)
    bus_kv = tuple(float(v) for v in np.asarray(bus_kv, dtype=np.float64).ravel())
    bus_labels = tuple(str(v) for v in np.asarray(bus_labels).ravel())
    if bus_labels and len(bus_labels) != n:
        raise ValueError(f"`bus_labels` must hold one name per bus ({n}), got {len(bus_labels)}.")
    if bus_kv and len(bus_kv) != n:
        raise ValueError(
            f"`bus_kv` must hold one nominal voltage per bus ({n}), got {len(bus_kv)}."
        )
    der_devices = tuple(
        tuple((str(d), str(nm), float(kva)) for d, nm, kva in site) for site in der_devices
    )
    if der_devices and len(der_devices) != der.size:
        raise ValueError(
            f"`der_devices` must list the devices of each DER ({der.size}), got {len(der_devices)}."
        )
    order, ptr = levels(parent.tolist())
    return Feeder(
        name=str(name),
        bus_names=tuple(int(b) for b in bus_names),
        parent=jnp.asarray(parent),
        r=jnp.asarray(r, dtype=jnp.float64),
        x=jnp.asarray(x, dtype=jnp.float64),
        y_diag=jnp.asarray(y_diag, dtype=jnp.complex128),
        y_up=jnp.asarray(y_up, dtype=jnp.complex128),
        y_down=jnp.asarray(y_down, dtype=jnp.complex128),
        p_nom=jnp.asarray(p_nom, dtype=jnp.float64),
        q_nom=jnp.asarray(q_nom, dtype=jnp.float64),
        base_mva=float(base_mva),
        v0=float(v0),
        v0_angle=float(v0_angle),
        der_buses=jnp.asarray(der),
        q_min=jnp.asarray(qmin),
        q_max=jnp.asarray(qmax),
        q_hat=jnp.asarray(qhat),
        order=tuple(order),
        levels=tuple(ptr),
        parent_static=tuple(int(p) for p in parent),
        bus_kv=bus_kv,
        bus_labels=bus_labels,
        der_devices=der_devices,
    )


def radial_feeder(
    parent: Sequence[int],
    r: Sequence[float],
    x: Sequence[float],
    p_nom: Sequence[float],
    q_nom: Sequence[float],
    *,
    base_mva: float = 1.0,
    v0: float = 1.0,
    shunt: Sequence[complex] | None = None,
    der_buses: Sequence[int] | None = None,
    q_min: float | Sequence[float] = IEEE33_Q_MIN,
    q_max: float | Sequence[float] = IEEE33_Q_MAX,
    q_hat: float | Sequence[float] = IEEE33_Q_HAT,
    name: str = "radial",
) -> Feeder:
    """Build a feeder from a parent array and series branch impedances.

    **Arguments:**

    - `parent`: parent of each bus (`-1` = the slack); must describe a tree.
    - `r`, `x`: series impedance of the branch into each bus, p.u. on `base_mva`.
    - `p_nom`, `q_nom`: nominal net loads, MW / MVAr.
    - `base_mva`: power base; `v0`: slack voltage magnitude.
    - `shunt`: optional shunt admittance per bus (p.u.).
    - `der_buses`: DER bus indices (default: every bus).
    - `q_min`, `q_max`, `q_hat`: var limits per DER (scalars broadcast).
    - `name`: a label.

    **Returns:**

    A [`neogrid_jax.Feeder`][].
    """
    parent = np.asarray(parent, dtype=np.int64).reshape(-1)
    n = parent.size
    if n == 0:
        raise ValueError("`parent` must have at least one bus.")
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if r.shape != (n,) or x.shape != (n,):
        raise ValueError(f"`r` and `x` must have shape ({n},) like `parent`.")
    if np.any((parent < -1) | (parent >= n)):
        raise ValueError("`parent` entries must be -1 (the slack) or bus indices in [0, N).")
    names = list(range(n)) + ["slack"]
    edges = [(i, n if p < 0 else int(p)) for i, p in enumerate(parent)]
    if len({tuple(sorted(e)) for e in edges}) != len(edges) or any(a == b for a, b in edges):
        raise ValueError("`parent` must describe a tree: a bus cannot be its own parent.")
    radial_parents(n + 1, n, edges, names)
    for label, a in (("r", r), ("x", x)):
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"Branch impedances `{label}` must be finite and non-negative.")
    with np.errstate(divide="ignore", invalid="ignore"):
        y = 1.0 / (r + 1j * x)
    if not np.all(np.isfinite(y)):
        raise ValueError("A branch has zero impedance (r = x = 0).")
    y_diag = y.copy()
    for i, p in enumerate(parent):
        if p >= 0:
            y_diag[p] += y[i]
    if shunt is not None:
        y_diag = y_diag + np.asarray(shunt, dtype=np.complex128).reshape(n)
    return _make_feeder(
        name=name,
        bus_names=range(1, n + 1),
        parent=parent,
        r=r,
        x=x,
        y_diag=y_diag,
        y_up=-y,
        y_down=-y,
        p_nom=np.asarray(p_nom, dtype=np.float64).reshape(-1),
        q_nom=np.asarray(q_nom, dtype=np.float64).reshape(-1),
        base_mva=base_mva,
        v0=v0,
        v0_angle=0.0,
        der_buses=np.arange(n) if der_buses is None else der_buses,
        q_min=q_min,
        q_max=q_max,
        q_hat=q_hat,
    )
