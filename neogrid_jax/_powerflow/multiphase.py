"""The exact unbalanced power flow of a multiphase feeder, batched, jitted, differentiable.

Every node (bus.phase) is an unknown and the network equations are
`Y V = I_source + I_loads(V) + I_der(V)` with `Y` the admittance matrix without loads
(OpenDSS's own, the source as its Norton equivalent). The Z-bus fixed point
`V <- Y^{-1} (I_source + I_loads(V) + I_der(V))` needs no tree: meshed circuits and
delta-connected, ungrounded parts solve the same way. Loads follow OpenDSS's load models
exactly (constant PQ, Z, CVR exponential and constant |I|, with the reversion to an
impedance below `Vminpu` / above `Vmaxpu` and the interpolation down to `Vlowpu`); DERs
are constant-power single-phase injections; net loads are constant power at the ports.
Gradients come from the implicit adjoint.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, ArrayLike, Bool, Complex, Float, Int

from .._checks import check_batch, check_tol, common_batch
from .._errors import deprecated
from .._fixed_point import (
    RESULTS,
    AbstractFixedPointSolver,
    Anderson,
    Picard,
    ResultCoded,
    fixed_point,
)
from .._grids.multiphase import MultiphaseFeeder, load_change
from .._grids.tree import BlockTree
from .._sharding import chunked
from .base import (
    AbstractPowerFlowMap,
    ExactPowerFlow,
    exact_power_flow,
    physical_result,
    power_flow_map,
)
from .radial import resolve_method

DENSE_MAX_NODES = 2000
UNIQUE_RTOL = 1e-8  # port voltages further apart than this are another solution


class MultiphaseSolution(ResultCoded, eqx.Module):
    """The output of [`neogrid_jax.power_flow_3ph`][].

    **Fields:**

    - `v`: each port's voltage magnitude over its base (p.u.): the per-port vector the
        surrogates and rules work on, as every solution's `v` is.
    - `v_node`: each node's |V| over its base (p.u.).
    - `voltage`: the complex node voltages (V).
    - `result`: a [`neogrid_jax.RESULTS`][] code per scenario; the voltages are NaN where
        it is not `successful`.
    - `steps`, `residual`: iterations and the last update (per unit) per scenario.
    - `ambiguous`: with `check_unique=True`, a second start landed on another solution of
        the same equations; always False otherwise.

    `v_pu` and `v_port` are the deprecated old names of `v_node` and `v`.
    """

    v: Float[Array, "*batch k"]
    v_node: Float[Array, "*batch n"]
    voltage: Complex[Array, "*batch n"]
    result: RESULTS
    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]
    ambiguous: Bool[Array, "*batch"]

    @property
    def v_pu(self):
        """Deprecated: `v_node`."""
        deprecated("MultiphaseSolution.v_pu", "MultiphaseSolution.v_node")
        return self.v_node

    @property
    def v_port(self):
        """Deprecated: `v`."""
        deprecated("MultiphaseSolution.v_port", "MultiphaseSolution.v")
        return self.v


def _standard(fn):
    """Run `fn` with JAX's standard dtype promotion (complex voltages meet real bases)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_dtype_promotion("standard"):
            return fn(*args, **kwargs)

    return wrapped


class _Scenario(eqx.Module):
    """One scenario's injections, as the Z-bus step reads them (W and var, real)."""

    p: Float[Array, " m"]  # each load branch's nominal P and Q at this scenario's scaling
    q: Float[Array, " m"]
    der: tuple[Float[Array, " d"], Float[Array, " d"]] | None  # DER injections P, Q
    net: tuple[Float[Array, " n"], Float[Array, " n"]] | None  # per-node net loads (drawn)


def _scenario(
    feeder: MultiphaseFeeder, scale, der_p=None, der_q=None, net_p=None, net_q=None
) -> _Scenario:
    # scale[load_element] as a product with the (static-shaped) incidence: no gather.
    per_branch = jax.nn.one_hot(feeder.load_element, scale.shape[-1], dtype=scale.dtype) @ scale
    s = feeder.load_s
    der = None if der_p is None else (der_p * 1e6, der_q * 1e6)
    net = None if net_p is None else (net_p * 1e6, net_q * 1e6)
    return _Scenario(s.real * per_branch, s.imag * per_branch, der, net)


def _pq_current(p, q, gp, gq, vr, vi):
    """`(P gp - j Q gq) (vr + j vi)` in real form: the current of every load law here."""
    return p * gp * vr + q * gq * vi, p * gp * vi - q * gq * vr


def _branch_currents(feeder: MultiphaseFeeder, sc: _Scenario, vr, vi):
    """The current each load branch draws (A, real and imaginary parts, from its node `a`
    to `b`) at branch voltage `vr + j vi`.

    OpenDSS's rules (`Load.pas`), each a current `(P gp - j Q gq) V` with real `gp`, `gq`:
    with `Vm = |V|` and `Vb` the branch's base, below `vlow Vb` the impedance
    `conj(S) / Vb^2`; up to `vmin Vb` an admittance interpolated so that the current's
    magnitude is linear in `Vm`; above `vmax Vb` the impedance divided by `vmax^2`
    (`vmax` for constant |I|); in between the model itself (1 constant PQ: `1 / Vm^2`;
    2 constant Z: `1 / Vb^2` everywhere; 4 CVR: `(Vm/Vb)^cvrwatts / Vm^2` for P,
    `(Vm/Vb)^cvrvars / Vm^2` for Q, or the impedance if cvrvars is 2; 5 constant |I|:
    `1 / (Vb Vm)`). The models are static: only those present are computed.
    """
    base, model = feeder.load_vbase, np.asarray(feeder.load_model)
    vmin, vmax, vlow = feeder.load_vmin, feeder.load_vmax, feeder.load_vlow
    vm2 = vr * vr + vi * vi
    imp = 1.0 / base**2
    if np.all(model == 2):
        return _pq_current(sc.p, sc.q, imp, imp, vr, vi)
    vm = jnp.sqrt(vm2)
    g = jnp.broadcast_to(imp, vm.shape)  # model 2, and the fallback
    if np.any(model == 1):
        g = jnp.where(model == 1, 1.0 / vm2, g)
    if np.any(model == 5):
        g = jnp.where(model == 5, 1.0 / (base * vm), g)
    gq = g
    if np.any(model == 4):
        ratio = vm / base
        cw, cv = feeder.load_cvr[:, 0], feeder.load_cvr[:, 1]
        g = jnp.where(model == 4, jnp.where(cw != 1, ratio**cw, ratio) / vm2, g)
        gq = jnp.where(model == 4, jnp.where(cv == 2, imp, ratio**cv / vm2), gq)
    lo_v, v95 = vlow * base, vmin * base
    knee = jnp.where(model == 5, base, v95 / vmin**2)  # the current scale at vmin, / Yeq
    interp = (lo_v + (knee - lo_v) * (vm - lo_v) / (v95 - lo_v)) / vm * imp
    high = jnp.where(model == 5, imp / vmax, imp / vmax**2)
    region = jnp.where(
        vm <= lo_v, imp, jnp.where(vm <= v95, interp, jnp.where(vm > vmax * base, high, -1.0))
    )
    special = (region >= 0) | (model == 2)
    region = jnp.where(model == 2, imp, region)
    return _pq_current(
        sc.p, sc.q, jnp.where(special, region, g), jnp.where(special, region, gq), vr, vi
    )


def _injection(pq, vr, vi, sign):
    """The current `sign conj(S / V)` of constant powers `pq = (P, Q)` at `V`, real form."""
    inv = sign / (vr * vr + vi * vi)
    return _pq_current(pq[0], pq[1], inv, inv, vr, vi)


def _node_injections(feeder: MultiphaseFeeder, sc: _Scenario, v):
    """Every injection's current into the nodes (A) at complex node voltages `v`."""
    a, b = feeder.load_a, feeder.load_b
    vb = v[a] - jnp.where(b >= 0, v[jnp.maximum(b, 0)], 0.0)
    cur = jax.lax.complex(*_branch_currents(feeder, sc, vb.real, vb.imag))
    out = jnp.zeros(v.shape[-1], v.dtype).at[a].add(-cur)
    out = out.at[jnp.maximum(b, 0)].add(jnp.where(b >= 0, cur, 0.0))
    if sc.der is not None:
        d, e = feeder.der_nodes, feeder.der_b
        vd = v[d] - jnp.where(e >= 0, v[jnp.maximum(e, 0)], 0.0)
        cd = jax.lax.complex(*_injection(sc.der, vd.real, vd.imag, 1.0))
        out = out.at[d].add(cd).at[jnp.maximum(e, 0)].add(jnp.where(e >= 0, -cd, 0.0))
    if sc.net is not None:  # constant-power net loads at the ports (consumption +)
        pa, pb = feeder.port_a, feeder.port_b
        vp = v[pa] - jnp.where(pb >= 0, v[jnp.maximum(pb, 0)], 0.0)
        cn = jax.lax.complex(*_injection(sc.net, vp.real, vp.imag, -1.0))
        out = out.at[pa].add(cn).at[jnp.maximum(pb, 0)].add(jnp.where(pb >= 0, -cn, 0.0))
    return out


@_standard
def load_currents(
    feeder: MultiphaseFeeder, v: Complex[Array, " n"], scale: Float[Array, " l"]
) -> Complex[Array, " n"]:
    """The current the loads inject into every node (A) at node voltages `v`.

    `scale` multiplies each load element's nominal power; the load models are OpenDSS's
    (see `_branch_currents`).
    """
    return _node_injections(feeder, _scenario(feeder, scale), v)


def _real_form(m):
    """`B` with `[c.real, c.imag] @ B == [(m @ c).real, (m @ c).imag]`."""
    return jnp.block([[m.real.T, m.imag.T], [-m.imag.T, m.real.T]])


class _ZBus3ph(eqx.Module):
    """One Z-bus step `V <- w + Z (I_loads(V) + I_der(V) + I_net(V))` on real iterates, for
    the scenario's DER injections (`der`) and per-port net loads (`net`)."""

    feeder: eqx.AbstractVar[MultiphaseFeeder]
    der: eqx.AbstractVar[bool]
    net: eqx.AbstractVar[bool]

    def prepare(self, scale, der_p=None, der_q=None, net_p=None, net_q=None) -> _Scenario:
        """The step's arguments for one scenario (see [`neogrid_jax.power_flow_3ph`][])."""
        if (der_p is not None) != self.der or (net_p is not None) != self.net:
            raise ValueError(
                "The scenario's DER / net-load inputs do not match the map's `der` / `net` rows."
            )
        with jax.numpy_dtype_promotion("standard"):
            return _scenario(self.feeder, scale, der_p, der_q, net_p, net_q)

    @staticmethod
    def _complex(x):
        k = x.shape[0] // 2
        return jax.lax.complex(x[:k], x[k:])


class _DenseZBus(_ZBus3ph):
    """The dense Z-bus step on the voltages the injections see: one row per load branch
    (its branch voltage, node to node or to ground), per DER site if `der=True`, and per
    port if `net=True`, each in per unit of its own base. One step is then one dense
    product with `P Z P^T` (`P` those rows' incidence), with no scatter, at any topology;
    the node voltages follow from the converged injections in one more product."""

    feeder: MultiphaseFeeder
    der: bool = eqx.field(static=True)
    net: bool = eqx.field(static=True)
    base: Float[Array, " r"]  # each row's base (V)
    u0: Float[Array, " 2r"]  # the rows' no-load voltages (p.u., real form)
    mblock: Float[Array, "2r 2r"]  # P Z P^T in per unit, real form
    zblock: Float[Array, "2r 2n"]  # Z P^T, real form: node voltages from row currents

    @_standard
    def __init__(self, feeder: MultiphaseFeeder, *, der: bool, net: bool):
        self.feeder, self.der, self.net = feeder, der, net
        n = feeder.n_node
        rows = [jax.nn.one_hot(feeder.load_a, n) - jax.nn.one_hot(feeder.load_b, n)]
        base = [feeder.load_vbase]
        if der:
            rows.append(jax.nn.one_hot(feeder.der_nodes, n) - jax.nn.one_hot(feeder.der_b, n))
            ln = feeder.v_base[feeder.der_nodes]
            base.append(jnp.where(feeder.der_b >= 0, np.sqrt(3.0) * ln, ln))
        if net:
            rows.append(jax.nn.one_hot(feeder.port_a, n) - jax.nn.one_hot(feeder.port_b, n))
            base.append(feeder.port_base)
        p = jnp.concatenate(rows).astype(feeder.y.dtype)
        self.base = jnp.concatenate(base)
        zpt = jnp.linalg.solve(feeder.y, p.T)
        self.zblock = _real_form(zpt)
        self.mblock = _real_form(p @ zpt / self.base[:, None])
        u0 = p @ feeder.v_noload / self.base
        self.u0 = jnp.concatenate([u0.real, u0.imag])

    def start(self) -> Float[Array, " k"]:
        return self.u0

    def _row_currents(self, x, sc: _Scenario):
        """The rows' currents (injections into their first node, A), real form, at the
        per-unit iterate `x`."""
        r = self.base.shape[0]
        vr, vi = x[:r] * self.base, x[r:] * self.base
        nl = self.feeder.load_a.shape[0]
        cr, ci = _branch_currents(self.feeder, sc, vr[:nl], vi[:nl])
        parts_r, parts_i = [-cr], [-ci]
        k = nl
        if self.der:
            nd = self.feeder.der_nodes.shape[0]
            dr, di = _injection(sc.der, vr[k : k + nd], vi[k : k + nd], 1.0)
            parts_r.append(dr)
            parts_i.append(di)
            k += nd
        if self.net:
            nr, ni = _injection(sc.net, vr[k:], vi[k:], -1.0)
            parts_r.append(nr)
            parts_i.append(ni)
        return jnp.concatenate(parts_r + parts_i)

    @_standard
    def __call__(self, x, sc: _Scenario):
        return self.u0 + self._row_currents(x, sc) @ self.mblock

    @_standard
    def voltage(self, x, sc: _Scenario) -> Complex[Array, " n"]:
        """The node voltages (V) at iterate `x`, from the rows' currents there."""
        return self.feeder.v_noload + self._complex(self._row_currents(x, sc) @ self.zblock)

    @_standard
    def port_pu(self, x) -> Float[Array, " k"]:
        """|V| per unit at every port, read off the iterate (needs `net=True` rows)."""
        if not self.net:
            raise ValueError("port_pu needs the map built with net=True.")
        return jnp.abs(self._complex(x)[-self.feeder.n_port :])


class _TreeZBus(_ZBus3ph):
    """The Z-bus step on all node voltages, solved with the block LU over the bus tree
    (radial circuits; linear in size): buses of up to three nodes are `BlockTree` blocks,
    padded with identity rows (switch-joined and near-singular buses merged, see
    [`neogrid_jax._grids.multiphase.bus_tree`][])."""

    feeder: MultiphaseFeeder
    der: bool = eqx.field(static=True)
    net: bool = eqx.field(static=True)
    tree: BlockTree
    slot: tuple = eqx.field(static=True)  # node of each (bus, slot), -1 for padding

    @_standard
    def __init__(self, feeder: MultiphaseFeeder, *, der: bool, net: bool):
        if feeder.bus_tree is None:
            raise ValueError(
                "The circuit's buses do not form a tree (meshed, or a bus with "
                "more than 3 nodes): use method='dense'."
            )
        self.feeder, self.der, self.net = feeder, der, net
        slot, parent = np.asarray(feeder.bus_tree[0]), np.asarray(feeder.bus_tree[1])
        nb = slot.shape[0]
        y = feeder.y
        pad = jnp.asarray(slot < 0)
        idx = np.maximum(slot, 0)
        par = np.maximum(parent, 0)

        def gather(rows, cols):  # (nb, k, k) blocks y[slot[rows], slot[cols]], zero-padded
            blk = y[idx[rows][:, :, None], idx[cols][:, None, :]]
            return jnp.where(pad[rows][:, :, None] | pad[cols][:, None, :], 0.0, blk)

        everything = np.arange(nb)
        child = jnp.asarray(parent >= 0)[:, None, None]
        diag = gather(everything, everything) + jax.vmap(jnp.diag)(pad.astype(y.dtype))
        self.tree = BlockTree(
            diag,
            jnp.where(child, gather(everything, par), 0.0),
            jnp.where(child, gather(par, everything), 0.0),
            parent,
            feeder.bus_tree[2],
        )
        self.slot = tuple(tuple(int(x) for x in row) for row in slot)

    def _to_buses(self, x):
        slot = np.asarray(self.slot)
        return jnp.where(jnp.asarray(slot >= 0), x[np.maximum(slot, 0)], 0.0)

    def _to_nodes(self, xb, n):
        flat = np.asarray(self.slot).reshape(-1)
        keep = np.nonzero(flat >= 0)[0]
        return jnp.zeros(n, xb.dtype).at[flat[keep]].set(xb.reshape(-1)[keep])

    def solve(self, rhs: Complex[Array, " n"]) -> Complex[Array, " n"]:
        """`Y^{-1} rhs` on node vectors."""
        return self._to_nodes(self.tree.solve(self._to_buses(rhs)), rhs.shape[-1])

    def matvec(self, x: Complex[Array, " n"]) -> Complex[Array, " n"]:
        """`Y x` on node vectors, from the unfactored blocks."""
        return self._to_nodes(self.tree.matvec(self._to_buses(x)), x.shape[-1])

    @_standard
    def start(self) -> Float[Array, " k"]:
        w = self.feeder.v_noload / self.feeder.v_base
        return jnp.concatenate([w.real, w.imag])

    @_standard
    def __call__(self, x, sc: _Scenario):
        f = self.feeder
        v = self.voltage(x, sc)
        w = self.solve(f.i_source + _node_injections(f, sc, v)) / f.v_base
        return jnp.concatenate([w.real, w.imag])

    @_standard
    def voltage(self, x, sc: _Scenario | None = None) -> Complex[Array, " n"]:
        """The node voltages (V) at iterate `x`."""
        return self._complex(x) * self.feeder.v_base

    @_standard
    def port_pu(self, x) -> Float[Array, " k"]:
        """|V| per unit at every port at iterate `x`."""
        return self.feeder.port_voltages(self._complex(x) * self.feeder.v_base)


def zbus_3ph(
    feeder: MultiphaseFeeder, method: str = "auto", *, der: bool = True, net: bool = False
) -> _DenseZBus | _TreeZBus:
    """The Z-bus step of `feeder`: `"dense"` (any topology), `"tree"` (radial, linear in
    size) or `"auto"` (dense up to 2,000 nodes, the measured crossover on IEEE 123 copies
    being about 2,100)."""
    kind = resolve_method(feeder.n_node, method, DENSE_MAX_NODES)
    return (_DenseZBus if kind == "dense" else _TreeZBus)(feeder, der=der, net=net)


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
    check_unique: bool = False,
    chunk_size: int = 128,
    mesh: Mesh | None = None,
) -> MultiphaseSolution:
    """The exact unbalanced power flow, batched over scenarios.

    A scenario is one multiplier per load element (`load_scale`, applied to its P and
    Q; default 1), the DERs' injections (`der_p`, `der_q`, MW / MVAr per DER, injection
    positive; default 0), and optional constant-power net loads at every port (`net_p`,
    `net_q`, MW / MVAr per port, consumption positive: drawn from a node to ground, or
    between two phases on a delta feeder; the per-port vectors the surrogates and
    volt-var rules work on). Any of them may carry a leading batch axis `B`; the others
    broadcast. A non-finite input gives a scenario flagged `nonfinite`, never numbers.

    **Arguments:**

    - `feeder`: a [`neogrid_jax.MultiphaseFeeder`][] (see [`neogrid_jax.from_opendss`][]).
    - `load_scale`: `(L,)` or `(B, L)`; `der_p`, `der_q`: `(d,)` or `(B, d)`;
        `net_p`, `net_q`: `(K,)` or `(B, K)`, one per port (`feeder.port_names`).
    - `method`: `"dense"` (`Z = Y^{-1}`, any topology), `"tree"` (block LU over the bus
        tree: radial circuits, linear in size) or `"auto"` (dense up to 2,000 nodes).
    - `tol`: stop when no voltage the injections see (load branch, DER node, node with a
        net load; per unit of its base) moves by more than `tol`.
    - `max_steps`: iterations before a scenario is flagged `max_steps_reached`.
    - `solver`: the fixed-point solver (default: plain iteration for `"dense"`, whose
        steps are so cheap that Anderson's bookkeeping costs more than the steps it saves
        (40 vs 66 us per IEEE 123 scenario); Anderson with history 3 for `"tree"`).
    - `check_unique`: solve every scenario twice more, from its solution scaled by 1.02
        and by 0.98, and flag it `ambiguous` where either start lands on another solution
        (port voltages more than 1e-8 apart). Below `Vminpu` OpenDSS's load laws can
        jump (a CVR load's current carries `vmin^cvrwatts` above the switch and reverts
        to an impedance below it), and then the equations can have two solutions, one on
        each side; OpenDSS may land on the other one. Triples the cost.
    - `chunk_size`, `mesh`: scenarios solved together, and devices sharing the batch.

    **Returns:**

    A [`neogrid_jax.MultiphaseSolution`][]; failed scenarios are flagged and NaN.

    **Raises:**

    `ValueError` for inputs of the wrong shape or dtype, an empty batch, batches of
    different sizes, an unknown `method`, `"tree"` on a circuit that is not radial, or a
    `tol` that is not positive or that the dtype cannot meet (float32 without
    `jax_enable_x64`).
    """
    if not isinstance(feeder, MultiphaseFeeder):  # a structural check of the argument
        raise ValueError(f"`feeder` must be a MultiphaseFeeder, got {type(feeder).__name__}.")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    check_tol(tol, dtype)
    scale = check_batch(load_scale, "load_scale", feeder.n_load, 1.0, dtype)
    has_der = der_p is not None or der_q is not None
    has_net = net_p is not None or net_q is not None
    inputs = {"scale": scale}
    if has_der:
        inputs["der_p"] = check_batch(der_p, "der_p", feeder.n_der, 0.0, dtype)
        inputs["der_q"] = check_batch(der_q, "der_q", feeder.n_der, 0.0, dtype)
    if has_net:
        inputs["net_p"] = check_batch(net_p, "net_p", feeder.n_port, 0.0, dtype)
        inputs["net_q"] = check_batch(net_q, "net_q", feeder.n_port, 0.0, dtype)
    batch = common_batch(inputs)
    zmap = zbus_3ph(feeder, method, der=has_der, net=has_net)
    if solver is None:  # measured: Anderson pays for the costlier tree step only
        solver = (
            Anderson(history=3, rtol=0.0, atol=tol, max_steps=max_steps)
            if isinstance(zmap, _TreeZBus)
            else Picard(rtol=0.0, atol=tol, max_steps=max_steps)
        )
    names = tuple(inputs)

    def one(*xs):
        kw = dict(zip(names, xs))
        sc = zmap.prepare(
            kw["scale"], kw.get("der_p"), kw.get("der_q"), kw.get("net_p"), kw.get("net_q")
        )
        sol = fixed_point(
            lambda x, args: zmap(x, args), zmap.start(), sc, solver=solver, throw=False
        )
        v = zmap.voltage(sol.value, sc)
        with jax.numpy_dtype_promotion("standard"):
            v_pu = jnp.abs(v) / feeder.v_base
        result = physical_result(sol.result, v_pu)
        ok = result == RESULTS.successful
        v_port = feeder.port_voltages(v)
        ambiguous = jnp.zeros((), bool)
        if check_unique:
            for factor in (1.02, 0.98):
                other = fixed_point(
                    lambda x, args: zmap(x, args),
                    jax.lax.stop_gradient(sol.value) * factor,
                    jax.lax.stop_gradient(sc),
                    solver=solver,
                    throw=False,
                )
                w = jax.lax.stop_gradient(feeder.port_voltages(zmap.voltage(other.value, sc)))
                apart = jnp.max(jnp.abs(w - v_port) / v_port) > UNIQUE_RTOL
                ambiguous = ambiguous | (ok & (other.result == RESULTS.successful) & apart)
        v_port = jnp.where(ok, v_port, jnp.nan)
        return (
            v_port,
            jnp.where(ok, v_pu, jnp.nan),
            jnp.where(ok, v, jnp.nan),
            result,
            sol.stats,
            ambiguous,
        )

    if batch:
        args = [jnp.broadcast_to(a, (batch, a.shape[-1])) for a in inputs.values()]
        v_port, v_node, v, result, stats, ambiguous = chunked(one, mesh, chunk_size, *args)
    else:
        v_port, v_node, v, result, stats, ambiguous = one(*inputs.values())
    return MultiphaseSolution(v_port, v_node, v, result, stats.steps, stats.residual, ambiguous)


def net_loads(feeder: MultiphaseFeeder, p, q, scale):
    """The constant-power net loads on top of the own loads at `scale`, from per-port net
    loads at nominal voltage `p`, `q` (MW / MVAr): `p + j q - (scale - 1) S0`."""
    if scale is None:
        return p, q
    d = load_change(feeder, scale)
    return p - d.real, q - d.imag


@exact_power_flow.register
def _(feeder: MultiphaseFeeder, p, q, *, tol: float | None = None, mesh=None, load_scale=None):
    if load_scale is not None:
        load_scale = check_batch(load_scale, "load_scale", feeder.n_load, 1.0, jnp.asarray(p).dtype)
        p, q = net_loads(feeder, jnp.asarray(p), jnp.asarray(q), load_scale)
    return power_flow_3ph(
        feeder, load_scale, net_p=p, net_q=q, tol=1e-12 if tol is None else tol, mesh=mesh
    )


class _NetLoadMap(AbstractPowerFlowMap):
    """The Z-bus step at per-port net loads (the feeder's own loads at nominal, or at a
    scaling per load element)."""

    zmap: _DenseZBus | _TreeZBus

    def start(self):
        return self.zmap.start()

    def step(self, x, p, q, scale=None):
        feeder = self.zmap.feeder
        if scale is None:
            scale = jnp.ones(feeder.n_load, p.dtype)
        else:
            p, q = net_loads(feeder, p, q, scale)
        return self.zmap(x, self.zmap.prepare(scale, net_p=p, net_q=q))

    @property
    def n_scale(self) -> int:
        return self.zmap.feeder.n_load

    def volts(self, x):
        return self.zmap.port_pu(x)

    def result(self, result, x):
        return result  # the closed loop checks its voltages' finiteness itself


@power_flow_map.register
def _(feeder: MultiphaseFeeder):
    return _NetLoadMap(zbus_3ph(feeder, der=False, net=True))


class ExactMultiphase(ExactPowerFlow):
    """Deprecated: [`neogrid_jax.ExactPowerFlow`][] works for every kind of feeder."""

    def __check_init__(self):
        deprecated("ExactMultiphase", "ExactPowerFlow", stacklevel=5)
