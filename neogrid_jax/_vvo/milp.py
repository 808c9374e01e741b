"""VVO's optimisation problems through cvxpy + HiGHS: the one module that imports cvxpy.

    min_{q_g}  sum_i |v_i - 1|   s.t.  v = f(p, q - q_g|_D),  q_min <= q_g <= q_max

For a linear model (LinDistFlow, its multiphase counterpart) and least squares `f` is
affine in `q_g`: an LP ([`LinearVVO`][]). For the one-hidden-layer ReLU network each hidden
unit `h = relu(z)`, `z` affine in `q_g`, gets exact pre-activation bounds `[L, U]` over the
`q_g` box (interval arithmetic is exact for one layer); units with `L >= 0` or `U <= 0`
are linear there and get no binary, the others the big-M constraints
`h >= z, h >= 0, h <= z - L (1 - b), h <= U b` ([`ReluVVO`][]). The objective is
`sum (t+ + t-)` with `v - 1 = t+ - t-`, `t+, t- >= 0`. Each problem is built once with cvxpy
Parameters (DPP) and re-solved per scenario; every answer is verified against the
surrogate itself.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._errors import VVOError, deprecated, renamed
from .._grids.base import AbstractFeeder
from .._highs import INF, HighsLP, silence_highs_banner
from .._powerflow.linear import LinDistFlow, LinearModel
from .._surrogates import MLP, LeastSquares
from .._tree_mlp import TreeMLP
from .fast_path import (
    BOUND_MARGIN,
    ENUMERATE_MAX_FREE,
    BoundTightening,
    FastPathError,
    IncumbentSearch,
    whole_grid,
)
from .relu import ReluNet
from .solution import (
    VERIFY_TOL,
    AbstractVVO,
    VVOSolution,
    check_inputs,
    no_load_scale,
    var_limits,
    verify_vvo,
)

MIP_ABS_GAP = 1e-10
DUAL_GAP_TOL = 1e-8  # the most a DenseDualLP answer may lie above its dual bound (relative)


@contextlib.contextmanager
def _quiet_cvxpy():
    """cvxpy 1.8 finds a sum's shape by summing `np.empty(shape)`, whose garbage may hold
    NaNs: a spurious "invalid value encountered in reduce". Silence that one warning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "invalid value encountered in reduce", RuntimeWarning)
        yield


class DenseMap:
    """`G q_g` with a dense sensitivity matrix `G` (N, d)."""

    def __init__(self, g: np.ndarray):
        self.g = g

    def expression(self, qg):
        """`(G q_g, constraints)` as cvxpy objects."""
        return self.g @ qg, []


class DenseDualLP:
    """`min_q sum_i |c_i + (G q)_i - 1|` over the box `lo <= q <= hi`, as its dual in HiGHS:

        max  r^T lam - hi^T a + lo^T b   s.t.  G^T lam - a + b = 0,  -1 <= lam <= 1,  a, b >= 0

    with `r = 1 - c`. It has one row per DER instead of one per bus (956 against 5,478 on
    SimBench MV+LV rural, where the dense least-squares LP took 20 to 72 s through cvxpy
    and its dual 6 to 16 s). The primal `q` is the rows' duals. Every scenario starts from
    scratch, so an answer does not depend on the order of the scenarios or on the worker.

    `solve` returns `(q, objective)`, the objective the primal's own at the clipped `q`, or
    `None` if HiGHS ends without an optimum or that objective exceeds the dual's by more
    than `DUAL_GAP_TOL` (relative): the duality gap certifies the answer.
    """

    def __init__(self, g: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        n, d = g.shape
        a = sp.hstack([sp.csc_matrix(g.T), -sp.eye(d), sp.eye(d)], format="csc")
        col_lo = np.concatenate([-np.ones(n), np.zeros(2 * d)])
        col_hi = np.concatenate([np.ones(n), np.full(2 * d, np.inf)])
        self.lp = HighsLP(a, np.zeros(d), np.zeros(d), col_lo, col_hi)
        self.g, self.lo, self.hi = g, lo, hi

    def solve(self, c: np.ndarray, time_limit: float | None = None):
        h = self.lp.highs
        h.clearSolver()
        h.setOptionValue("time_limit", INF if time_limit is None else float(time_limit))
        out = self.lp.solve(np.concatenate([1 - c, -self.hi, self.lo]), maximise=True)
        if out is None:
            return None
        q = np.clip(np.asarray(self.lp.last_solution.row_dual, dtype=np.float64), self.lo, self.hi)
        f = float(np.abs(c + self.g @ q - 1).sum())
        if f - out[1] > DUAL_GAP_TOL * (1 + abs(out[1])):
            return None
        return q, f


class BranchFlowMap:
    """LinDistFlow's `X[:, D] q_g` through the tree's branch flows, with O(N) nonzeros.

    `X = T diag(w) T^T` (`T` the path matrix, `w = x / base_mva` per branch), so
    `X[:, D] q_g = T (w Q)` with `Q = T^T[:, D] q_g` the DER vars below each branch:
    `Q_k - sum_{children c} Q_c = q_g` at a DER bus (0 elsewhere) and
    `u_i - u_{parent(i)} = w_i Q_i`, two sparse rows per bus instead of one dense row of
    `d` sensitivities (on SimBench MV+LV rural, 5,478 x 956).
    """

    def __init__(self, parent: np.ndarray, w: np.ndarray, der: np.ndarray):
        n = parent.size
        child = np.nonzero(parent >= 0)[0]
        # A = I - C, C[k, c] = 1 where parent(c) = k: A Q = S q_g and A^T u = w Q
        self.a = sp.eye(n, format="csr") - sp.csr_matrix(
            (np.ones(child.size), (parent[child], child)), shape=(n, n)
        )
        self.s = sp.csr_matrix((np.ones(der.size), (der, np.arange(der.size))), shape=(n, der.size))
        self.w = w
        self.parent, self.der = parent, der

    def apply(self, qg: np.ndarray) -> np.ndarray:
        """`X[:, D] q_g` by the same two tree passes, in numpy (for the check)."""
        flows = spla.spsolve(self.a.tocsc(), self.s @ qg)
        return spla.spsolve(self.a.T.tocsc(), self.w * flows)

    def expression(self, qg):
        import cvxpy as cp

        n = self.w.size
        flows = cp.Variable(n, name="Q")
        u = cp.Variable(n, name="u")
        return u, [self.a @ flows == self.s @ qg, self.a.T @ u == cp.multiply(self.w, flows)]


@functools.singledispatch
def affine_in_qg(model, feeder: AbstractFeeder):
    """`(c, G)` with `v = c(p, q) + G q_g` for a model affine in the DERs' vars (`G` a
    [`DenseMap`][] or a sparse [`BranchFlowMap`][]), or `None`."""
    return None


@affine_in_qg.register
def _(model: LinearModel, feeder: AbstractFeeder):
    return _affine(model, np.asarray(model.X)[:, np.asarray(feeder.der_buses)])


@affine_in_qg.register
def _(model: LinDistFlow, feeder: AbstractFeeder):
    # The branch-flow form where the model's X is the feeder's path matrix form (checked on
    # a random vector to 1e-12 relative; a model given its own X keeps the dense rows).
    der = np.asarray(feeder.der_buses)
    g = np.asarray(model.X)[:, der]
    parent = np.asarray(getattr(feeder, "parent_static", ()), dtype=np.int64)
    if parent.size != feeder.n_bus:
        return _affine(model, g)
    tree = BranchFlowMap(parent, np.asarray(feeder.x) / feeder.base_mva, der)
    probe = np.random.default_rng(0).uniform(-1, 1, der.size)
    dense = g @ probe
    if np.max(np.abs(tree.apply(probe) - dense)) > 1e-12 * (1 + np.max(np.abs(dense))):
        return _affine(model, g)
    return model_voltages(model), tree


@affine_in_qg.register
def _(model: LeastSquares, feeder: AbstractFeeder):
    der = np.asarray(feeder.der_buses)
    return _affine(model, -np.asarray(model.W)[:, feeder.n_bus + der])


def model_voltages(model):
    """The model's voltages `c(p, q)` as numpy (the `q_g = 0` part of `v`)."""

    def c(p, q):
        return np.asarray(model(jnp.asarray(p), jnp.asarray(q)))

    return c


def _affine(model, g):
    return model_voltages(model), DenseMap(g)


class VVOProblem(AbstractVVO):
    """A VVO problem for one model and feeder, built once and re-solved per scenario.

    [`vvo_problem`][]`(model, feeder, ...)` builds the problem of the model's kind: an LP
    ([`LinearVVO`][]) for `LinDistFlow`, `MultiphaseLinear` and `LeastSquares`, a big-M MILP
    ([`ReluVVO`][]) for a one-hidden-layer ReLU `MLP` or a `TreeMLP`. (`VVOProblem(model,
    feeder)` did the same and is deprecated; the subclasses are built directly.)

    For the ReLU network the solve has three stages, each of which can be switched off:

    1. `incumbent`: a feasible point from a walk over the network's linear pieces (a few
       region LPs in HiGHS); its objective becomes HiGHS's `objective_bound`, a cutoff of the
       MILP.
    2. `tighten_rounds`: rounds of bound tightening: each free unit's pre-activation is
       minimised or maximised over the LP relaxation with the cutoff, which fixes most
       units (no binary) and shrinks the big-M of the rest. The bounds are valid for every
       point at least as good as the incumbent, so no optimum is lost.
    3. the big-M MILP through cvxpy + HiGHS with those bounds; with `heuristics=False`
       (the default when an incumbent is known) HiGHS's primal heuristics (RENS, RINS,
       root reduced cost, feasibility jump, ZI round, shifting) are off, since the
       incumbent already is the best point they could find.

    Checks: the incumbent's objective is recomputed from the network, the incumbent must
    satisfy the tightened bounds, the MILP's objective may not exceed the incumbent's, and
    the answer is verified against the surrogate. If any fails, the scenario is re-solved
    as the plain interval-bound MILP and the solution is marked `fallback=True`.

    **Arguments:**

    - `model`: `LinDistFlow`, `MultiphaseLinear`, `LeastSquares` or a one-hidden-layer
        `MLP`.
    - `feeder`: the feeder (DER buses and var limits).
    - `big_m`: `None` for exact per-scenario bounds (default), or a number for a naive
        uniform big-M with a binary on every hidden unit (for comparison; no fast path).
    - `incumbent`: run stage 1 (the MLP only).
    - `tighten_rounds`: rounds of stage 2 (0 switches it off; it needs the incumbent).
    - `dual_bounds`: in stage 2, bound the other units from each LP's duals, and first
        from the relaxation's reduced costs under the cutoff (Lagrangian bounds at the
        best scaling of the duals, after Gleixner et al. 2017), and fix those they settle
        without an LP of their own (on IEEE 33, 33 bound LPs per scenario instead of 56).
    - `heuristics`: HiGHS's MIP heuristics on or off (`None`: off when an incumbent is
        known).
    """

    def __new__(cls, model, feeder: AbstractFeeder, **options):
        if cls is VVOProblem:  # the old factory: `vvo_problem` is the plain one
            deprecated("VVOProblem(model, feeder)", "vvo_problem(model, feeder)", stacklevel=3)
            cls = _problem_kind(model)
        return super().__new__(cls)

    def __init__(
        self,
        model,
        feeder: AbstractFeeder,
        *,
        big_m: float | None = None,
        incumbent: bool = True,
        tighten_rounds: int = 2,
        dual_bounds: bool = True,
        heuristics: bool | None = None,
    ):
        import cvxpy as cp

        self._t0 = time.perf_counter()
        model_n = getattr(model, "n_bus", None)
        if model_n is not None and model_n != feeder.n_bus:
            raise ValueError(f"The model has {model_n} buses but the feeder has {feeder.n_bus}.")
        if int(tighten_rounds) != tighten_rounds or tighten_rounds < 0:
            raise ValueError(
                f"`tighten_rounds` must be a non-negative integer, got {tighten_rounds}."
            )
        if tighten_rounds and not incumbent:
            raise ValueError("Bound tightening needs the incumbent's cutoff: set `incumbent=True`.")
        self.model, self.feeder, self.big_m = model, feeder, big_m
        self.lo, self.hi = var_limits(feeder)
        n = feeder.n_bus
        self.qg = cp.Variable(self.lo.size, name="q_g", bounds=[self.lo, self.hi])
        self._t_up = cp.Variable(n, nonneg=True, name="t_up")
        self._t_dn = cp.Variable(n, nonneg=True, name="t_dn")

    def _finish(self, v, cons) -> None:
        """The objective `sum (t+ + t-)` with `v - 1 = t+ - t-`, as a DPP problem."""
        import cvxpy as cp

        self.v = v
        cons = [*cons, v - 1 == self._t_up - self._t_dn]
        with _quiet_cvxpy():
            self.problem = cp.Problem(cp.Minimize(cp.sum(self._t_up) + cp.sum(self._t_dn)), cons)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - construction guarantees it
            raise RuntimeError("internal error: the VVO problem is not DPP")
        self.build_time = time.perf_counter() - self._t0

    def _options(self, solver: str, time_limit, mip_gap, heuristics: bool, cutoff=None) -> dict:
        opts = {}
        if solver == "HIGHS" and time_limit is not None:
            opts["time_limit"] = float(time_limit)
        elif solver == "SCIP":
            params = {"limits/gap": float(mip_gap)}
            if time_limit is not None:
                params["limits/time"] = float(time_limit)
            opts["scip_params"] = params
        return opts

    def _run(self, solver, opts) -> tuple[np.ndarray, np.ndarray, float, str, float]:
        import cvxpy as cp

        if solver == "HIGHS":
            silence_highs_banner()
        try:
            with _quiet_cvxpy():
                # No warm start: cvxpy would hand HiGHS the previous scenario's solution.
                self.problem.solve(solver=solver, warm_start=False, **opts)
        except cp.error.SolverError as e:
            raise VVOError(f"The solver {solver} failed: {e}") from e
        status = self.problem.status
        if status in ("infeasible", "infeasible_inaccurate", "unbounded"):
            raise VVOError(f"The VVO problem is {status}.")
        if self.qg.value is None:
            raise VVOError(f"The solver returned no solution (status {status!r}).")
        q_g = np.asarray(self.qg.value, dtype=np.float64)
        v = np.asarray(self.v.value, dtype=np.float64).reshape(-1)
        return q_g, v, float(self.problem.value), status, self._gap()

    def _gap(self) -> float:
        return 0.0

    def solve(
        self,
        p,
        q,
        *,
        load_scale=None,
        cvxpy_solver: str = "HIGHS",
        time_limit: float | None = None,
        mip_gap: float = 1e-7,
        verify: bool = True,
        solver: str | None = None,
    ) -> VVOSolution:
        """Solve for one scenario; see [`neogrid_jax.solve_vvo`][] (`solver` is the
        deprecated old name of `cvxpy_solver`; `load_scale` is refused: a surrogate sees
        per-bus net loads)."""
        no_load_scale(load_scale)
        cvxpy_solver = renamed(
            cvxpy_solver, solver, "solve(solver=...)", "solve(cvxpy_solver=...)", "HIGHS"
        )
        p, q = check_inputs(self.model, self.feeder, p, q)
        return self._solve(p, q, cvxpy_solver.upper(), time_limit, mip_gap, verify)

    def _solve(self, p, q, solver, time_limit, mip_gap, verify) -> VVOSolution:
        raise NotImplementedError

    def _checked(self, p, q, sol: VVOSolution, verify: bool) -> VVOSolution:
        """`sol` once `verify_vvo` passes it (raises `VVOError` otherwise)."""
        if verify:
            verify_vvo(self.model, self.feeder, p, q, sol)
        return sol


@functools.singledispatch
def _problem_kind(model) -> type[VVOProblem]:
    raise ValueError(
        f"solve_vvo supports LinDistFlow, MultiphaseLinear, LeastSquares and one-hidden-layer "
        f"ReLU MLP models; got {type(model).__name__}."
    )


class LinearVVO(VVOProblem):
    """VVO on a model affine in the DERs' vars: an LP."""

    def __init__(self, model, feeder: AbstractFeeder, **options):
        super().__init__(model, feeder, **options)
        self._c_fn, self._g = affine_in_qg(model, feeder)
        self.fast = None
        # A whole grid's dense LP (least squares) goes to HiGHS as its dual; cvxpy's
        # problem is built only if that fails or another solver is asked for.
        self.dual = None
        if isinstance(self._g, DenseMap) and whole_grid(feeder.n_bus):
            self.dual = DenseDualLP(self._g.g, self.lo, self.hi)
            self.build_time = time.perf_counter() - self._t0
        else:
            self._build()

    def _build(self) -> None:
        import cvxpy as cp

        self.c = cp.Parameter(self.feeder.n_bus, name="c")
        gq, cons = self._g.expression(self.qg)
        self._finish(self.c + gq, cons)

    def _solve(self, p, q, solver, time_limit, mip_gap, verify) -> VVOSolution:
        t0 = time.perf_counter()
        c = self._c_fn(p, q)
        if self.dual is not None and solver == "HIGHS":
            out = self.dual.solve(c, time_limit)
            if out is not None:
                q_g, obj = out
                t = time.perf_counter() - t0
                sol = VVOSolution(
                    q_g=q_g,
                    v_model=c + self._g.g @ q_g,
                    objective=obj,
                    status="optimal",
                    solve_time=t,
                    n_binary=0,
                    gap=0.0,
                    stage_times={"dual": t},
                )
                return self._checked(p, q, sol, verify)
        fallback = self.dual is not None and solver == "HIGHS"
        if not hasattr(self, "problem"):
            self._build()
        self.c.value = c
        q_g, v, obj, status, gap = self._run(solver, self._options(solver, time_limit, 0, True))
        sol = VVOSolution(
            q_g=q_g,
            v_model=v,
            objective=obj,
            status=status,
            solve_time=time.perf_counter() - t0,
            n_binary=0,
            gap=gap,
            fallback=fallback,
        )
        return self._checked(p, q, sol, verify)


class ReluVVO(VVOProblem):
    """VVO on a one-hidden-layer ReLU network: a big-M MILP with exact bounds, after the
    incumbent and bound-tightening stages (see [`VVOProblem`][])."""

    def __init__(
        self,
        model: MLP,
        feeder: AbstractFeeder,
        *,
        big_m: float | None = None,
        incumbent: bool = True,
        tighten_rounds: int = 2,
        dual_bounds: bool = True,
        heuristics: bool | None = None,
    ):
        import cvxpy as cp

        super().__init__(
            model,
            feeder,
            big_m=big_m,
            incumbent=incumbent,
            tighten_rounds=tighten_rounds,
            dual_bounds=dual_bounds,
            heuristics=heuristics,
        )
        if isinstance(model, MLP) and len(model.weights) != 2:
            raise ValueError(
                f"The VVO MILP supports a ReLU MLP with exactly one hidden layer; got "
                f"hidden={model.hidden}."
            )
        self.net = net = ReluNet(model, feeder)
        k = net.k
        self.search = self.tightening = None
        if incumbent and big_m is None:
            self.search = IncumbentSearch(net, self.lo, self.hi)
            self.tightening = BoundTightening(
                net, self.lo, self.hi, rounds=int(tighten_rounds), lagrangian=bool(dual_bounds)
            )
        self.fast = self.search is not None
        self.z0 = cp.Parameter(k, name="z0")
        self.lpar = cp.Parameter(k, name="L", nonpos=True)
        self.upar = cp.Parameter(k, name="U", nonneg=True)
        self.blo = cp.Parameter(k, name="b_lo")
        self.bhi = cp.Parameter(k, name="b_hi")
        h = cp.Variable(k, nonneg=True, name="h")
        b = cp.Variable(k, boolean=True, name="b")
        z = self.z0 + net.a @ self.qg
        cons = [
            h >= z,
            h <= z - self.lpar + cp.multiply(self.lpar, b),
            h <= cp.multiply(self.upar, b),
            b >= self.blo,
            b <= self.bhi,
        ]
        self.heuristics = (not self.fast) if heuristics is None else bool(heuristics)
        # the output offset: a constant for the dense network, the linear part's voltages
        # at each scenario's loads for the topology-aware one
        self.b2 = cp.Parameter(feeder.n_bus, name="b2")
        v = net.w2 @ h + self.b2
        if net.g is not None:
            v = v + net.g @ self.qg
        self._finish(v, cons)

    def _set_bounds(self, z0, low, up) -> int:
        """Set the MILP's parameters; returns the number of free binaries."""
        if self.big_m is not None:
            low = np.minimum(low, -self.big_m)
            up = np.maximum(up, self.big_m)
            free = np.ones_like(low, dtype=bool)
            self.blo.value = np.zeros_like(low)
            self.bhi.value = np.ones_like(low)
        else:
            active, inactive = low >= 0, up <= 0
            free = ~(active | inactive)
            self.blo.value = active.astype(float)
            self.bhi.value = (~inactive).astype(float)
        self.z0.value = z0
        self.b2.value = self.net.b2
        self.lpar.value = np.minimum(low, 0.0)
        self.upar.value = np.maximum(up, 0.0)
        return int(free.sum())

    def _options(self, solver: str, time_limit, mip_gap, heuristics: bool, cutoff=None) -> dict:
        opts = super()._options(solver, time_limit, mip_gap, heuristics, cutoff)
        if solver == "HIGHS":
            # HiGHS also stops at an absolute gap (default 1e-6, i.e. 5e-5 relative on IEEE
            # 33's objectives of about 0.02): keep it below the relative one.
            opts.update(mip_rel_gap=float(mip_gap), mip_abs_gap=MIP_ABS_GAP)
            if cutoff is not None:  # prune every node worse than the incumbent
                opts["objective_bound"] = float(cutoff)
            if not heuristics:  # every primal heuristic: the incumbent is known
                opts.update(
                    mip_heuristic_run_rens=False,
                    mip_heuristic_run_rins=False,
                    mip_heuristic_run_root_reduced_cost=False,
                    mip_heuristic_run_feasibility_jump=False,
                    mip_heuristic_run_zi_round=False,
                    mip_heuristic_run_shifting=False,
                )
        return opts

    def _gap(self) -> float:
        extra = getattr(getattr(self.problem, "solver_stats", None), "extra_stats", None)
        if extra is None:
            return 0.0
        raw = (
            extra.get("mip_gap", 0.0) if isinstance(extra, dict) else getattr(extra, "mip_gap", 0.0)
        )
        return float(raw or 0.0)

    def _fast_bounds(self, z0, low, up, times):
        """Stages 1 and 2: the incumbent's objective (cutoff) and the tightened bounds."""
        t0 = time.perf_counter()
        inc = self.search.find(z0, low, up)
        q_inc, ub = inc.q, inc.objective
        cutoff = ub + BOUND_MARGIN * (1 + ub)
        times["incumbent"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        low, up, counts = self.tightening.tighten(z0, low, up, inc, cutoff)
        times["tighten"] = time.perf_counter() - t0
        z_inc = z0 + self.net.a @ q_inc
        slack = BOUND_MARGIN * (1 + np.abs(z_inc))
        if np.any(z_inc < low - slack) or np.any(z_inc > up + slack):
            raise FastPathError("the incumbent violates the tightened bounds")
        return low, up, ub, cutoff, counts, inc

    def _solve(self, p, q, solver, time_limit, mip_gap, verify) -> VVOSolution:
        t0 = time.perf_counter()
        z0 = self.net.z0(p, q)
        low, up = self.net.interval_bounds(z0, self.lo, self.hi)
        n_interval = int(np.sum((low < 0) & (up > 0)))
        times: dict = {}
        if self.fast:
            try:
                return self._solve_fast(
                    p, q, z0, low, up, solver, time_limit, mip_gap, verify, t0, n_interval, times
                )
            except (FastPathError, VVOError):
                pass  # fall back to the plain interval-bound MILP below
        t1 = time.perf_counter()
        n_bin = self._set_bounds(z0, low, up)
        q_g, v, obj, status, gap = self._run(
            solver, self._options(solver, time_limit, mip_gap, self.heuristics or self.fast)
        )
        times["milp"] = time.perf_counter() - t1
        sol = VVOSolution(
            q_g=q_g,
            v_model=v,
            objective=obj,
            status=status,
            solve_time=time.perf_counter() - t0,
            n_binary=n_bin,
            gap=gap,
            n_binary_interval=n_interval,
            fallback=self.fast,
            stage_times=times,
        )
        return self._checked(p, q, sol, verify)

    def _solve_fast(
        self, p, q, z0, low, up, solver, time_limit, mip_gap, verify, t0, n_interval, times
    ) -> VVOSolution:
        low, up, ub, cutoff, counts, inc = self._fast_bounds(z0, low, up, times)
        n_free = int(np.sum((low < 0) & (up > 0)))
        if whole_grid(self.net.n) and n_free <= ENUMERATE_MAX_FREE:
            return self._solve_by_regions(
                p, q, z0, low, up, ub, inc, verify, t0, n_free, n_interval, times, counts
            )
        t1 = time.perf_counter()
        n_bin = self._set_bounds(z0, low, up)
        q_g, v, obj, status, gap = self._run(
            solver, self._options(solver, time_limit, mip_gap, self.heuristics, cutoff)
        )
        times["milp"] = time.perf_counter() - t1
        if status != "optimal":
            raise FastPathError(f"the MILP ended {status!r}")
        if obj > ub + VERIFY_TOL * max(1, self.feeder.n_bus):
            raise FastPathError("the MILP's objective exceeds the incumbent's")
        sol = VVOSolution(
            q_g=q_g,
            v_model=v,
            objective=obj,
            status=status,
            solve_time=time.perf_counter() - t0,
            n_binary=n_bin,
            gap=gap,
            n_binary_interval=n_interval,
            stage_times=times,
            n_bound_lp=counts[0],
            n_dual_settled=counts[1],
        )
        return self._checked(p, q, sol, verify)

    def _solve_by_regions(
        self, p, q, z0, low, up, ub, inc, verify, t0, n_free, n_interval, times, counts
    ) -> VVOSolution:
        """A whole grid's MILP with at most `ENUMERATE_MAX_FREE` free binaries: the best of
        the free units' region LPs (exact; see `IncumbentSearch.best_region`)."""
        t1 = time.perf_counter()
        best = self.search.best_region(z0, low, up, inc)
        times["regions"] = time.perf_counter() - t1
        if best is None:
            raise FastPathError("no region LP of the free units has an optimum")
        q_g, obj = best
        if obj > ub + VERIFY_TOL * max(1, self.feeder.n_bus):
            raise FastPathError("the best region's objective exceeds the incumbent's")
        v = self.net.voltages(z0, q_g)
        sol = VVOSolution(
            q_g=q_g,
            v_model=v,
            objective=obj,
            status="optimal",
            solve_time=time.perf_counter() - t0,
            n_binary=n_free,
            gap=0.0,
            n_binary_interval=n_interval,
            stage_times=times,
            n_bound_lp=counts[0],
            n_dual_settled=counts[1],
        )
        return self._checked(p, q, sol, verify)


_problem_kind.register(LinearModel, lambda model: LinearVVO)
_problem_kind.register(LeastSquares, lambda model: LinearVVO)
_problem_kind.register(MLP, lambda model: ReluVVO)
_problem_kind.register(TreeMLP, lambda model: ReluVVO)


def vvo_problem(model, feeder: AbstractFeeder, **options) -> VVOProblem:
    """The VVO problem of a surrogate's kind, built once and re-solved per scenario.

    **Arguments:**

    - `model`: `LinDistFlow`, `MultiphaseLinear`, `LeastSquares` (an LP,
        [`LinearVVO`][]), a one-hidden-layer ReLU `MLP` or a `TreeMLP` (the big-M MILP,
        [`ReluVVO`][]).
    - `feeder`: the feeder (DER buses and var limits).
    - `options`: the problem's own (see [`VVOProblem`][]).

    **Raises:**

    `ValueError` for a model of another kind.
    """
    return _problem_kind(model)(model, feeder, **options)


def solve_vvo(
    model,
    feeder: AbstractFeeder,
    p,
    q,
    *,
    cvxpy_solver: str = "HIGHS",
    time_limit: float | None = None,
    mip_gap: float = 1e-7,
    solver: str | None = None,
) -> VVOSolution:
    """Solve the VVO problem for one scenario with the surrogate embedded.

    For many scenarios build a [`neogrid_jax.VVOProblem`][] once and call its `solve`.

    **Arguments:**

    - `model`: `LinDistFlow`, `MultiphaseLinear`, `LeastSquares` (an LP) or a
        one-hidden-layer ReLU `MLP` (a big-M MILP with exact bounds).
    - `feeder`: DER buses and var limits.
    - `p`, `q`: the scenario's net loads (MW / MVAr), shape `(N,)`.
    - `cvxpy_solver`: a cvxpy solver name (`"HIGHS"`; `"SCIP"` if pyscipopt is installed).
    - `time_limit`: seconds; `mip_gap`: relative MIP gap.
    - `solver`: the deprecated old name of `cvxpy_solver`.

    **Returns:**

    A verified [`neogrid_jax.VVOSolution`][]. Raises `VVOError` if infeasible, without an
    incumbent, on solver errors, or if the answer fails verification.
    """
    cvxpy_solver = renamed(
        cvxpy_solver, solver, "solve_vvo(solver=...)", "solve_vvo(cvxpy_solver=...)", "HIGHS"
    )
    return vvo_problem(model, feeder).solve(
        p, q, cvxpy_solver=cvxpy_solver, time_limit=time_limit, mip_gap=mip_gap
    )
