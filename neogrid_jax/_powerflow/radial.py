"""Exact AC power flow for radial feeders.

The network equations of the non-slack buses are `Y_rr V + Y_rs V_s = conj(S_inj / V)`,
with `S_inj = -(p + j q) / base` (net load positive). Written as the fixed point
`V = Y_rr^{-1} (-conj(S / V) - Y_rs V_s)`, one iteration is a backward/forward sweep on
the tree: the elimination of `Y_rr` from the leaves to the root has no fill-in, so one
iteration costs O(N) (`method="tree"`, the block LU of [`neogrid_jax._grids.tree`][] with
1 x 1 blocks). For small feeders the same map is applied with a dense `Z_rr = Y_rr^{-1}`
product, faster below a few hundred buses (`method="dense"`).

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

from .._checks import check_pq, check_tol
from .._errors import deprecated
from .._fixed_point import RESULTS, Picard, ResultCoded, fixed_point, fixed_point_rows
from .._grids.radial import Feeder
from .._grids.tree import BlockTree
from .._sharding import chunked, default_chunk, feeder_rows, top_level_blocks
from .base import AbstractPowerFlowMap, exact_power_flow, physical_result, power_flow_map

DENSE_MAX_BUSES = 128
METHODS = ("auto", "dense", "tree")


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


def _dense_y(feeder: Feeder):
    par = np.asarray(feeder.parent_static)
    rows = np.nonzero(par >= 0)[0]
    y = jnp.diag(feeder.y_diag)
    y = y.at[rows, par[rows]].set(feeder.y_up[rows])
    return y.at[par[rows], rows].set(feeder.y_down[rows])


def resolve_method(n: int, method: str, dense_max: int) -> str:
    """`"dense"` or `"tree"` for `method` (`"auto"`: dense up to `dense_max` buses); the
    deprecated `"sweep"` is the tree method's old name."""
    if method == "sweep":
        deprecated('method="sweep"', 'method="tree"', stacklevel=4)
        method = "tree"
    if method == "auto":
        return "dense" if n <= dense_max else "tree"
    if method not in METHODS:
        raise ValueError(f"`method` must be 'auto', 'dense' or 'tree'; got {method!r}.")
    return method


def _slack_injection(feeder: Feeder):
    """`Y_rs V_s`: the slack's current into the buses it feeds."""
    slack_v = feeder.v0 * np.exp(1j * feeder.v0_angle)
    roots = jnp.asarray(np.asarray(feeder.parent_static) < 0)
    return jnp.where(roots, feeder.y_up, 0.0) * slack_v


def _load_currents(p, q, vr, vi):
    """`conj(S / V)` of constant-power loads (p.u.) as `(Re, Im)`, in real arithmetic
    (a complex division costs several times more on CPU)."""
    m2 = vr * vr + vi * vi
    return (p * vr + q * vi) / m2, (p * vi - q * vr) / m2


class _RadialDense(AbstractPowerFlowMap):
    """The step with a dense `Z_rr` product; the iterate is `[Re V; Im V]` in bus order."""

    base_mva: float = eqx.field(static=True)
    zblock: Float[Array, "2n 2n"]  # row-vector real form: [Ir, Ii] @ zblock = [Re(Z I), Im(Z I)]
    w: Float[Array, " 2n"]  # the no-load voltages

    def __init__(self, feeder: Feeder):
        self.base_mva = feeder.base_mva
        zrr = jnp.linalg.inv(_dense_y(feeder))
        w = -zrr @ _slack_injection(feeder)
        zr, zi = zrr.real, zrr.imag
        self.zblock = jnp.block([[zr.T, zi.T], [-zi.T, zr.T]])
        self.w = jnp.concatenate([w.real, w.imag])

    def start(self):
        return self.w

    def step(self, x, p, q, scale=None):
        n = p.shape[-1]
        ir, ii = _load_currents(p / self.base_mva, q / self.base_mva, x[:n], x[n:])
        return self.w - jnp.concatenate([ir, ii]) @ self.zblock

    def voltage(self, x) -> Complex[Array, " n"]:
        """The complex bus voltages (p.u., bus order) of an iterate."""
        n = x.shape[0] // 2
        return jax.lax.complex(x[:n], x[n:])

    def volts(self, x):
        return jnp.abs(self.voltage(x))

    def result(self, result, x):
        return physical_result(result, self.voltage(x))


class _RadialTree(AbstractPowerFlowMap):
    """The step as a backward/forward sweep of the block LU (1 x 1 blocks) over the tree;
    the iterate is `[Re V; Im V]` in breadth-first order."""

    base_mva: float = eqx.field(static=True)
    tree: BlockTree
    b_slack: Complex[Array, " n"]  # Y_rs V_s in breadth-first order
    order: tuple[int, ...] = eqx.field(static=True)
    inv: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, feeder: Feeder):
        order = np.asarray(feeder.order)
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        parent = np.asarray(feeder.parent_static)[order]
        child = jnp.asarray(parent >= 0)[:, None, None]
        self.base_mva = feeder.base_mva
        self.tree = BlockTree(
            feeder.y_diag[order][:, None, None],
            jnp.where(child, feeder.y_up[order][:, None, None], 0.0),
            jnp.where(child, feeder.y_down[order][:, None, None], 0.0),
            np.where(parent >= 0, inv[np.maximum(parent, 0)], -1),
            feeder.levels,
        )
        self.b_slack = _slack_injection(feeder)[order]
        self.order, self.inv = tuple(order.tolist()), tuple(inv.tolist())

    def _solve(self, b):
        return self.tree.solve(b[:, None])[:, 0]

    def start(self):
        w = self._solve(-self.b_slack)
        return jnp.concatenate([w.real, w.imag])

    def step(self, x, p, q, scale=None):
        # One flat iterate (not a stacked (2, N) one, which `vmap` would transpose on
        # every step); the loads' currents in real arithmetic.
        n, order = p.shape[-1], np.asarray(self.order)
        ir, ii = _load_currents(
            (p / self.base_mva)[order], (q / self.base_mva)[order], x[:n], x[n:]
        )
        vn = self._solve(-jax.lax.complex(ir, ii) - self.b_slack)
        return jnp.concatenate([vn.real, vn.imag])

    def voltage(self, x) -> Complex[Array, " n"]:
        """The complex bus voltages (p.u., bus order) of an iterate."""
        n = x.shape[-1] // 2
        return jax.lax.complex(x[:n], x[n:])[np.asarray(self.inv)]

    def volts(self, x):
        return jnp.abs(self.voltage(x))

    def result(self, result, x):
        return physical_result(result, self.voltage(x))


def radial_map(feeder: Feeder, method: str = "auto") -> _RadialDense | _RadialTree:
    """One iteration of the exact radial power flow,
    `V <- Y_rr^{-1} (-conj(S / V) - Y_rs V_s)`, dense or as a tree sweep (`method`)."""
    kind = resolve_method(feeder.n_bus, method, DENSE_MAX_BUSES)
    return _RadialDense(feeder) if kind == "dense" else _RadialTree(feeder)


@top_level_blocks(("p", "q"), feeder_rows(128))
@eqx.filter_jit
def power_flow(
    feeder: Feeder,
    p: Float[ArrayLike, "*batch n"],
    q: Float[ArrayLike, "*batch n"],
    *,
    method: str = "auto",
    tol: float = 1e-11,
    max_steps: int = 100,
    chunk_size: int | None = None,
    mesh: Mesh | None = None,
) -> PowerFlowSolution:
    """Exact AC power flow of a radial feeder, batched, jitted and differentiable.

    **Arguments:**

    - `feeder`: a [`neogrid_jax.Feeder`][].
    - `p`, `q`: net loads (MW / MVAr, consumption positive), shape `(N,)` or `(B, N)`.
    - `method`: `"tree"` (O(N) tree sweeps), `"dense"` (dense impedance products) or
        `"auto"` (dense up to 128 buses). `"sweep"` is the tree's deprecated old name.
    - `tol`: stop when the voltage update is below `tol` p.u. (per scenario).
    - `max_steps`: maximum sweeps; scenarios that do not converge (e.g. loads beyond
        voltage collapse, or non-finite input) are flagged and returned as NaN.
    - `chunk_size`: scenarios solved together on each device (vectorised); each chunk
        stops when its own scenarios have converged. Default: 128, fewer on feeders of
        more than 512 buses so that a chunk stays in the CPU caches (65,536
        bus-scenarios, at least 4, per host: `k` CPU devices of this process in the mesh
        each take a `k`-th).
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device, [`neogrid_jax.default_mesh`][]). Each scenario stops on its own
        criterion, so the result depends on how the batch (or `chunk_size`) is split
        only to round-off (a shorter chunk may round differently). Called from the top
        level with concrete `(B, N)` arrays, the batch runs in blocks of 16 chunks per
        device, one compiled call each: a new batch size does not compile again.

    **Returns:**

    A [`neogrid_jax.PowerFlowSolution`][]. Gradients of `v` with respect to `p` and `q`
    come from implicit differentiation at the solution.

    **Raises:**

    `ValueError` for loads of the wrong shape or dtype or an empty batch, an unknown
    `method`, or a `tol` that is not positive or that the loads' dtype cannot meet
    (float32 without `jax_enable_x64`).
    """
    p, q = check_pq(p, q, feeder.n_bus, what=f"feeder {feeder.name!r}")
    check_tol(tol, p.dtype)
    zmap = radial_map(feeder, method)
    solver = Picard(rtol=0.0, atol=tol, max_steps=max_steps)

    def solve(pp, qq, batched):  # one scenario, or a chunk of them as rows of one loop
        run, each = (fixed_point_rows, jax.vmap) if batched else (fixed_point, lambda f: f)
        sol = run(
            lambda x, pq: zmap.step(x, *pq), zmap.start(), (pp, qq), solver=solver, throw=False
        )
        v = each(zmap.voltage)(sol.value)
        return v, each(physical_result)(sol.result, v), sol.stats

    if p.ndim == 2:
        v, result, stats = chunked(
            lambda pp, qq: solve(pp, qq, True),
            mesh,
            default_chunk(chunk_size, feeder.n_bus, 128, mesh),
            p,
            q,
            rows=True,
        )
    else:
        v, result, stats = solve(p, q, False)
    ok = (result == RESULTS.successful)[..., None]
    vm = jnp.where(ok, jnp.abs(v), jnp.nan).astype(p.dtype)
    va = jnp.where(ok, jnp.angle(v), jnp.nan).astype(p.dtype)
    return PowerFlowSolution(vm, va, result, stats.steps, stats.residual)


@exact_power_flow.register
def _(feeder: Feeder, p, q, *, tol: float | None = None, mesh=None, load_scale=None):
    if load_scale is not None:
        raise ValueError(
            "`load_scale`: a radial feeder's loads are `p`, `q` themselves; scale them there."
        )
    return power_flow(feeder, p, q, tol=1e-11 if tol is None else tol, mesh=mesh)


@power_flow_map.register
def _(feeder: Feeder):
    return radial_map(feeder)
