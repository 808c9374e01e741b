"""Radial feeders: the network data every other module reads.

A [`neogrid_jax.Feeder`][] holds the tree (parent of each bus), the exact bus admittance
data of the non-slack buses (from which the exact AC power flow is solved), the branch
series impedances (from which LinDistFlow's sensitivities are formed), nominal net loads,
and the DER placement with its var limits.
"""

from __future__ import annotations

import copy
import hashlib
import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float, Int

# IEEE 33-bus defaults (CONVENTIONS.md section 2).
IEEE33_Q_MIN = -0.1
IEEE33_Q_MAX = 0.6
IEEE33_Q_HAT = 0.6
IEEE33_ALT_DER_BUSES = (4, 8, 12, 16, 18, 22, 25, 32)  # pandapower indices


class Feeder(eqx.Module):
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

    @property
    def n_bus(self) -> int:
        """Number of non-slack buses N."""
        return len(self.bus_names)

    @property
    def n_der(self) -> int:
        """Number of DER buses."""
        return int(self.der_buses.shape[0])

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
        t = jnp.asarray(_path_matrix(self.parent_static))
        return (t * self.r) @ t.T / self.base_mva

    @property
    def X(self) -> Float[Array, "n n"]:
        """LinDistFlow sensitivity of voltage to reactive net load, p.u. per MVAr."""
        t = jnp.asarray(_path_matrix(self.parent_static))
        return (t * self.x) @ t.T / self.base_mva

    def fingerprint(self) -> str:
        """A short hash of the feeder's data (topology, admittances, loads, DERs)."""
        h = hashlib.sha256()
        h.update(self.name.encode())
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
        return h.hexdigest()[:16]

    def summary(self) -> str:
        """A human-readable summary."""
        return (
            f"Feeder {self.name!r}: {self.n_bus} buses + slack, depth {self.depth}, "
            f"{self.n_der} DERs, base {self.base_mva:g} MVA, v0 = {self.v0:g} p.u., "
            f"load {float(np.sum(self.p_nom)):.4g} MW / {float(np.sum(self.q_nom)):.4g} MVAr"
        )


def _path_matrix(parent: Sequence[int]) -> np.ndarray:
    """T[i, k] = 1 if the branch into bus k lies on the path from the slack to bus i.

    The common-path impedance is then `T diag(z) T^T`.
    """
    n = len(parent)
    order, _ = _levels(parent)
    t = np.zeros((n, n))
    for i in order:  # parents before children
        if parent[i] >= 0:
            t[i] = t[parent[i]]
        t[i, i] = 1.0
    return t


def _levels(parent: Sequence[int]) -> tuple[list[int], list[int]]:
    n = len(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for i, p in enumerate(parent):
        (roots if p < 0 else children[p]).append(i)
    order, ptr, frontier = [], [0], roots
    while frontier:
        order.extend(frontier)
        ptr.append(len(order))
        frontier = [c for i in frontier for c in children[i]]
    return order, ptr


def _tree_from_edges(n_total: int, slack: int, edges: list[tuple[int, int]], names) -> np.ndarray:
    """Parent array (over all n_total nodes, slack's parent = -2) of a tree; errors otherwise."""
    adj: list[list[int]] = [[] for _ in range(n_total)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    parent = np.full(n_total, -3, dtype=np.int64)
    parent[slack] = -2
    stack = [slack]
    while stack:
        i = stack.pop()
        for j in adj[i]:
            if parent[j] == -3:
                parent[j] = i
                stack.append(j)
            elif j != parent[i]:
                # reached an already-visited node that is not our parent: a cycle
                raise ValueError(
                    f"The network is meshed: buses {names[i]} and {names[j]} close a loop. "
                    "Only radial feeders are supported; open a switch or take a line out of "
                    "service to make it radial."
                )
    unreached = [names[k] for k in range(n_total) if parent[k] == -3]
    if unreached:
        raise ValueError(
            f"Buses {unreached[:10]}{'...' if len(unreached) > 10 else ''} are not connected "
            "to the slack bus."
        )
    return parent


def check_positive(value, label: str) -> float:
    """`value` as a float; `ValueError` naming `label` unless it is a positive number."""
    try:
        ok = bool(np.isfinite(value) and value > 0)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"`{label}` must be a positive number, got {value!r}.")
    return float(value)


def _check_der(n: int, der_buses, q_min, q_max, q_hat):
    der = np.asarray(der_buses, dtype=np.int64).reshape(-1)
    if der.size and (der.min() < 0 or der.max() >= n):
        raise ValueError(f"`der_buses` must be feeder bus indices in [0, {n}); got {der.tolist()}.")
    if len(set(der.tolist())) != der.size:
        raise ValueError(f"`der_buses` contains duplicates: {der.tolist()}.")
    d = der.size

    def per_der(v, label):
        a = np.broadcast_to(np.asarray(v, dtype=np.float64), (d,)).copy()
        if not np.all(np.isfinite(a)):
            raise ValueError(f"`{label}` must be finite; got {a.tolist()}.")
        return a

    qmin, qmax, qhat = per_der(q_min, "q_min"), per_der(q_max, "q_max"), per_der(q_hat, "q_hat")
    if np.any(qmin > qmax):
        raise ValueError(
            f"Inverted var limits: `q_min` > `q_max` for DERs at {der[qmin > qmax].tolist()}."
        )
    if np.any(qhat < 0):
        raise ValueError("`q_hat` must be non-negative.")
    return der, qmin, qmax, qhat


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
    der, qmin, qmax, qhat = _check_der(n, der_buses, q_min, q_max, q_hat)
    order, ptr = _levels(parent.tolist())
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
    _tree_from_edges(n + 1, n, edges, names)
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


def _pandapower_ppc(net):
    """The full ppc pandapower builds for a power flow, and its bus lookup."""
    from pandapower.auxiliary import _add_ppc_options
    from pandapower.pd2ppc import _pd2ppc

    net = copy.deepcopy(net)
    net["_options"] = {}
    _add_ppc_options(
        net,
        calculate_voltage_angles=True,
        trafo_model="t",
        check_connectivity=False,
        mode="pf",
        switch_rx_ratio=2,
        init_vm_pu="flat",
        init_va_degree="flat",
        enforce_q_lims=False,
        enforce_p_lims=False,
        recycle=None,
        voltage_depend_loads=False,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ppc, _ = _pd2ppc(net)
    return ppc, net._pd2ppc_lookups["bus"]


_VOLTAGE_DEPENDENT = ("const_z_p_percent", "const_i_p_percent", "const_z_q_percent",
                      "const_i_q_percent", "const_z_percent", "const_i_percent")  # fmt: skip


def _check_supported(net) -> None:
    """Refuse what the radial single-slack constant-power model cannot represent."""
    n_slack = int(net.ext_grid.in_service.sum())
    if "slack" in net.gen and len(net.gen):
        n_slack += int((net.gen.slack & net.gen.in_service).sum())
    if n_slack != 1:
        raise ValueError(f"The network must have exactly one slack (ext_grid); found {n_slack}.")
    if len(net.gen) and bool(net.gen.in_service.any()):
        raise ValueError(
            "Voltage-controlled generators (net.gen) are not supported; model DERs as sgen."
        )
    if len(net.trafo3w) and bool(net.trafo3w.in_service.any()):
        raise ValueError("Three-winding transformers (net.trafo3w) are not supported.")
    for col in _VOLTAGE_DEPENDENT:
        if (
            col in net.load
            and len(net.load)
            and bool((net.load[col][net.load.in_service] != 0).any())
        ):
            raise ValueError(
                f"Voltage-dependent loads ({col} != 0) are not supported; use constant power."
            )
    for col in ("r_ohm_per_km", "x_ohm_per_km"):
        vals = net.line[col][net.line.in_service].to_numpy(dtype=float)
        if not np.all(np.isfinite(vals)) or np.any(vals < 0):
            raise ValueError(f"Line impedances `{col}` must be finite and non-negative.")


class _PandapowerImport(NamedTuple):
    """A radial pandapower network as feeder data, before the DERs are placed."""

    fields: dict  # the Feeder's network fields (see `_make_feeder`) without the DER ones
    bus_map: dict  # pandapower bus index -> feeder bus (fused buses share one)


def _kron_reduce_leaves(ydense, parent_all, aux, bus, used):
    """Eliminate auxiliary leaf buses (open line ends) exactly onto their neighbours."""
    from pandapower.pypower.idx_bus import PD, QD

    children_count = np.bincount(parent_all[parent_all >= 0], minlength=len(used))
    for i in aux:
        if children_count[i] != 0:
            raise ValueError(
                "Internal auxiliary buses with downstream buses are not supported "
                f"(ppc bus {used[i]})."
            )
        if abs(bus[used[i], PD]) + abs(bus[used[i], QD]) > 0:
            raise ValueError(f"Auxiliary ppc bus {used[i]} carries load; not supported.")
        p = parent_all[i]
        ydense[p, p] -= ydense[p, i] * ydense[i, p] / ydense[i, i]
    return ydense


def _series_impedance(y_up, y_down):
    """Series impedance of each branch for LinDistFlow, referred through any tap.

    For a line `Y[i,p] = Y[p,i] = -y`. A transformer with tap t and phase shift theta has
    `Y[i,p] Y[p,i] = y^2 / t^2`, and the phase cancels in that product:
    `z = 1 / sqrt(Y[i,p] Y[p,i])`; `-1 / Y[i,p]` alone would be z rotated by theta.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 1.0 / np.sqrt(y_up * y_down)
    if not np.all(np.isfinite(z)):
        raise ValueError("A branch has zero admittance (infinite impedance).")
    return np.abs(z.real), np.abs(z.imag)


def _import_pandapower(net) -> _PandapowerImport:
    """Read a radial pandapower network through the ppc pandapower builds for its solve."""
    from pandapower.pypower.idx_brch import BR_STATUS, F_BUS, T_BUS
    from pandapower.pypower.idx_bus import BUS_TYPE, NONE, PD, QD, REF, VA, VM
    from pandapower.pypower.makeYbus import makeYbus

    _check_supported(net)
    ppc, lookup = _pandapower_ppc(net)
    bus, branch = ppc["bus"], ppc["branch"]
    base_mva = float(ppc["baseMVA"])
    ppc_of_pp = {int(b): int(lookup[b]) for b in net.bus.index[net.bus.in_service].to_numpy()}
    active = sorted(set(ppc_of_pp.values()))
    slack_rows = [k for k in active if int(bus[k, BUS_TYPE]) == REF]
    if len(slack_rows) != 1:
        raise ValueError(f"Expected one slack bus in the network; found {len(slack_rows)}.")
    slack = slack_rows[0]
    pp_names: dict[int, int] = {}
    for b in sorted(ppc_of_pp):
        pp_names.setdefault(ppc_of_pp[b], b)
    names = {k: pp_names.get(k, f"internal-{k}") for k in range(bus.shape[0])}
    # Live branches: in service, between buses that are in service or auxiliary.
    f = branch[:, F_BUS].real.astype(np.int64)
    t = branch[:, T_BUS].real.astype(np.int64)
    known = set(lookup.tolist())
    alive = set(active) | {k for k in range(bus.shape[0])
                           if k not in known and int(bus[k, BUS_TYPE]) != NONE}  # fmt: skip
    keep = (branch[:, BR_STATUS].real > 0) & np.isin(f, sorted(alive)) & np.isin(t, sorted(alive))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ybus = makeYbus(base_mva, bus, branch[keep])[0].tocsr()
    if not np.all(np.isfinite(ybus.data)):
        raise ValueError("Branch impedances must be finite and nonzero.")
    used = sorted(set(f[keep].tolist()) | set(t[keep].tolist()) | set(active))
    idx = {k: i for i, k in enumerate(used)}
    edges = sorted({tuple(sorted((int(a), int(b)))) for a, b in zip(f[keep], t[keep]) if a != b})
    parent_all = _tree_from_edges(len(used), idx[slack], [(idx[a], idx[b]) for a, b in edges],
                                  [names[k] for k in used])  # fmt: skip
    aux = [i for i, k in enumerate(used) if k not in pp_names]
    ydense = _kron_reduce_leaves(ybus[np.ix_(used, used)].toarray(), parent_all, aux, bus, used)
    s_idx = idx[slack]
    real_nodes = [i for i in range(len(used)) if i not in set(aux) and i != s_idx]
    pos = {i: j for j, i in enumerate(real_nodes)}
    up_of = [s_idx if parent_all[i] == s_idx else parent_all[i] for i in real_nodes]
    y_up = np.array([ydense[i, u] for i, u in zip(real_nodes, up_of)])
    y_down = np.array([ydense[u, i] for i, u in zip(real_nodes, up_of)])
    r, x = _series_impedance(y_up, y_down)
    rows = [used[i] for i in real_nodes]
    fields = dict(
        bus_names=[pp_names[k] for k in rows],
        parent=np.array([-1 if u == s_idx else pos[u] for u in up_of], dtype=np.int64),
        r=r, x=x, y_diag=np.array([ydense[i, i] for i in real_nodes]), y_up=y_up,
        y_down=y_down, p_nom=bus[rows, PD].real.astype(np.float64),
        q_nom=bus[rows, QD].real.astype(np.float64), base_mva=base_mva,
        v0=float(bus[slack, VM].real), v0_angle=float(np.deg2rad(bus[slack, VA].real)),
    )  # fmt: skip
    bus_map = {b: pos[idx[k]] for b, k in ppc_of_pp.items() if k in idx and idx[k] in pos}
    return _PandapowerImport(fields, bus_map)


def _place_ders(imp: _PandapowerImport, der_buses) -> list[int]:
    if der_buses is None:
        p_nom, q_nom = imp.fields["p_nom"], imp.fields["q_nom"]
        return [i for i in range(p_nom.size) if p_nom[i] != 0 or q_nom[i] != 0]
    unknown = [b for b in der_buses if int(b) not in imp.bus_map]
    if unknown:
        raise ValueError(
            f"`der_buses` {unknown} are not non-slack, in-service buses of the network."
        )
    return [imp.bus_map[int(b)] for b in der_buses]


def _default_name(net) -> str:
    name = getattr(net, "name", None)
    return name if isinstance(name, str) and name else "pandapower"


def pandapower_bus_map(net, feeder: Feeder) -> dict[int, int]:
    """pandapower bus index -> feeder bus index, for every bus the feeder holds.

    Buses fused by closed bus-bus switches map to one feeder bus; the slack bus and
    out-of-service buses are absent.

    **Raises:**

    `ValueError` if `feeder` was not built from `net`.
    """
    imp = _import_pandapower(net)
    if tuple(imp.fields["bus_names"]) != tuple(feeder.bus_names):
        raise ValueError(f"`feeder` {feeder.name!r} was not built from this network.")
    return imp.bus_map


def from_pandapower(
    net,
    *,
    der_buses: Sequence[int] | None = None,
    q_min: float | Sequence[float] = IEEE33_Q_MIN,
    q_max: float | Sequence[float] = IEEE33_Q_MAX,
    q_hat: float | Sequence[float] = IEEE33_Q_HAT,
    name: str | None = None,
) -> Feeder:
    """Build a feeder from a radial pandapower network.

    Reads the per-unit branch and bus data pandapower itself builds for its power flow
    (lines with charging, two-winding transformers with taps and magnetising branches,
    shunts, bus-bus switches); out-of-service elements and open switches are left out.
    Nominal net loads are pandapower's aggregated bus demand (loads minus static
    generators plus storage, with their scaling).

    **Arguments:**

    - `net`: a pandapower network with exactly one slack (`ext_grid`) and a radial
        topology.
    - `der_buses`: pandapower bus indices hosting DERs (default: every bus with a
        nonzero nominal load).
    - `q_min`, `q_max`, `q_hat`: var limits per DER, MVAr (scalars broadcast).
    - `name`: a label (default: `net.name` or "pandapower").

    **Returns:**

    A [`neogrid_jax.Feeder`][].

    **Raises:**

    `ValueError` for a meshed network, more than one slack, voltage-controlled generators,
    a bus not connected to the slack, unknown DER buses, inverted var limits, non-finite or
    negative impedances.
    """
    imp = _import_pandapower(net)
    return _make_feeder(name=name or _default_name(net), **imp.fields,
                        der_buses=_place_ders(imp, der_buses), q_min=q_min, q_max=q_max,
                        q_hat=q_hat)  # fmt: skip


def ieee33(
    *,
    der_buses: Sequence[int] | str | None = None,
    q_min: float | Sequence[float] = IEEE33_Q_MIN,
    q_max: float | Sequence[float] = IEEE33_Q_MAX,
    q_hat: float | Sequence[float] = IEEE33_Q_HAT,
) -> Feeder:
    """The IEEE 33-bus feeder (Baran & Wu 1989; pandapower `case33bw`).

    **Arguments:**

    - `der_buses`: pandapower bus indices of the DERs; default every load bus (all 32);
        `"paper8"` for the alternative placement at paper buses
        {5, 9, 13, 17, 19, 23, 26, 33}.
    - `q_min`, `q_max`: VVO var limits per DER (default -0.1, +0.6 MVAr).
    - `q_hat`: VVC var capacity per DER (default 0.6 MVAr).

    **Returns:**

    A [`neogrid_jax.Feeder`][] with 32 buses.
    """
    import pandapower.networks as pn

    if isinstance(der_buses, str):
        if der_buses != "paper8":
            raise ValueError(f"Unknown DER placement {der_buses!r}; use 'paper8' or a list.")
        der_buses = IEEE33_ALT_DER_BUSES
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = pn.case33bw()
    return from_pandapower(
        net, der_buses=der_buses, q_min=q_min, q_max=q_max, q_hat=q_hat, name="ieee33"
    )


# Var capacity per MVA of DER-bus load: IEEE 33's 0.6 MVAr per DER over its mean bus
# apparent load, 0.142142 MVA (so `load_scaled_limits` gives IEEE 33 its paper limits on
# average).
IEEE33_MEAN_BUS_MVA = 0.14214206199367133
VAR_PER_LOAD_MVA = IEEE33_Q_HAT / IEEE33_MEAN_BUS_MVA
CIGRE_MV_DER_BUSES = (3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14)
CIGRE_LV_DER_BUSES = (12, 16, 17, 18, 19, 22, 35, 36, 37, 40, 41, 42, 43)


def der_load_scale(feeder: Feeder) -> np.ndarray:
    """Per bus: the DER bus's nominal apparent load over IEEE 33's mean (0 off the DERs).

    **Returns:**

    A numpy array of shape `(N,)`; `|p_nom + j q_nom| / 0.142142 MVA` at DER buses.
    """
    if not isinstance(feeder, Feeder):
        raise ValueError(f"`feeder` must be a Feeder, got {type(feeder).__name__}.")
    s = np.abs(np.asarray(feeder.p_nom) + 1j * np.asarray(feeder.q_nom)) / IEEE33_MEAN_BUS_MVA
    out = np.zeros(feeder.n_bus)
    der = np.asarray(feeder.der_buses)
    out[der] = s[der]
    return out


def load_scaled_limits(
    net, der_buses: Sequence[int], *, var_ratio: float = VAR_PER_LOAD_MVA, name: str
) -> Feeder:
    """A feeder from pandapower with DER var limits proportional to each DER bus's load.

    Per DER at a bus of nominal apparent load `|S|` (MVA): `q_hat = q_max = var_ratio |S|`
    and `q_min = -q_hat / 6`, the IEEE 33 defaults' shape (-0.1 / +0.6 MVAr) and, with the
    default `var_ratio = 0.6 / 0.142142 = 4.22` MVAr per MVA, their size on average.

    **Arguments:**

    - `net`: a radial pandapower network (see [`neogrid_jax.from_pandapower`][]).
    - `der_buses`: pandapower bus indices of the DERs; each must carry a nonzero load.
    - `var_ratio`: MVAr of var capacity per MVA of the bus's nominal load.
    - `name`: the feeder's label.

    **Returns:**

    A [`neogrid_jax.Feeder`][].
    """
    check_positive(var_ratio, "var_ratio")
    imp = _import_pandapower(net)
    der = np.asarray(_place_ders(imp, der_buses), dtype=np.int64)
    s = np.abs(imp.fields["p_nom"] + 1j * imp.fields["q_nom"])[der]
    if np.any(s == 0):
        bad = [imp.fields["bus_names"][i] for i in der[s == 0]]
        raise ValueError(f"`der_buses` {bad} carry no load; their var limits would be zero.")
    q_hat = var_ratio * s
    return _make_feeder(name=name, **imp.fields, der_buses=der, q_min=-q_hat / 6, q_max=q_hat,
                        q_hat=q_hat)  # fmt: skip


def cigre_mv(*, var_ratio: float = VAR_PER_LOAD_MVA) -> Feeder:
    """The CIGRE MV benchmark feeder (pandapower `create_cigre_network_mv`, no DER).

    14 buses behind two 110/20 kV transformers, switches S1-S3 open as shipped (radial).
    DERs at the 11 customer load buses 3-11, 13, 14 (pandapower indices); buses 1 and
    12, whose 20 MW loads stand for the rest of the substation, carry none. Var limits
    scale with each DER bus's load ([`neogrid_jax.load_scaled_limits`][]).
    """
    import pandapower.networks as pn

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = pn.create_cigre_network_mv(with_der=False)
    return load_scaled_limits(net, CIGRE_MV_DER_BUSES, var_ratio=var_ratio, name="cigre-mv")


def cigre_lv(*, var_ratio: float = VAR_PER_LOAD_MVA) -> Feeder:
    """The CIGRE LV benchmark network (pandapower `create_cigre_network_lv`).

    40 buses: residential, industrial and commercial 0.4 kV feeders behind three
    20/0.4 kV transformers. DERs at the 13 customer buses (pandapower indices 12, 16-19,
    22, 35-37, 40-43); the transformer busbars R1 and C1, whose loads aggregate other
    customers, carry none. Var limits scale with each DER bus's load
    ([`neogrid_jax.load_scaled_limits`][]).
    """
    import pandapower.networks as pn

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = pn.create_cigre_network_lv()
    return load_scaled_limits(net, CIGRE_LV_DER_BUSES, var_ratio=var_ratio, name="cigre-lv")


class FeederSpec(NamedTuple):
    """A named feeder of `neogrid reproduce` / `neogrid powerflow`.

    **Fields:** `build` (returns the [`neogrid_jax.Feeder`][]), `description`,
    `paper` (compare the tables with the paper's), `scaled_perturbation` (dataset 1's
    reactive perturbation is scaled per DER bus by [`neogrid_jax.der_load_scale`][] and
    zero elsewhere, instead of the paper's uniform -0.8..0.2 MVAr on every bus), and
    `bus_offset` (added to pandapower bus indices in plots: 1 gives the paper's numbering).
    """

    build: Callable[[], Feeder]
    description: str
    paper: bool
    scaled_perturbation: bool
    bus_offset: int


FEEDERS: dict[str, FeederSpec] = {
    "ieee33": FeederSpec(ieee33, "IEEE 33-bus (case33bw), a DER at each of the 32 load buses",
                         True, False, 1),
    "ieee33-paper8": FeederSpec(lambda: ieee33(der_buses="paper8"),
                                "IEEE 33-bus with 8 DERs at paper buses 5, 9, 13, 17, 19, 23, "
                                "26, 33", True, False, 1),
    "cigre-mv": FeederSpec(cigre_mv, "CIGRE MV (14 buses, 20 kV), 11 DERs at the customer "
                           "load buses, var limits scaled to load", False, True, 0),
    "cigre-lv": FeederSpec(cigre_lv, "CIGRE LV (40 buses, 0.4 kV, three transformers), 13 "
                           "DERs at the customer buses, var limits scaled to load",
                           False, True, 0),
}  # fmt: skip


SIMBENCH_PREFIX = "simbench:"
OPENDSS_PREFIX = "opendss:"
MULTIPHASE_NAMES = ("ieee13", "ieee34", "ieee37", "ieee123")  # packaged OpenDSS circuits


def feeder_by_name(name: str):
    """Build a named feeder: `"ieee33"`, `"ieee33-paper8"`, `"cigre-mv"`, `"cigre-lv"`,
    `"simbench:CODE"` for a SimBench grid (see [`neogrid_jax.simbench`][]), one of the
    packaged multiphase IEEE feeders `"ieee13"`, `"ieee34"`, `"ieee37"`, `"ieee123"`, or
    `"opendss:PATH"` for any OpenDSS circuit (see [`neogrid_jax.from_opendss`][]).

    **Raises:**

    `ValueError` naming the known feeders for an unknown `name`.
    """
    if isinstance(name, str) and name.startswith(SIMBENCH_PREFIX):
        from ._profiles import simbench

        return simbench(name[len(SIMBENCH_PREFIX) :])[0]
    if isinstance(name, str) and (name in MULTIPHASE_NAMES or name.startswith(OPENDSS_PREFIX)):
        from ._opendss import circuit_path, from_opendss

        if name in MULTIPHASE_NAMES:
            return from_opendss(circuit_path(name), name=name)
        return from_opendss(name[len(OPENDSS_PREFIX) :])
    if name not in FEEDERS:
        raise ValueError(
            f"Unknown feeder {name!r}; known feeders: {', '.join(FEEDERS)}, "
            f"{', '.join(MULTIPHASE_NAMES)}, {SIMBENCH_PREFIX}CODE for a SimBench grid or "
            f"{OPENDSS_PREFIX}PATH for an OpenDSS circuit."
        )
    return FEEDERS[name].build()
