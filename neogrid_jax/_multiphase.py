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

from ._fixed_point import (
    RESULTS,
    AbstractFixedPointSolver,
    Anderson,
    Picard,
    ResultCoded,
    fixed_point,
)
from ._opendss import MultiphaseFeeder
from ._powerflow import check_tol, chunked, physical_result


class MultiphaseSolution(ResultCoded, eqx.Module):
    """The output of [`neogrid_jax.power_flow_3ph`][].

    **Fields:** `v` (complex node voltages, V), `v_pu` (|v| over each node's base),
    `v_port` (each port's voltage magnitude over its base: the per-port vector the
    surrogates and rules work on), all NaN where the scenario failed; `result` (a
    [`neogrid_jax.RESULTS`][] code per scenario), `steps`, `residual` (the last update,
    per unit), and `ambiguous` (with `check_unique=True`: a second start landed on another
    solution of the same equations; always False otherwise).
    """

    v: Complex[Array, "*batch n"]
    v_pu: Float[Array, "*batch n"]
    v_port: Float[Array, "*batch k"]
    result: RESULTS
    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]
    ambiguous: Bool[Array, "*batch"]


def _standard(fn):
    """Run `fn` with JAX's standard dtype promotion (complex voltages meet real bases)."""
    import functools

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_dtype_promotion("standard"):
            return fn(*args, **kwargs)

    return wrapped


def _bmv(a, x):
    """Batched small matrix-vector products `a[b] @ x[b]`, as a fused multiply-add (XLA's
    batched dot is slow for 3 x 3 to 9 x 9 blocks on CPU)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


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
        out = _bmv(self.diag, xb) + _bmv(self.up, xb[par])
        out = out.at[par].add(_bmv(self.low, xb))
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
            contrib = _bmv(self.mult[sl], blocks[k])
            blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                contrib, np.asarray(self.parent_local[k - 1]), num_segments=lv[k] - lv[k - 1]
            )
        xs = [_bmv(self.dinv[: lv[1]], blocks[0])]
        for k in range(1, len(blocks)):
            sl = slice(lv[k], lv[k + 1])
            par = xs[k - 1][np.asarray(self.parent_local[k - 1])]
            xs.append(_bmv(self.dinv[sl],
                                 blocks[k] - _bmv(self.up[sl], par)))  # fmt: skip
        del slot
        return self._to_nodes(jnp.concatenate(xs), rhs.shape[-1])


DENSE_MAX_NODES = 2000
UNIQUE_RTOL = 1e-8  # port voltages further apart than this are another solution


class _Scenario(eqx.Module):
    """One scenario's injections, as the Z-bus step reads them (W and var, real)."""

    p: Float[Array, " m"]  # each load branch's nominal P and Q at this scenario's scaling
    q: Float[Array, " m"]
    der: tuple[Float[Array, " d"], Float[Array, " d"]] | None  # DER injections P, Q
    net: tuple[Float[Array, " n"], Float[Array, " n"]] | None  # per-node net loads (drawn)


def _scenario(feeder: MultiphaseFeeder, scale, der_p=None, der_q=None, net_p=None,
              net_q=None) -> _Scenario:  # fmt: skip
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
    region = jnp.where(vm <= lo_v, imp, jnp.where(vm <= v95, interp,
                                                   jnp.where(vm > vmax * base, high, -1.0)))  # fmt: skip
    special = (region >= 0) | (model == 2)
    region = jnp.where(model == 2, imp, region)
    return _pq_current(sc.p, sc.q, jnp.where(special, region, g),
                       jnp.where(special, region, gq), vr, vi)  # fmt: skip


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


def port_voltages(
    feeder: MultiphaseFeeder, v: Complex[Array, "*batch n"]
) -> Float[Array, "*batch k"]:
    """Each port's voltage magnitude over its base (p.u.) from the node voltages `v` (V)."""
    pa, pb = feeder.port_a, feeder.port_b
    with jax.numpy_dtype_promotion("standard"):
        vp = v[..., pa] - jnp.where(pb >= 0, v[..., jnp.maximum(pb, 0)], 0.0)
        return jnp.abs(vp) / feeder.port_base


@_standard
def load_currents(feeder: MultiphaseFeeder, v: Complex[Array, " n"],
                  scale: Float[Array, " l"]) -> Complex[Array, " n"]:  # fmt: skip
    """The current the loads inject into every node (A) at node voltages `v`.

    `scale` multiplies each load element's nominal power; the load models are OpenDSS's
    (see `_branch_currents`).
    """
    return _node_injections(feeder, _scenario(feeder, scale), v)


def _real_form(m):
    """`B` with `[c.real, c.imag] @ B == [(m @ c).real, (m @ c).imag]`."""
    return jnp.block([[m.real.T, m.imag.T], [-m.imag.T, m.real.T]])


class ZBus3ph(eqx.Module):
    """One Z-bus step `V <- w + Z (I_loads(V) + I_der(V) + I_net(V))` on real iterates.

    `w` is the no-load voltage and `Z = Y^{-1}`. Only the voltages the injections see
    enter the step, so the dense method iterates on them alone: one row per load branch
    (its branch voltage, node to node or to ground), per DER site if `der=True`, and per
    port if `net=True`, each in per unit of its own base. One step is then one dense
    product with `P Z P^T` (`P` those rows' incidence), with no scatter, at any topology;
    the node voltages follow from the converged injections in one more product. The
    `"tree"` method iterates on all node voltages and solves with a block LU over the
    bus tree (radial circuits; linear in size). `"auto"` is dense up to 2,000 nodes (the
    measured crossover on IEEE 123 copies is about 2,100).
    """

    feeder: MultiphaseFeeder
    method: str = eqx.field(static=True)
    der: bool = eqx.field(static=True)
    net: bool = eqx.field(static=True)
    base: Float[Array, " r"] | None  # each row's base (V)
    u0: Float[Array, " 2r"] | None  # the rows' no-load voltages (p.u., real form)
    mblock: Float[Array, "2r 2r"] | None  # P Z P^T in per unit, real form
    zblock: Float[Array, "2r 2n"] | None  # Z P^T, real form: node voltages from row currents
    tree: _BlockTree | None

    @_standard
    def __init__(self, feeder: MultiphaseFeeder, method: str = "auto", *, der: bool = True,
                 net: bool = False):  # fmt: skip
        if method == "auto":
            method = "dense" if feeder.n_node <= DENSE_MAX_NODES else "tree"
        if method not in ("dense", "tree"):
            raise ValueError(f"`method` must be 'auto', 'dense' or 'tree'; got {method!r}.")
        self.feeder, self.method, self.der, self.net = feeder, method, der, net
        self.base = self.u0 = self.mblock = self.zblock = self.tree = None
        if method == "tree":
            self.tree = _BlockTree(feeder)
            return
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

    def prepare(self, scale, der_p=None, der_q=None, net_p=None, net_q=None) -> _Scenario:
        """The step's arguments for one scenario (see [`neogrid_jax.power_flow_3ph`][])."""
        if (der_p is not None) != self.der or (net_p is not None) != self.net:
            raise ValueError("The scenario's DER / net-load inputs do not match the map's "
                             "`der` / `net` rows.")  # fmt: skip
        with jax.numpy_dtype_promotion("standard"):
            return _scenario(self.feeder, scale, der_p, der_q, net_p, net_q)

    @_standard
    def start(self) -> Float[Array, " k"]:
        if self.method == "tree":
            w = self.feeder.v_noload / self.feeder.v_base
            return jnp.concatenate([w.real, w.imag])
        return self.u0

    def _complex(self, x):
        k = x.shape[0] // 2
        return jax.lax.complex(x[:k], x[k:])

    def _row_currents(self, x, sc: _Scenario):
        """The rows' currents (injections into their first node, A), real form, at the
        per-unit iterate `x` of the dense method."""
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
        if self.method == "tree":
            f = self.feeder
            v = self.voltage(x, sc)
            w = self.tree(f.i_source + _node_injections(f, sc, v)) / f.v_base
            return jnp.concatenate([w.real, w.imag])
        return self.u0 + self._row_currents(x, sc) @ self.mblock

    @_standard
    def voltage(self, x, sc: _Scenario | None = None) -> Complex[Array, " n"]:
        """The node voltages (V) at iterate `x`: directly for the tree method, from the
        rows' currents at `x` (needs the scenario `sc`) for the dense one."""
        if self.method == "tree":
            return self._complex(x) * self.feeder.v_base
        if sc is None:
            raise ValueError("The dense map needs the scenario to recover node voltages.")
        return self.feeder.v_noload + self._complex(self._row_currents(x, sc) @ self.zblock)

    @_standard
    def port_pu(self, x) -> Float[Array, " k"]:
        """|V| per unit at every port, read off the iterate (needs `net=True` rows for the
        dense method)."""
        if self.method == "tree":
            return port_voltages(self.feeder, self._complex(x) * self.feeder.v_base)
        if not self.net:
            raise ValueError("port_pu needs the map built with net=True.")
        return jnp.abs(self._complex(x)[-self.feeder.n_port :])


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
    if x.ndim == 2 and x.shape[0] == 0:
        raise ValueError(f"`{name}` has an empty batch: shape {x.shape}.")
    return x.astype(dtype)


def _batch_size(inputs: dict) -> int:
    """The common batch size of the batched inputs (0 if none is batched)."""
    sizes = {k: a.shape[0] for k, a in inputs.items() if a.ndim == 2}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"The batched inputs must share one batch size; got {sizes}.")
    return next(iter(sizes.values()), 0)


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
    if not isinstance(feeder, MultiphaseFeeder):
        raise ValueError(f"`feeder` must be a MultiphaseFeeder, got {type(feeder).__name__}.")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    check_tol(tol, dtype)
    scale = _batch(load_scale, "load_scale", feeder.n_load, 1.0, dtype)
    has_der = der_p is not None or der_q is not None
    has_net = net_p is not None or net_q is not None
    inputs = {"scale": scale}
    if has_der:
        inputs["der_p"] = _batch(der_p, "der_p", feeder.n_der, 0.0, dtype)
        inputs["der_q"] = _batch(der_q, "der_q", feeder.n_der, 0.0, dtype)
    if has_net:
        inputs["net_p"] = _batch(net_p, "net_p", feeder.n_port, 0.0, dtype)
        inputs["net_q"] = _batch(net_q, "net_q", feeder.n_port, 0.0, dtype)
    batch = _batch_size(inputs)
    zmap = ZBus3ph(feeder, method, der=has_der, net=has_net)
    if solver is None:  # measured: Anderson pays for the costlier tree step only
        solver = (Anderson(history=3, rtol=0.0, atol=tol, max_steps=max_steps)
                  if zmap.method == "tree" else Picard(rtol=0.0, atol=tol, max_steps=max_steps))  # fmt: skip
    names = tuple(inputs)

    def one(*xs):
        kw = dict(zip(names, xs))
        sc = zmap.prepare(kw["scale"], kw.get("der_p"), kw.get("der_q"), kw.get("net_p"),
                          kw.get("net_q"))  # fmt: skip
        sol = fixed_point(lambda x, args: zmap(x, args), zmap.start(), sc, solver=solver,
                          throw=False)  # fmt: skip
        v = zmap.voltage(sol.value, sc)
        with jax.numpy_dtype_promotion("standard"):
            v_pu = jnp.abs(v) / feeder.v_base
        result = physical_result(sol.result, v_pu)
        ok = result == RESULTS.successful
        v_port = port_voltages(feeder, v)
        ambiguous = jnp.zeros((), bool)
        if check_unique:
            for factor in (1.02, 0.98):
                other = fixed_point(lambda x, args: zmap(x, args),
                                    jax.lax.stop_gradient(sol.value) * factor,
                                    jax.lax.stop_gradient(sc), solver=solver, throw=False)  # fmt: skip
                w = jax.lax.stop_gradient(port_voltages(feeder, zmap.voltage(other.value, sc)))
                apart = jnp.max(jnp.abs(w - v_port) / v_port) > UNIQUE_RTOL
                ambiguous = ambiguous | (ok & (other.result == RESULTS.successful) & apart)
        v_port = jnp.where(ok, v_port, jnp.nan)
        return (jnp.where(ok, v, jnp.nan), jnp.where(ok, v_pu, jnp.nan), v_port, result,
                sol.stats, ambiguous)  # fmt: skip

    if batch:
        args = [jnp.broadcast_to(a, (batch, a.shape[-1])) for a in inputs.values()]
        v, v_pu, v_port, result, stats, ambiguous = chunked(one, mesh, chunk_size, *args)
    else:
        v, v_pu, v_port, result, stats, ambiguous = one(*inputs.values())
    return MultiphaseSolution(v, v_pu, v_port, result, stats.steps, stats.residual, ambiguous)


def opendss_voltages(path, *, taps=None, load_scale=None, der=None, der_p=None, der_q=None,
                     tolerance: float = 1e-12) -> tuple[list[str], np.ndarray]:  # fmt: skip
    """OpenDSS's own snap solution of the same scenario, for cross-checks and benchmarks.

    Compiles `path`, sets the regulator `taps` (`(name, tap)` pairs, e.g. a feeder's
    `taps`), turns controls off, disables PVSystems and Generators (DER sites here),
    scales each load's kW and kvar, adds each DER as a single-phase constant-power load
    with negative power (node to ground for `"bus.p"`, line to line for `"bus.p.q"`;
    Vminpu = Vlowpu = 0, Vmaxpu = 1e3, so it never reverts to an impedance), and solves
    to `tolerance`.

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
    if c.PVSystems.Count or c.Generators.Count:  # DER sites: their output is `der_p`, `der_q`
        dss.Text.Command = "batchedit pvsystem..* enabled=false"
        dss.Text.Command = "batchedit generator..* enabled=false"
    dss.Text.Command = f"set tolerance={tolerance!r}"
    dss.Text.Command = "set maxiterations=500"
    if load_scale is not None:
        ld = c.Loads
        i, k = ld.First, 0
        while i:
            ld.kW, ld.kvar = ld.kW * float(load_scale[k]), ld.kvar * float(load_scale[k])
            i, k = ld.Next, k + 1
    for k, node in enumerate(der or ()):
        bus, *phases = node.split(".")
        c.SetActiveBus(bus)
        kv = float(c.ActiveBus.kVBase * (np.sqrt(3.0) if len(phases) == 2 else 1.0))
        conn = "delta" if len(phases) == 2 else "wye"
        dss.Text.Command = (
            f"new load.der_{k} bus1={node} phases=1 conn={conn} model=1 kv={kv!r} "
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
    `s` at port `k` (nodes `a`, `b`) linearised as `-conj(s) / conj(u_k)`, `u = P w` the
    ports' no-load voltages (`P` their incidence). Its magnitude at every port, linearised
    in the net loads, is `|v| = v0 - R p - X q` per unit, `p`, `q` in MW / MVAr
    (consumption positive) per port; `v0` includes the feeder's own loads at their
    nominal power.
    """
    with jax.numpy_dtype_promotion("standard"):
        w = feeder.v_noload
        n = feeder.n_node
        inc = jax.nn.one_hot(feeder.port_a, n) - jax.nn.one_hot(feeder.port_b, n)  # P (k, n)
        z = jnp.linalg.inv(feeder.y)
        base = inc @ (w + z @ load_currents(feeder, w, jnp.ones(feeder.n_load)))
        unit = jnp.conj(base) / jnp.abs(base)
        k = unit[:, None] * (inc @ z @ inc.T) / jnp.conj(inc @ w)[None, :]
        v0 = jnp.abs(base) / feeder.port_base
        scale = 1e6 / feeder.port_base[:, None]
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
    """The exact unbalanced power flow as a model `v = model(p, q)` on per-port net loads,
    like the surrogates (the feeder's own loads stay at nominal, with their models)."""

    feeder: MultiphaseFeeder

    @property
    def n_bus(self) -> int:
        return self.feeder.n_port

    def __call__(self, p, q):
        return power_flow_3ph(self.feeder, net_p=p, net_q=q).v_port


def exact_voltages(feeder, p, q, *, mesh: Mesh | None = None):
    """`(v, converged)`: exact voltage magnitudes (p.u.) at per-bus net loads `p`, `q`.

    The one entry the evaluations use for both kinds of feeder: the radial power flow of
    a [`neogrid_jax.Feeder`][], or the unbalanced one of a [`neogrid_jax.MultiphaseFeeder`][]
    (its own loads at nominal, `p`, `q` as constant-power net loads at every port, `v`
    the port voltages).
    """
    from ._powerflow import power_flow

    if isinstance(feeder, MultiphaseFeeder):
        sol = power_flow_3ph(feeder, net_p=p, net_q=q, mesh=mesh)
        return sol.v_port, sol.converged
    sol = power_flow(feeder, p, q, mesh=mesh)
    return sol.v, sol.converged
