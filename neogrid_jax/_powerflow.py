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
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._feeder import Feeder
from ._fixed_point import RESULTS, Picard, fixed_point
from ._sharding import resolve_mesh, sharded_map

DENSE_MAX_BUSES = 128


class PowerFlowSolution(eqx.Module):
    """The output of [`neogrid_jax.power_flow`][].

    **Fields:**

    - `v`: voltage magnitudes (p.u.), NaN where the scenario did not converge.
    - `angle`: voltage angles (radians), NaN where not converged.
    - `converged`: per scenario.
    - `iterations`: sweeps used per scenario.
    - `residual`: final max |V_k+1 - V_k| (p.u.) per scenario.
    """

    v: Float[Array, "*batch n"]
    angle: Float[Array, "*batch n"]
    converged: Bool[Array, "*batch"]
    iterations: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]


def _tree_data(feeder: Feeder):
    """Permuted admittance data and the per-level parent maps (static numpy)."""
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
    n = feeder.n_bus
    par = np.asarray(feeder.parent_static)
    rows = np.nonzero(par >= 0)[0]
    y = jnp.diag(feeder.y_diag)
    y = y.at[rows, par[rows]].set(feeder.y_up[rows])
    y = y.at[par[rows], rows].set(feeder.y_down[rows])
    assert y.shape == (n, n)
    return y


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
    for label, a in (("p", p), ("q", q)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"`{label}` must be a floating-point array, got {a.dtype}.")
    return p, q


def _solve_one(feeder, method, solver, p, q, consts):
    if method == "dense":
        (zblock, w) = consts
        n = p.shape[-1]
        pq = jnp.stack([p, q]) / feeder.base_mva

        def step(x, pq):
            vr, vi = x[:n], x[n:]
            m2 = vr * vr + vi * vi
            ir = (pq[0] * vr + pq[1] * vi) / m2
            ii = (pq[0] * vi - pq[1] * vr) / m2
            return w - jnp.concatenate([ir, ii]) @ zblock

        sol = fixed_point(step, w, pq, solver=solver, throw=False)
        v = jax.lax.complex(sol.value[:n], sol.value[n:])
    else:
        (u, a, lcoef, b_slack, order, inv, parent_local) = consts
        levels = feeder.levels
        s_o = (jax.lax.complex(p, q) / feeder.base_mva)[order]

        def step(x, s_o):
            v = jax.lax.complex(x[0], x[1])
            vn = _tree_solve(-jnp.conj(s_o / v) - b_slack, u, a, lcoef, levels, parent_local)
            return jnp.stack([vn.real, vn.imag])

        w = _tree_solve(-b_slack, u, a, lcoef, levels, parent_local)
        x0 = jnp.stack([w.real, w.imag])
        sol = fixed_point(step, x0, s_o, solver=solver, throw=False)
        v = jax.lax.complex(sol.value[0], sol.value[1])[inv]
    return v, sol.result, sol.stats


@eqx.filter_jit
def power_flow(
    feeder: Feeder,
    p: Float[ArrayLike, "*batch n"],
    q: Float[ArrayLike, "*batch n"],
    *,
    method: str = "auto",
    tol: float = 1e-11,
    max_iter: int = 100,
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
    - `chunk_size`: scenarios solved together (vectorised); each chunk stops when its
        own scenarios have converged.
    - `max_iter`: maximum sweeps; scenarios that do not converge (e.g. loads beyond
        voltage collapse, or non-finite input) are flagged and returned as NaN.
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device, [`neogrid_jax.default_mesh`][]). Each scenario stops on its own
        criterion, so the result does not depend on how the batch is split.

    **Returns:**

    A [`neogrid_jax.PowerFlowSolution`][]. Gradients of `v` with respect to `p` and `q`
    come from implicit differentiation at the solution.
    """
    p, q = _check_loads(feeder, p, q)
    if method == "auto":
        method = "dense" if feeder.n_bus <= DENSE_MAX_BUSES else "sweep"
    if method not in ("dense", "sweep"):
        raise ValueError(f"`method` must be 'auto', 'dense' or 'sweep'; got {method!r}.")
    if not (tol > 0):
        raise ValueError(f"`tol` must be positive, got {tol}.")
    dtype = jnp.result_type(p.dtype, q.dtype)
    p = p.astype(dtype)
    q = q.astype(dtype)
    solver = Picard(rtol=0.0, atol=tol, max_steps=max_iter)
    slack_v = feeder.v0 * np.exp(1j * feeder.v0_angle)
    roots = np.asarray(feeder.parent_static) < 0
    b_slack_full = jnp.where(jnp.asarray(roots), feeder.y_up, 0.0) * slack_v
    if method == "dense":
        zrr = jnp.linalg.inv(_dense_y(feeder))
        w = -zrr @ b_slack_full
        # Row-vector real form: [Ir, Ii] @ zblock = [Re(Z I), Im(Z I)].
        zr, zi = zrr.real, zrr.imag
        zblock = jnp.block([[zr.T, zi.T], [-zi.T, zr.T]])
        consts = (zblock, jnp.concatenate([w.real, w.imag]))
    else:
        order, inv, parent_local = _tree_data(feeder)
        u, a, lcoef = _pivots(feeder, order, parent_local)
        consts = (u, a, lcoef, b_slack_full[order], order, inv, parent_local)
    one = lambda pp, qq: _solve_one(feeder, method, solver, pp, qq, consts)  # noqa: E731
    if p.ndim == 2:
        # Chunks that fit in cache, each iterating only until its own scenarios converge.
        mesh = resolve_mesh(mesh)
        chunk = min(chunk_size, -(-p.shape[0] // mesh.size))

        def local(pp, qq):
            return jax.lax.map(lambda pq: one(*pq), (pp, qq), batch_size=chunk)

        v, result, stats = sharded_map(local, mesh, p, q)
    else:
        v, result, stats = one(p, q)
    ok = (result == RESULTS.successful) & jnp.all(jnp.isfinite(v), axis=-1)
    ok = ok & jnp.all(jnp.abs(v) > 1e-3, axis=-1)
    vm = jnp.where(ok[..., None], jnp.abs(v), jnp.nan)
    va = jnp.where(ok[..., None], jnp.angle(v), jnp.nan)
    return PowerFlowSolution(vm.astype(dtype), va.astype(dtype), ok, stats.steps, stats.residual)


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
