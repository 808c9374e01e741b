"""The exact unbalanced power flow of a multiphase feeder, batched, jitted, differentiable.

Every node (bus.phase) is an unknown and the network equations are
`Y V = I_source + I_loads(V) + I_der(V)` with `Y` the admittance matrix without loads
(OpenDSS's own, the source as its Norton equivalent). The Z-bus fixed point
`V <- Y^{-1} (I_source + I_loads(V) + I_der(V))` needs no tree: meshed circuits and
delta-connected, ungrounded parts solve the same way. Loads follow OpenDSS's load models
exactly (constant PQ, Z, CVR exponential and constant |I|, with the reversion to an
impedance below `Vminpu` / above `Vmaxpu` and the interpolation down to `Vlowpu`); DERs
are constant-power single-phase injections. Gradients come from the implicit adjoint.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, ArrayLike, Bool, Complex, Float, Int

from ._fixed_point import RESULTS, AbstractFixedPointSolver, Anderson, fixed_point
from ._opendss import MultiphaseFeeder
from ._powerflow import chunked, physical_result


class MultiphaseSolution(eqx.Module):
    """The output of [`neogrid_jax.power_flow_3ph`][].

    **Fields:** `v` (complex node voltages, V), `v_pu` (|v| over each node's base, NaN where
    the scenario failed), `result` (a [`neogrid_jax.RESULTS`][] code per scenario),
    `steps`, `residual` (the last update, per unit).
    """

    v: Complex[Array, "*batch n"]
    v_pu: Float[Array, "*batch n"]
    result: RESULTS
    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]

    @property
    def converged(self) -> Bool[Array, "*batch"]:
        return self.result == RESULTS.successful


def _standard(fn):
    """Run `fn` with JAX's standard dtype promotion (complex voltages meet real bases)."""
    import functools

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_dtype_promotion("standard"):
            return fn(*args, **kwargs)

    return wrapped


@_standard
def load_currents(feeder: MultiphaseFeeder, v: Complex[Array, " n"],
                  scale: Float[Array, " l"]) -> Complex[Array, " n"]:  # fmt: skip
    """The current the loads inject into every node (A) at node voltages `v`.

    `scale` multiplies each load element's nominal power. The rules are OpenDSS's
    (`Load.pas`): with `Vm = |V_branch|`, `Vb` the branch's base and
    `Yeq = conj(S) / Vb^2`: below `vlow Vb` the current is `Yeq V`; up to `vmin Vb` an
    admittance interpolated so that the current's magnitude is linear in `Vm`; above
    `vmax Vb` the impedance `Yeq / vmax^2` (`Yeq / vmax` for constant |I|); in between
    the model itself.
    """
    s = feeder.load_s * scale[feeder.load_element]
    a, b = feeder.load_a, feeder.load_b
    vb = v[a] - jnp.where(b >= 0, v[jnp.maximum(b, 0)], 0.0)
    vm = jnp.abs(vb)
    base, model = feeder.load_vbase, feeder.load_model
    vmin, vmax, vlow = feeder.load_vmin, feeder.load_vmax, feeder.load_vlow
    yeq = jnp.conj(s) / base**2
    lo_v, v95 = vlow * base, vmin * base
    i_low = yeq * lo_v
    slope = jnp.where(model == 5, yeq * base - i_low, yeq / vmin**2 * v95 - i_low) / (v95 - lo_v)
    ratio = vm / base
    cw, cv = feeder.load_cvr[:, 0], feeder.load_cvr[:, 1]
    cvr = jnp.conj(s.real * jnp.where(cw != 1, ratio**cw, ratio) / vb) + jnp.where(
        cv == 2, 1j * yeq.imag * vb, jnp.conj(1j * s.imag * ratio**cv / vb)
    )
    inside = jnp.select(
        [model == 1, model == 4, model == 5],
        [jnp.conj(s / vb), cvr, jnp.conj(s / (vb / vm * base))],
        yeq * vb,
    )
    high = jnp.where(model == 5, yeq / vmax, yeq / vmax**2) * vb
    cur = jnp.where(vm <= lo_v, yeq * vb, jnp.where(
        vm <= v95, (i_low + slope * (vm - lo_v)) / vm * vb,
        jnp.where(vm > vmax * base, high, inside)))  # fmt: skip
    cur = jnp.where(model == 2, yeq * vb, cur)
    n = v.shape[-1]
    out = jnp.zeros(n, cur.dtype).at[a].add(-cur)
    return out.at[jnp.maximum(b, 0)].add(jnp.where(b >= 0, cur, 0.0))


@_standard
def der_currents(feeder: MultiphaseFeeder, v, p, q) -> Complex[Array, " n"]:
    """The current constant-power DER injections `p + j q` (MW, MVAr) put into the nodes."""
    d = feeder.der_nodes
    s = (p + 1j * q) * 1e6
    return jnp.zeros(v.shape[-1], v.dtype).at[d].add(jnp.conj(s / v[d]))


@_standard
def nodal_currents(v, p, q) -> Complex[Array, " n"]:
    """The current of constant-power net loads `p + j q` (MW, MVAr, consumption positive)
    drawn from every node to ground."""
    return -jnp.conj((p + 1j * q) * 1e6 / v)


class _BlockTree(eqx.Module):
    """`Y^{-1} b` for a radial multiphase network: a block LU of 3 x 3 bus blocks.

    Eliminating buses from the leaves to the source causes no fill-in on a tree: the
    factors take one pass per depth level, and each solve is two sweeps of batched 3 x 3
    products per level, linear in the number of buses. The bus tree (static) comes from
    [`neogrid_jax.from_opendss`][].
    """

    dinv: Complex[Array, "b 3 3"]  # inverse pivots, breadth-first order
    mult: Complex[Array, "b 3 3"]  # Y[parent, bus] @ dinv[bus]
    up: Complex[Array, "b 3 3"]  # Y[bus, parent]
    diag: Complex[Array, "b 3 3"]  # Y[bus, bus] (padded with identity)
    low: Complex[Array, "b 3 3"]  # Y[parent, bus]
    slot: tuple = eqx.field(static=True)  # node of each (bus, slot), -1 for padding
    parent_local: tuple = eqx.field(static=True)
    levels: tuple = eqx.field(static=True)

    def __init__(self, feeder: MultiphaseFeeder):
        if feeder.bus_tree is None:
            raise ValueError("The circuit's buses do not form a tree (meshed, or a bus with "
                             "more than 3 nodes): use method='dense'.")  # fmt: skip
        slot, parent = np.asarray(feeder.bus_tree[0]), np.asarray(feeder.bus_tree[1])
        levels = feeder.bus_tree[2]
        nb = slot.shape[0]
        y = feeder.y
        pad = jnp.asarray(slot < 0)
        idx = np.maximum(slot, 0)
        par = np.maximum(parent, 0)

        def gather(rows, cols):  # (nb, 3, 3) blocks y[slot[rows], slot[cols]], zero-padded
            blk = y[idx[rows][:, :, None], idx[cols][:, None, :]]
            return jnp.where(pad[rows][:, :, None] | pad[cols][:, None, :], 0.0, blk)

        everything = np.arange(nb)
        diag = gather(everything, everything) + jax.vmap(jnp.diag)(pad.astype(y.dtype))
        up = jnp.where(jnp.asarray(parent >= 0)[:, None, None], gather(everything, par), 0.0)
        low = jnp.where(jnp.asarray(parent >= 0)[:, None, None], gather(par, everything), 0.0)
        local = [np.asarray(parent[levels[d] : levels[d + 1]] - levels[d - 1])
                 for d in range(1, len(levels) - 1)]  # fmt: skip
        blocks = [diag[levels[k] : levels[k + 1]] for k in range(len(levels) - 1)]
        dinvs, mults = [None] * len(blocks), [None] * len(blocks)
        for k in reversed(range(len(blocks))):
            dinvs[k] = jnp.linalg.inv(blocks[k])
            sl = slice(levels[k], levels[k + 1])
            mults[k] = jnp.einsum("bij,bjk->bik", low[sl], dinvs[k])
            if k > 0:
                schur = jnp.einsum("bij,bjk->bik", mults[k], up[sl])
                blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                    schur, local[k - 1], num_segments=levels[k] - levels[k - 1]
                )
        self.dinv, self.mult, self.up = jnp.concatenate(dinvs), jnp.concatenate(mults), up
        self.diag, self.low = diag, low
        self.slot = tuple(tuple(int(x) for x in row) for row in slot)
        self.parent_local = tuple(tuple(int(x) for x in pl) for pl in local)
        self.levels = tuple(levels)

    def _to_buses(self, x):
        slot = np.asarray(self.slot)
        return jnp.where(jnp.asarray(slot >= 0), x[np.maximum(slot, 0)], 0.0)

    def _to_nodes(self, xb, n):
        flat = np.asarray(self.slot).reshape(-1)
        keep = np.nonzero(flat >= 0)[0]
        return jnp.zeros(n, xb.dtype).at[flat[keep]].set(xb.reshape(-1)[keep])

    def _parents(self):
        return np.concatenate([[0] * self.levels[1]] + [np.asarray(pl) + self.levels[d]
                              for d, pl in enumerate(self.parent_local)]).astype(np.int64)  # fmt: skip

    def matvec(self, x: Complex[Array, " n"]) -> Complex[Array, " n"]:
        """`Y x` from the unfactored blocks (exact: the tree holds every nonzero of `Y`)."""
        xb = self._to_buses(x)
        par = self._parents()
        out = jnp.einsum("bij,bj->bi", self.diag, xb) + jnp.einsum("bij,bj->bi", self.up, xb[par])
        out = out.at[par].add(jnp.einsum("bij,bj->bi", self.low, xb))
        return self._to_nodes(out, x.shape[-1])

    def __call__(self, rhs: Complex[Array, " n"], refine: int = 0) -> Complex[Array, " n"]:
        """`Y^{-1} rhs`, with `refine` steps of iterative refinement on the exact `Y`."""
        x = self._solve(rhs)
        for _ in range(refine):
            x = x + self._solve(rhs - self.matvec(x))
        return x

    def _solve(self, rhs):
        slot = np.asarray(self.slot)
        rb = self._to_buses(rhs)
        lv = self.levels
        blocks = [rb[lv[k] : lv[k + 1]] for k in range(len(lv) - 1)]
        for k in reversed(range(1, len(blocks))):
            sl = slice(lv[k], lv[k + 1])
            contrib = jnp.einsum("bij,bj->bi", self.mult[sl], blocks[k])
            blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                contrib, np.asarray(self.parent_local[k - 1]), num_segments=lv[k] - lv[k - 1]
            )
        xs = [jnp.einsum("bij,bj->bi", self.dinv[: lv[1]], blocks[0])]
        for k in range(1, len(blocks)):
            sl = slice(lv[k], lv[k + 1])
            par = xs[k - 1][np.asarray(self.parent_local[k - 1])]
            xs.append(jnp.einsum("bij,bj->bi", self.dinv[sl],
                                 blocks[k] - jnp.einsum("bij,bj->bi", self.up[sl], par)))  # fmt: skip
        del slot
        return self._to_nodes(jnp.concatenate(xs), rhs.shape[-1])


DENSE_MAX_NODES = 600


class ZBus3ph(eqx.Module):
    """One step `V <- Y^{-1} (I_source + I_loads(V) + I_der(V))` on per-unit real iterates.

    `method="dense"` multiplies by `Z = Y^{-1}` (any topology); `"tree"` solves with a
    block LU over the bus tree (radial circuits; linear in size); `"auto"` is dense up to
    600 nodes.
    """

    feeder: MultiphaseFeeder
    method: str = eqx.field(static=True)
    zblock: Float[Array, "2n 2n"] | None
    tree: _BlockTree | None

    @_standard
    def __init__(self, feeder: MultiphaseFeeder, method: str = "auto"):
        if method == "auto":
            method = "dense" if feeder.n_node <= DENSE_MAX_NODES else "tree"
        if method not in ("dense", "tree"):
            raise ValueError(f"`method` must be 'auto', 'dense' or 'tree'; got {method!r}.")
        self.feeder, self.method = feeder, method
        self.zblock = self.tree = None
        if method == "tree":
            self.tree = _BlockTree(feeder)
            return
        # In per unit of each node's base: x = V / v_base, and Z scaled to match.
        z = jnp.linalg.inv(feeder.y) / feeder.v_base[:, None]
        zr, zi = z.real, z.imag
        self.zblock = jnp.block([[zr.T, zi.T], [-zi.T, zr.T]])

    @_standard
    def start(self) -> Float[Array, " 2n"]:
        w = self.feeder.v_noload / self.feeder.v_base
        return jnp.concatenate([w.real, w.imag])

    @_standard
    def voltage(self, x) -> Complex[Array, " n"]:
        n = x.shape[0] // 2
        return jax.lax.complex(x[:n], x[n:]) * self.feeder.v_base

    @_standard
    def __call__(self, x, scale, der_p, der_q, net_p=None, net_q=None):
        f = self.feeder
        v = self.voltage(x)
        i = f.i_source + load_currents(f, v, scale) + der_currents(f, v, der_p, der_q)
        if net_p is not None:
            i = i + nodal_currents(v, net_p, net_q)
        if self.method == "tree":
            w = self.tree(i) / f.v_base
            return jnp.concatenate([w.real, w.imag])
        return jnp.concatenate([i.real, i.imag]) @ self.zblock


def _batch(x, name: str, shape_last: int, default: float, dtype):
    if x is None:
        return jnp.full((shape_last,), default, dtype)
    x = jnp.asarray(x)
    if x.shape[-1:] != (shape_last,) or x.ndim > 2:
        raise ValueError(
            f"`{name}` must have shape ({shape_last},) or (B, {shape_last}); got {x.shape}."
        )
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"`{name}` must be floating point, got {x.dtype}.")
    return x.astype(dtype)


@eqx.filter_jit
def power_flow_3ph(
    feeder: MultiphaseFeeder,
    load_scale: Float[ArrayLike, "*batch l"] | None = None,
    der_p: Float[ArrayLike, "*batch d"] | None = None,
    der_q: Float[ArrayLike, "*batch d"] | None = None,
    net_p: Float[ArrayLike, "*batch n"] | None = None,
    net_q: Float[ArrayLike, "*batch n"] | None = None,
    *,
    method: str = "auto",
    tol: float = 1e-12,
    max_steps: int = 100,
    solver: AbstractFixedPointSolver | None = None,
    chunk_size: int = 128,
    mesh: Mesh | None = None,
) -> MultiphaseSolution:
    """The exact unbalanced power flow, batched over scenarios.

    A scenario is one multiplier per load element (`load_scale`, applied to its P and
    Q; default 1), the DERs' injections (`der_p`, `der_q`, MW / MVAr per DER, injection
    positive; default 0), and optional constant-power net loads at every node (`net_p`,
    `net_q`, MW / MVAr per node to ground, consumption positive; the per-node vectors the
    surrogates and volt-var rules work on). Any of them may carry a leading batch axis
    `B`; the others broadcast.

    **Arguments:**

    - `feeder`: a [`neogrid_jax.MultiphaseFeeder`][] (see [`neogrid_jax.from_opendss`][]).
    - `load_scale`: `(L,)` or `(B, L)`; `der_p`, `der_q`: `(d,)` or `(B, d)`;
        `net_p`, `net_q`: `(N,)` or `(B, N)`.
    - `method`: `"dense"` (`Z = Y^{-1}`, any topology), `"tree"` (block LU over the bus
        tree: radial circuits, linear in size) or `"auto"` (dense up to 600 nodes).
    - `tol`: stop when no node voltage moves by more than `tol` per unit.
    - `max_steps`: iterations before a scenario is flagged `max_steps_reached`.
    - `solver`: the fixed-point solver (default Anderson, history 3).
    - `chunk_size`, `mesh`: scenarios solved together, and devices sharing the batch.

    **Returns:**

    A [`neogrid_jax.MultiphaseSolution`][]; failed scenarios are flagged and NaN.

    **Raises:**

    `ValueError` for inputs of the wrong shape or dtype, an unknown `method`, `"tree"` on
    a circuit that is not radial, or a non-positive `tol`.
    """
    if not isinstance(feeder, MultiphaseFeeder):
        raise ValueError(f"`feeder` must be a MultiphaseFeeder, got {type(feeder).__name__}.")
    if not (tol > 0):
        raise ValueError(f"`tol` must be positive, got {tol}.")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    scale = _batch(load_scale, "load_scale", feeder.n_load, 1.0, dtype)
    dp = _batch(der_p, "der_p", feeder.n_der, 0.0, dtype)
    dq = _batch(der_q, "der_q", feeder.n_der, 0.0, dtype)
    npq = _batch(net_p, "net_p", feeder.n_node, 0.0, dtype)
    nqq = _batch(net_q, "net_q", feeder.n_node, 0.0, dtype)
    batch = max(a.shape[0] if a.ndim == 2 else 0 for a in (scale, dp, dq, npq, nqq))
    zmap = ZBus3ph(feeder, method)
    solver = Anderson(history=3, rtol=0.0, atol=tol, max_steps=max_steps) if solver is None \
        else solver  # fmt: skip

    def one(s, p, q, np_, nq_):
        sol = fixed_point(lambda x, args: zmap(x, *args), zmap.start(), (s, p, q, np_, nq_),
                          solver=solver, throw=False)  # fmt: skip
        v = zmap.voltage(sol.value)
        with jax.numpy_dtype_promotion("standard"):
            v_pu = v / feeder.v_base
        return v, physical_result(sol.result, v_pu), sol.stats

    if batch:
        args = [jnp.broadcast_to(a, (batch, a.shape[-1])) for a in (scale, dp, dq, npq, nqq)]
        v, result, stats = chunked(one, mesh, chunk_size, *args)
    else:
        v, result, stats = one(scale, dp, dq, npq, nqq)
    ok = (result == RESULTS.successful)[..., None]
    with jax.numpy_dtype_promotion("standard"):
        v_pu = jnp.where(ok, jnp.abs(v) / feeder.v_base, jnp.nan)
        v = jnp.where(ok, v, jnp.nan)
    return MultiphaseSolution(v, v_pu, result, stats.steps, stats.residual)


def opendss_voltages(path, *, taps=None, load_scale=None, der=None, der_p=None, der_q=None,
                     tolerance: float = 1e-12) -> tuple[list[str], np.ndarray]:  # fmt: skip
    """OpenDSS's own snap solution of the same scenario, for cross-checks and benchmarks.

    Compiles `path`, sets the regulator `taps` (`(name, tap)` pairs, e.g. a feeder's
    `taps`), turns controls off, scales each load's kW and kvar, adds each DER as a
    single-phase constant-power load with negative power (Vminpu = Vlowpu = 0, Vmaxpu =
    1e3, so it never reverts to an impedance), and solves to `tolerance`.

    **Returns:**

    `(node_names, v)`: OpenDSS's node order and complex voltages (V).
    """
    from ._opendss import _compile, _engine

    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    for name, tap in taps or ():
        dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    dss.Text.Command = "set controlmode=off"
    dss.Text.Command = f"set tolerance={tolerance!r}"
    dss.Text.Command = "set maxiterations=500"
    if load_scale is not None:
        ld = c.Loads
        i, k = ld.First, 0
        while i:
            ld.kW, ld.kvar = ld.kW * float(load_scale[k]), ld.kvar * float(load_scale[k])
            i, k = ld.Next, k + 1
    for k, node in enumerate(der or ()):
        bus, ph = node.split(".")
        c.SetActiveBus(bus)
        kv = c.ActiveBus.kVBase
        dss.Text.Command = (
            f"new load.der_{k} bus1={bus}.{ph} phases=1 conn=wye model=1 kv={kv!r} "
            f"kw={-1e3 * float(der_p[k])!r} kvar={-1e3 * float(der_q[k])!r} "
            "vminpu=0 vlowpu=0 vmaxpu=1000"
        )
    c.Solution.Solve()
    if not c.Solution.Converged:
        raise RuntimeError("OpenDSS did not converge.")
    return [n.lower() for n in c.YNodeOrder], np.asarray(c.YNodeVarray).view(complex)


@eqx.filter_jit
def linear_model_3ph(feeder: MultiphaseFeeder):
    """`(v0, R, X)` of the fixed-point linearisation around the no-load voltages.

    Bernstein & Dall'Anese, "Linear power-flow models in multiphase distribution networks"
    (IEEE ISGT Europe 2017): the first Z-bus step from the no-load voltages `w`,
    `V ~ w + Z (I_loads(w) + I_net(w))`, with the current of a constant-power net load
    `s` at node `n` linearised as `-conj(s) / conj(w_n)`. Its magnitude, linearised in
    the net loads, is `|v| = v0 - R p - X q` per unit, `p`, `q` in MW / MVAr
    (consumption positive) at every node; `v0` includes the feeder's own loads at their
    nominal power.
    """
    with jax.numpy_dtype_promotion("standard"):
        w = feeder.v_noload
        z = jnp.linalg.inv(feeder.y)
        base = w + z @ load_currents(feeder, w, jnp.ones(feeder.n_load))
        unit = jnp.conj(base) / jnp.abs(base)
        k = unit[:, None] * z / jnp.conj(w)[None, :]
        v0 = jnp.abs(base) / feeder.v_base
        scale = 1e6 / feeder.v_base[:, None]
        return v0, scale * k.real, scale * k.imag


class MultiphaseLinear(eqx.Module):
    """The multiphase linear model `v = v0 - R p - X q` on per-node net loads (p.u.).

    It stands where LinDistFlow stands for single-phase feeders: built from the feeder
    alone ([`neogrid_jax.linear_model_3ph`][]: Bernstein & Dall'Anese's fixed-point
    linearisation).
    """

    v0: Float[Array, " n"]
    R: Float[Array, "n n"]
    X: Float[Array, "n n"]
    feeder_hash: str = eqx.field(static=True, default="")

    def __init__(self, feeder: MultiphaseFeeder | None = None, *, v0=None, R=None, X=None,
                 feeder_hash: str = ""):  # fmt: skip
        if feeder is not None:
            v0, R, X = linear_model_3ph(feeder)
            feeder_hash = feeder.fingerprint()
        if v0 is None or R is None or X is None:
            raise ValueError("MultiphaseLinear needs a `feeder` (or `v0`, `R` and `X`).")
        self.v0, self.R, self.X = jnp.asarray(v0), jnp.asarray(R), jnp.asarray(X)
        self.feeder_hash = feeder_hash

    @property
    def n_bus(self) -> int:
        return int(self.v0.shape[0])

    def __call__(self, p, q):
        p, q = jnp.asarray(p), jnp.asarray(q)
        if p.shape != q.shape or p.shape[-1] != self.n_bus:
            raise ValueError(f"`p` and `q` must have one shape (..., {self.n_bus}).")
        return self.v0 - p @ self.R.T - q @ self.X.T


class ExactMultiphase(eqx.Module):
    """The exact unbalanced power flow as a model `v = model(p, q)` on per-node net loads,
    like the surrogates (the feeder's own loads stay at nominal, with their models)."""

    feeder: MultiphaseFeeder

    @property
    def n_bus(self) -> int:
        return self.feeder.n_node

    def __call__(self, p, q):
        return power_flow_3ph(self.feeder, net_p=p, net_q=q).v_pu


def exact_voltages(feeder, p, q, *, mesh: Mesh | None = None):
    """`(v, converged)`: exact voltage magnitudes (p.u.) at per-node net loads `p`, `q`.

    The one entry the evaluations use for both kinds of feeder: the radial power flow of
    a [`neogrid_jax.Feeder`][], or the unbalanced one of a [`neogrid_jax.MultiphaseFeeder`][]
    (its own loads at nominal, `p`, `q` as constant-power net loads at every node).
    """
    from ._powerflow import power_flow

    if isinstance(feeder, MultiphaseFeeder):
        sol = power_flow_3ph(feeder, net_p=p, net_q=q, mesh=mesh)
        return sol.v_pu, sol.converged
    sol = power_flow(feeder, p, q, mesh=mesh)
    return sol.v, sol.converged
