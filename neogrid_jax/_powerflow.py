"""Exact AC power flow for radial feeders.

The network equations of the non-slack buses are `Y_rr V + Y_rs V_s = conj(S_inj / V)`,
with `S_inj = -(p + j q) / base` (net load positive). Written as the fixed point
`V = Y_rr^{-1} (-conj(S / V) - Y_rs V_s)`, one iteration is a backward/forward sweep on
the tree: the elimination of `Y_rr` from the leaves to the root has no fill-in, so one
iteration costs O(N) (`method="sweep"`). For small feeders the same map is applied with a
dense `Z_rr = Y_rr^{-1}` product, faster below a few hundred buses (`method="dense"`).

Gradients with respect to the loads come from implicit differentiation at the solution
([`neogrid_jax.fixed_point`][]'s adjoint), never from backpropagating the iterations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, ArrayLike, Complex, Float, Int

from ._feeder import Feeder
from ._fixed_point import RESULTS, Picard, ResultCoded, fixed_point
from ._sharding import resolve_mesh, sharded_map

DENSE_MAX_BUSES = 128


class PowerFlowSolution(ResultCoded, eqx.Module):
    """The output of [`neogrid_jax.power_flow`][].

    **Fields:**

    - `v`: voltage magnitudes (p.u.), NaN where the scenario did not converge.
    - `angle`: voltage angles (radians), NaN where not converged.
    - `result`: a [`neogrid_jax.RESULTS`][] code per scenario.
    - `steps`: sweeps used per scenario.
    - `residual`: final max |V_k+1 - V_k| (p.u.) per scenario.
    """

    v: Float[Array, "*batch n"]
    angle: Float[Array, "*batch n"]
    result: RESULTS
    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]


def _tree_data(feeder: Feeder):
    """The BFS order, its inverse and the per-level parent maps (static numpy)."""
    order = np.asarray(feeder.order)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    parent = np.asarray(feeder.parent_static)
    levels = feeder.levels
    parent_local = []
    for d in range(1, len(levels) - 1):
        idx = order[levels[d] : levels[d + 1]]
        parent_local.append(inv[parent[idx]] - levels[d - 1])
    return order, inv, parent_local


def _pivots(feeder: Feeder, order, parent_local):
    """Leaves-first LU pivots of Y_rr and the elimination coefficients, in BFS order."""
    levels = feeder.levels
    d = feeder.y_diag[order]
    a = feeder.y_up[order]  # Y[i, parent]
    c = feeder.y_down[order]  # Y[parent, i]
    nlev = len(levels) - 1
    u_blocks = [None] * nlev
    diag_blocks = [d[levels[k] : levels[k + 1]] for k in range(nlev)]
    for k in reversed(range(nlev)):
        u = diag_blocks[k]
        u_blocks[k] = u
        if k > 0:
            sl = slice(levels[k], levels[k + 1])
            contrib = jax.ops.segment_sum(
                c[sl] * a[sl] / u, parent_local[k - 1], num_segments=levels[k] - levels[k - 1]
            )
            diag_blocks[k - 1] = diag_blocks[k - 1] - contrib
    u = jnp.concatenate(u_blocks)
    return u, a, c / u


def _tree_solve(b, u, a, lcoef, levels, parent_local):
    """Solve Y_rr x = b (BFS order) with the precomputed no-fill LU factors."""
    nlev = len(levels) - 1
    blocks = [b[levels[k] : levels[k + 1]] for k in range(nlev)]
    for k in reversed(range(1, nlev)):
        sl = slice(levels[k], levels[k + 1])
        blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
            lcoef[sl] * blocks[k], parent_local[k - 1], num_segments=levels[k] - levels[k - 1]
        )
    xs = [blocks[0] / u[levels[0] : levels[1]]]
    for k in range(1, nlev):
        sl = slice(levels[k], levels[k + 1])
        xs.append((blocks[k] - a[sl] * xs[k - 1][parent_local[k - 1]]) / u[sl])
    return jnp.concatenate(xs)


def _dense_y(feeder: Feeder):
    par = np.asarray(feeder.parent_static)
    rows = np.nonzero(par >= 0)[0]
    y = jnp.diag(feeder.y_diag)
    y = y.at[rows, par[rows]].set(feeder.y_up[rows])
    return y.at[par[rows], rows].set(feeder.y_down[rows])


def _check_loads(feeder: Feeder, p, q):
    p = jnp.asarray(p)
    q = jnp.asarray(q)
    n = feeder.n_bus
    if p.shape != q.shape:
        raise ValueError(f"`p` and `q` must have the same shape; got {p.shape} and {q.shape}.")
    if p.ndim not in (1, 2) or p.shape[-1] != n:
        raise ValueError(
            f"`p` and `q` must have shape ({n},) or (batch, {n}) for feeder "
            f"{feeder.name!r}; got {p.shape}."
        )
    if p.ndim == 2 and p.shape[0] == 0:
        raise ValueError(f"`p` and `q` have an empty batch: shape {p.shape}.")
    for label, a in (("p", p), ("q", q)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"`{label}` must be a floating-point array, got {a.dtype}.")
    dtype = jnp.result_type(p.dtype, q.dtype)
    return p.astype(dtype), q.astype(dtype)


def check_tol(tol: float, dtype) -> None:
    """Raise `ValueError` unless `tol` is positive and resolvable in `dtype`.

    A tolerance below ten machine epsilons can never be met: in float32 (JAX's default
    without `jax_enable_x64`) the default `tol` would flag every scenario as not
    converged, so this says so up front.
    """
    if not (tol > 0):
        raise ValueError(f"`tol` must be positive, got {tol}.")
    eps = float(jnp.finfo(dtype).eps)
    if tol < 10 * eps:
        raise ValueError(
            f"`tol`={tol:g} cannot be met in {jnp.dtype(dtype).name} (machine epsilon "
            f"{eps:.1e}). The physics is meant to run in float64: call "
            "`jax.config.update('jax_enable_x64', True)` at start-up (and pass float64 "
            f"inputs), or pass `tol` >= {10 * eps:.1e}."
        )


def resolve_method(feeder: Feeder, method: str) -> str:
    """`"dense"` or `"sweep"` for `method` (`"auto"`: dense up to `DENSE_MAX_BUSES` buses)."""
    if method == "auto":
        return "dense" if feeder.n_bus <= DENSE_MAX_BUSES else "sweep"
    if method not in ("dense", "sweep"):
        raise ValueError(f"`method` must be 'auto', 'dense' or 'sweep'; got {method!r}.")
    return method


class ZBusMap(eqx.Module):
    """One iteration of the exact power flow, `V <- Y_rr^{-1} (-conj(S / V) - Y_rs V_s)`.

    The iterate is a real vector: `[Re V; Im V]` in bus order (dense method) or
    `[Re V, Im V]` stacked in breadth-first order (sweep method). Built once per feeder
    and method; [`neogrid_jax.power_flow`][] and the exact closed loop
    ([`neogrid_jax.closed_loop`][] with `model="ac"`) both iterate it.
    """

    method: str = eqx.field(static=True)
    base_mva: float = eqx.field(static=True)
    arrays: tuple[Array, ...]  # dense: (zblock, w); sweep: (u, a, lcoef, b_slack)
    tree: tuple = eqx.field(static=True)  # sweep: (order, inv, parent_local, levels)

    def __init__(self, feeder: Feeder, method: str = "auto"):
        self.method = resolve_method(feeder, method)
        self.base_mva = feeder.base_mva
        slack_v = feeder.v0 * np.exp(1j * feeder.v0_angle)
        roots = jnp.asarray(np.asarray(feeder.parent_static) < 0)
        b_slack = jnp.where(roots, feeder.y_up, 0.0) * slack_v
        if self.method == "dense":
            zrr = jnp.linalg.inv(_dense_y(feeder))
            w = -zrr @ b_slack
            # Row-vector real form: [Ir, Ii] @ zblock = [Re(Z I), Im(Z I)].
            zr, zi = zrr.real, zrr.imag
            zblock = jnp.block([[zr.T, zi.T], [-zi.T, zr.T]])
            self.arrays = (zblock, jnp.concatenate([w.real, w.imag]))
            self.tree = ()
        else:
            order, inv, parent_local = _tree_data(feeder)
            u, a, lcoef = _pivots(feeder, order, parent_local)
            self.arrays = (u, a, lcoef, b_slack[order])
            self.tree = (tuple(order.tolist()), tuple(inv.tolist()),
                         tuple(tuple(pl.tolist()) for pl in parent_local), feeder.levels)  # fmt: skip

    def _sweep(self, b):
        u, a, lcoef, _ = self.arrays
        _, _, parent_local, levels = self.tree
        return _tree_solve(b, u, a, lcoef, levels, [np.asarray(pl) for pl in parent_local])

    def start(self) -> Float[Array, " m"]:
        """The no-load voltages (all loads zero), the flat start of every solve."""
        if self.method == "dense":
            return self.arrays[1]
        w = self._sweep(-self.arrays[3])
        return jnp.stack([w.real, w.imag])

    def __call__(self, x: Float[Array, " m"], p: Float[Array, " n"], q: Float[Array, " n"]):
        """The next iterate at net loads `p`, `q` (MW / MVAr, bus order)."""
        if self.method == "dense":
            zblock, w = self.arrays
            n = p.shape[-1]
            vr, vi = x[:n], x[n:]
            m2 = vr * vr + vi * vi
            pp, qq = p / self.base_mva, q / self.base_mva
            ir = (pp * vr + qq * vi) / m2
            ii = (pp * vi - qq * vr) / m2
            return w - jnp.concatenate([ir, ii]) @ zblock
        order = np.asarray(self.tree[0])
        s_o = (jax.lax.complex(p, q) / self.base_mva)[order]
        v = jax.lax.complex(x[0], x[1])
        vn = self._sweep(-jnp.conj(s_o / v) - self.arrays[3])
        return jnp.stack([vn.real, vn.imag])

    def voltage(self, x: Float[Array, " m"]) -> Complex[Array, " n"]:
        """The complex bus voltages (p.u., bus order) of an iterate."""
        if self.method == "dense":
            n = x.shape[0] // 2
            return jax.lax.complex(x[:n], x[n:])
        return jax.lax.complex(x[0], x[1])[np.asarray(self.tree[1])]


def physical_result(result: RESULTS, v: Complex[Array, "*batch n"]) -> RESULTS:
    """`result`, or a failure where a voltage is non-finite or collapsed (< 1e-3 p.u.)."""
    finite = jnp.all(jnp.isfinite(v), axis=-1)
    collapsed = jnp.any(jnp.abs(v) <= 1e-3, axis=-1)
    ok = result == RESULTS.successful
    return RESULTS.where(
        ok & ~finite,
        RESULTS.nonfinite,
        RESULTS.where(ok & collapsed, RESULTS.nonphysical, result),
    )


def chunked(fn, mesh: Mesh | None, chunk_size: int, *batched):
    """Map `fn` over the leading axis in chunks of `chunk_size`, split across `mesh`.

    Each chunk is one vectorised solve that stops when its own scenarios are done.
    """
    mesh = resolve_mesh(mesh)
    chunk = max(1, min(chunk_size, -(-batched[0].shape[0] // mesh.size)))

    def local(*xs):
        return jax.lax.map(lambda args: fn(*args), xs, batch_size=chunk)

    return sharded_map(local, mesh, *batched)


@eqx.filter_jit
def power_flow(
    feeder: Feeder,
    p: Float[ArrayLike, "*batch n"],
    q: Float[ArrayLike, "*batch n"],
    *,
    method: str = "auto",
    tol: float = 1e-11,
    max_steps: int = 100,
    chunk_size: int = 128,
    mesh: Mesh | None = None,
) -> PowerFlowSolution:
    """Exact AC power flow of a radial feeder, batched, jitted and differentiable.

    **Arguments:**

    - `feeder`: a [`neogrid_jax.Feeder`][].
    - `p`, `q`: net loads (MW / MVAr, consumption positive), shape `(N,)` or `(B, N)`.
    - `method`: `"sweep"` (O(N) tree sweeps), `"dense"` (dense impedance products) or
        `"auto"` (dense up to 128 buses).
    - `tol`: stop when the voltage update is below `tol` p.u. (per scenario).
    - `max_steps`: maximum sweeps; scenarios that do not converge (e.g. loads beyond
        voltage collapse, or non-finite input) are flagged and returned as NaN.
    - `chunk_size`: scenarios solved together (vectorised); each chunk stops when its
        own scenarios have converged.
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device, [`neogrid_jax.default_mesh`][]). Each scenario stops on its own
        criterion, so the result does not depend on how the batch is split.

    **Returns:**

    A [`neogrid_jax.PowerFlowSolution`][]. Gradients of `v` with respect to `p` and `q`
    come from implicit differentiation at the solution.

    **Raises:**

    `ValueError` for loads of the wrong shape or dtype, an unknown `method`, or a `tol`
    that is not positive or that the loads' dtype cannot meet (float32 without
    `jax_enable_x64`).
    """
    p, q = _check_loads(feeder, p, q)
    check_tol(tol, p.dtype)
    zmap = ZBusMap(feeder, method)
    solver = Picard(rtol=0.0, atol=tol, max_steps=max_steps)

    def one(pp, qq):
        sol = fixed_point(lambda x, pq: zmap(x, *pq), zmap.start(), (pp, qq), solver=solver,
                          throw=False)  # fmt: skip
        v = zmap.voltage(sol.value)
        return v, physical_result(sol.result, v), sol.stats

    if p.ndim == 2:
        v, result, stats = chunked(one, mesh, chunk_size, p, q)
    else:
        v, result, stats = one(p, q)
    ok = (result == RESULTS.successful)[..., None]
    vm = jnp.where(ok, jnp.abs(v), jnp.nan).astype(p.dtype)
    va = jnp.where(ok, jnp.angle(v), jnp.nan).astype(p.dtype)
    return PowerFlowSolution(vm, va, result, stats.steps, stats.residual)


class ExactPowerFlow(eqx.Module):
    """The exact AC power flow as a model `v = model(p, q)`, like the surrogates.

    Non-converged scenarios give NaN voltages (see [`neogrid_jax.power_flow`][]).
    """

    feeder: Feeder
    tol: float = eqx.field(static=True, default=1e-11)

    @property
    def n_bus(self) -> int:
        return self.feeder.n_bus

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        return power_flow(self.feeder, p, q, tol=self.tol).v
