"""Volt-var optimisation: the surrogate embedded in an LP / big-M MILP (cvxpy + HiGHS).

    min_{q_g}  sum_i |v_i - 1|   s.t.  v = f(p, q - q_g|_D),  q_min <= q_g <= q_max

For LinDistFlow and least squares `f` is affine in `q_g` (an LP). For the one-hidden-layer
ReLU network each hidden unit `h = relu(z)`, `z` affine in `q_g`, gets exact pre-activation
bounds `[L, U]` over the `q_g` box (interval arithmetic is exact for one layer); units with
`L >= 0` or `U <= 0` are linear there and get no binary, the others the big-M constraints
`h >= z, h >= 0, h <= z - L (1 - b), h <= U b`. Each problem is built once with cvxpy
Parameters (DPP) and re-solved per scenario; every answer is verified against the
surrogate itself.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._feeder import Feeder
from ._metrics import Table, deviation_stats
from ._powerflow import power_flow
from ._surrogates import MLP, LeastSquares, LinDistFlow

VERIFY_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class VVOSolution:
    """One VVO solve.

    **Fields:** `q_g` (MVAr per DER), `v_model` (the surrogate's voltages at `q_g`),
    `objective` (sum |v_model - 1|), `status`, `solve_time` (s, including the parameter
    update), `n_binary` (binaries actually free in this scenario), `gap` (relative MIP gap).
    """

    q_g: np.ndarray
    v_model: np.ndarray
    objective: float
    status: str
    solve_time: float
    n_binary: int
    gap: float


class VVOError(RuntimeError):
    """A VVO solve failed: infeasible, no incumbent, solver error, or failed verification."""


def _affine_in_qg(model, feeder: Feeder):
    """(v = c(p, q) + G q_g): returns (c function, G) for affine models."""
    der = np.asarray(feeder.der_buses)
    n = feeder.n_bus
    if isinstance(model, LinDistFlow):
        g = np.asarray(model.X)[:, der]

        def c(p, q):
            return np.asarray(model(jnp.asarray(p), jnp.asarray(q)))

        return c, g
    if isinstance(model, LeastSquares):
        w = np.asarray(model.W)
        g = -w[:, n + der]

        def c(p, q):
            return np.asarray(model(jnp.asarray(p), jnp.asarray(q)))

        return c, g
    return None


def _check_inputs(model, feeder, p, q):
    n = feeder.n_bus
    model_n = getattr(model, "n_bus", None)
    if model_n is not None and model_n != n:
        raise ValueError(f"The model has {model_n} buses but the feeder has {n}.")
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.shape != (n,) or q.shape != (n,):
        raise ValueError(f"`p` and `q` must have shape ({n},); got {p.shape} and {q.shape}.")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("`p` and `q` must be finite.")
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("The feeder's var limits `q_min`, `q_max` must be finite.")
    if np.any(lo > hi):
        raise ValueError("The feeder's var limits are inverted (`q_min` > `q_max`).")
    return p, q


class VVOProblem:
    """A VVO problem for one model and feeder, built once and re-solved per scenario.

    **Arguments:**

    - `model`: `LinDistFlow`, `LeastSquares` or a one-hidden-layer `MLP`.
    - `feeder`: the feeder (DER buses and var limits).
    - `big_m`: `None` for exact per-scenario bounds (default), or a number for a naive
        uniform big-M with a binary on every hidden unit (for comparison).
    """

    def __init__(self, model, feeder: Feeder, *, big_m: float | None = None):
        import cvxpy as cp

        t0 = time.perf_counter()
        model_n = getattr(model, "n_bus", None)
        if model_n is not None and model_n != feeder.n_bus:
            raise ValueError(f"The model has {model_n} buses but the feeder has {feeder.n_bus}.")
        self.model = model
        self.feeder = feeder
        self.big_m = big_m
        der = np.asarray(feeder.der_buses)
        self.der = der
        n, d = feeder.n_bus, der.size
        self.lo, self.hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
        self.qg = cp.Variable(d, name="q_g")
        t = cp.Variable(n, name="t")
        cons = [self.qg >= self.lo, self.qg <= self.hi]
        affine = _affine_in_qg(model, feeder)
        if affine is not None:
            self.kind = "lp"
            self._c_fn, g = affine
            self.c = cp.Parameter(n, name="c")
            v = self.c + g @ self.qg
        elif isinstance(model, MLP):
            if len(model.weights) != 2:
                raise ValueError(
                    f"The VVO MILP supports a ReLU MLP with exactly one hidden layer; got "
                    f"hidden={model.hidden}."
                )
            self.kind = "milp"
            w1, b1, w2, b2 = (np.asarray(a) for a in model.affine_relu())
            self._w1, self._b1 = w1, b1
            k = w1.shape[0]
            self._a = -w1[:, n + der]  # z = z0 + A q_g
            self.z0 = cp.Parameter(k, name="z0")
            self.lpar = cp.Parameter(k, name="L", nonpos=True)
            self.upar = cp.Parameter(k, name="U", nonneg=True)
            self.blo = cp.Parameter(k, name="b_lo")
            self.bhi = cp.Parameter(k, name="b_hi")
            h = cp.Variable(k, name="h")
            b = cp.Variable(k, boolean=True, name="b")
            z = self.z0 + self._a @ self.qg
            cons += [
                h >= 0, h >= z, h <= z - self.lpar + cp.multiply(self.lpar, b),
                h <= cp.multiply(self.upar, b), b >= self.blo, b <= self.bhi,
            ]  # fmt: skip
            v = w2 @ h + b2
        else:
            raise ValueError(
                f"solve_vvo supports LinDistFlow, LeastSquares and one-hidden-layer ReLU MLP "
                f"models; got {type(model).__name__}."
            )
        cons += [t >= v - 1, t >= 1 - v]
        self.v = v
        self.problem = cp.Problem(cp.Minimize(cp.sum(t)), cons)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - construction guarantees it
            raise RuntimeError("internal error: the VVO problem is not DPP")
        self.build_time = time.perf_counter() - t0

    def _set_parameters(self, p, q) -> int:
        if self.kind == "lp":
            self.c.value = self._c_fn(p, q)
            return 0
        x = np.concatenate([p, q])
        z0 = self._w1 @ x + self._b1
        a = self._a
        lo_q, hi_q = self.lo, self.hi
        low = z0 + np.minimum(a * lo_q, a * hi_q).sum(1)
        up = z0 + np.maximum(a * lo_q, a * hi_q).sum(1)
        if self.big_m is not None:
            low = np.minimum(low, -self.big_m)
            up = np.maximum(up, self.big_m)
            free = np.ones_like(low, dtype=bool)
            self.blo.value = np.zeros_like(low)
            self.bhi.value = np.ones_like(low)
        else:
            active = low >= 0
            inactive = up <= 0
            free = ~(active | inactive)
            self.blo.value = active.astype(float)
            self.bhi.value = (~inactive).astype(float)
        self.z0.value = z0
        self.lpar.value = np.minimum(low, 0.0)
        self.upar.value = np.maximum(up, 0.0)
        return int(free.sum())

    def solve(self, p, q, *, solver: str = "HIGHS", time_limit: float | None = None,
              mip_gap: float = 1e-7, verify: bool = True) -> VVOSolution:  # fmt: skip
        """Solve for one scenario; see [`neogrid_jax.solve_vvo`][]."""
        import cvxpy as cp

        p, q = _check_inputs(self.model, self.feeder, p, q)
        t0 = time.perf_counter()
        n_bin = self._set_parameters(p, q)
        opts = {}
        if solver.upper() == "HIGHS":
            if time_limit is not None:
                opts["time_limit"] = float(time_limit)
            if self.kind == "milp":
                opts["mip_rel_gap"] = float(mip_gap)
        elif solver.upper() == "SCIP":
            params = {"limits/gap": float(mip_gap)}
            if time_limit is not None:
                params["limits/time"] = float(time_limit)
            opts["scip_params"] = params
        try:
            self.problem.solve(solver=solver.upper(), **opts)
        except cp.error.SolverError as e:
            raise VVOError(f"The solver {solver} failed: {e}") from e
        status = self.problem.status
        elapsed = time.perf_counter() - t0
        if status in ("infeasible", "infeasible_inaccurate", "unbounded"):
            raise VVOError(f"The VVO problem is {status}.")
        if self.qg.value is None:
            raise VVOError(f"The solver returned no solution (status {status!r}).")
        q_g = np.asarray(self.qg.value, dtype=np.float64)
        v_milp = np.asarray(self.v.value, dtype=np.float64).reshape(-1)
        obj = float(self.problem.value)
        gap = 0.0
        stats = getattr(self.problem, "solver_stats", None)
        extra = getattr(stats, "extra_stats", None)
        if self.kind == "milp" and extra is not None:
            gap = float(getattr(extra, "mip_gap", 0.0) or 0.0) if not isinstance(extra, dict) \
                else float(extra.get("mip_gap", 0.0) or 0.0)  # fmt: skip
        sol = VVOSolution(q_g, v_milp, obj, status, elapsed, n_bin, gap)
        if verify:
            verify_vvo(self.model, self.feeder, p, q, sol)
        return sol


def verify_vvo(model, feeder: Feeder, p, q, sol: VVOSolution, tol: float = VERIFY_TOL) -> None:
    """Re-evaluate the surrogate at `sol.q_g`; raise `VVOError` unless it matches.

    Checks the var limits, that the optimiser's voltages equal the model's at `q_g` (to
    `tol` p.u.), and that the reported objective equals `sum |v - 1|` of the model's
    voltages to `tol` per bus (`N tol` in all: each of the N absolute-value terms may sit
    within the solver's feasibility tolerance).
    """
    der = np.asarray(feeder.der_buses)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    if np.any(sol.q_g < lo - tol) or np.any(sol.q_g > hi + tol):
        raise VVOError("Verification failed: the returned q_g violates the var limits.")
    qn = np.asarray(q, dtype=np.float64).copy()
    qn[der] -= sol.q_g
    v = np.asarray(model(jnp.asarray(p), jnp.asarray(qn)))
    err_v = float(np.max(np.abs(v - sol.v_model)))
    err_obj = abs(float(np.sum(np.abs(v - 1))) - sol.objective)
    if err_v > tol or err_obj > tol * max(1, v.size):
        raise VVOError(
            f"Verification failed: at the returned q_g the model gives voltages differing by "
            f"{err_v:.2e} p.u. and an objective differing by {err_obj:.2e} from the solver's "
            "answer (a wrong 'optimal' from the solver interface?)."
        )


def solve_vvo(model, feeder: Feeder, p, q, *, solver: str = "HIGHS",
              time_limit: float | None = None, mip_gap: float = 1e-7) -> VVOSolution:  # fmt: skip
    """Solve the VVO problem for one scenario with the surrogate embedded.

    For many scenarios build a [`neogrid_jax.VVOProblem`][] once and call its `solve`.

    **Arguments:**

    - `model`: `LinDistFlow`, `LeastSquares` (an LP) or a one-hidden-layer ReLU `MLP`
        (a big-M MILP with exact bounds).
    - `feeder`: DER buses and var limits.
    - `p`, `q`: the scenario's net loads (MW / MVAr), shape `(N,)`.
    - `solver`: a cvxpy solver name (`"HIGHS"`; `"SCIP"` if pyscipopt is installed).
    - `time_limit`: seconds; `mip_gap`: relative MIP gap.

    **Returns:**

    A verified [`neogrid_jax.VVOSolution`][]. Raises `VVOError` if infeasible, without an
    incumbent, on solver errors, or if the answer fails verification.
    """
    return VVOProblem(model, feeder).solve(p, q, solver=solver, time_limit=time_limit,
                                           mip_gap=mip_gap)  # fmt: skip


def _ac_objective_and_jacobian(feeder: Feeder):
    der = jnp.asarray(feeder.der_buses)

    @jax.jit
    def volts(qg, p, q):
        return power_flow(feeder, p, q.at[der].add(-qg)).v

    jac = jax.jit(jax.jacrev(volts))
    return volts, jac


def vvo_reference(feeder: Feeder, p, q, *, q0=None, max_iter: int = 200, tol: float = 1e-10):
    """The VVO optimum on the exact AC power flow (sequential LPs with a trust region).

    Each iteration linearises the exact voltages `v(q_g)` (Jacobian from the differentiable
    power flow), solves the l1 LP within the var limits and a box trust region, accepts the
    step if the exact objective decreases (else shrinks the region), and stops when the
    region is below `tol`. Then a second run from a perturbed start checks the optimum.

    **Returns:**

    A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage; `status` is
    "optimal" and `gap` the difference of the two runs' objectives.
    """
    import cvxpy as cp

    p, q = _check_inputs(None, feeder, p, q)
    volts, jac = _ac_objective_and_jacobian(feeder)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    d = lo.size
    n = feeder.n_bus
    dq = cp.Variable(d)
    t = cp.Variable(n)
    vk = cp.Parameter(n)
    jk = cp.Parameter((n, d))
    qk = cp.Parameter(d)
    rad = cp.Parameter(nonneg=True)
    v_lin = vk + jk @ dq
    lp = cp.Problem(cp.Minimize(cp.sum(t)), [
        t >= v_lin - 1, t >= 1 - v_lin, qk + dq >= lo, qk + dq <= hi, dq <= rad, dq >= -rad,
    ])  # fmt: skip
    pj, qj = jnp.asarray(p), jnp.asarray(q)

    def objective(qg):
        v = np.asarray(volts(jnp.asarray(qg), pj, qj))
        if not np.all(np.isfinite(v)):
            return np.inf, v
        return float(np.sum(np.abs(v - 1))), v

    def run(start):
        t0 = time.perf_counter()
        qg = np.clip(start, lo, hi)
        f, v = objective(qg)
        radius = 0.1 * float(np.max(hi - lo))
        for _ in range(max_iter):
            vk.value, jk.value, qk.value = v, np.asarray(jac(jnp.asarray(qg), pj, qj)), qg
            rad.value = radius
            lp.solve(solver=cp.HIGHS)
            if dq.value is None:
                raise VVOError(f"The reference LP failed (status {lp.status}).")
            cand = np.clip(qg + dq.value, lo, hi)
            fc, vc = objective(cand)
            predicted = f - float(lp.value)
            if fc < f - 1e-14:
                ratio = (f - fc) / max(predicted, 1e-300)
                qg, f, v = cand, fc, vc
                if ratio > 0.75 and np.max(np.abs(dq.value)) > 0.9 * radius:
                    radius *= 2.0
            else:
                radius *= 0.25
            if radius < tol or predicted < 1e-13:
                break
        return qg, f, v, time.perf_counter() - t0

    start = np.zeros(d) if q0 is None else np.asarray(q0, dtype=np.float64)
    qg, f, v, elapsed = run(start)
    qg2, f2, _, _ = run(0.5 * (lo + hi) - 0.25 * (qg - 0.5 * (lo + hi)))
    if f2 < f - 1e-9:
        raise VVOError(
            f"The exact-AC reference is not reproducible: a second start found {f2:.9f} < {f:.9f}."
        )
    return VVOSolution(qg, v, f, "optimal", elapsed, 0, abs(f2 - f))


_WORKER: dict = {}


def _worker_init(feeder_fields: dict, model_path: str | None, options: dict) -> None:
    jax.config.update("jax_enable_x64", True)
    from ._serialise import load_model

    fields = {
        k: jnp.asarray(v) if isinstance(v, np.ndarray) else v for k, v in feeder_fields.items()
    }
    feeder = Feeder(**fields)
    _WORKER["feeder"] = feeder
    _WORKER["options"] = options
    _WORKER["problem"] = None if model_path is None else VVOProblem(load_model(model_path), feeder)


def _worker_solve(scenario):
    p, q = scenario
    if _WORKER["problem"] is None:
        return vvo_reference(_WORKER["feeder"], p, q)
    return _WORKER["problem"].solve(p, q, **_WORKER["options"])


def solve_vvo_batch(model, feeder: Feeder, p, q, *, workers: int = 1, solver: str = "HIGHS",
                    time_limit: float | None = None, mip_gap: float = 1e-7,
                    progress: bool = False) -> list[VVOSolution]:  # fmt: skip
    """Solve (and verify) the VVO problem for every scenario, optionally in parallel.

    **Arguments:**

    - `model`: a surrogate as for [`neogrid_jax.solve_vvo`][], or `"ac"` for
        [`neogrid_jax.vvo_reference`][].
    - `feeder`: the feeder; `p`, `q`: `(B, N)` scenarios.
    - `workers`: number of worker processes (spawned; each loads the model from a
        temporary `.npz` written by `save_model`, so no model object is pickled).
    - `solver`, `time_limit`, `mip_gap`: as for `solve_vvo`.
    - `progress`: show a progress bar.

    **Returns:**

    One [`neogrid_jax.VVOSolution`][] per scenario, in order. Raises `VVOError` unless
    every solve is optimal and verified.
    """
    import concurrent.futures as cf
    import dataclasses as dc
    import multiprocessing as mp
    import tempfile

    from tqdm.auto import tqdm

    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape != q.shape or p.shape[1] != feeder.n_bus:
        raise ValueError(f"`p` and `q` must have shape (B, {feeder.n_bus}).")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"`workers` must be a positive integer, got {workers}.")
    options = dict(solver=solver, time_limit=time_limit, mip_gap=mip_gap)
    reference = isinstance(model, str)
    if reference and model != "ac":
        raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
    scenarios = [(p[k], q[k]) for k in range(p.shape[0])]
    bar = tqdm(total=len(scenarios), desc="solve_vvo", disable=not progress)
    if workers == 1:
        prob = None if reference else VVOProblem(model, feeder)
        sols = []
        for pk, qk in scenarios:
            sols.append(
                vvo_reference(feeder, pk, qk) if reference else prob.solve(pk, qk, **options)
            )
            bar.update()
    else:
        from ._serialise import save_model

        fields = {f.name: getattr(feeder, f.name) for f in dc.fields(feeder)}
        fields = {k: np.asarray(v) if isinstance(v, jax.Array) else v for k, v in fields.items()}
        with tempfile.TemporaryDirectory() as tmp:
            path = None
            if not reference:
                path = f"{tmp}/model.npz"
                save_model(path, model)
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                        initargs=(fields, path, options)) as pool:  # fmt: skip
                sols = []
                for sol in pool.map(_worker_solve, scenarios):
                    sols.append(sol)
                    bar.update()
    bar.close()
    for k, sol in enumerate(sols):
        if sol.status != "optimal":
            raise VVOError(f"Scenario {k} ended with status {sol.status!r}.")
    return sols


def evaluate_vvo(feeder: Feeder, models: dict, p, q, *, reference: bool = True,
                 workers: int = 1, progress: bool = True) -> tuple[Table, dict]:  # fmt: skip
    """Paper Table 2: exact AC voltages at each method's VVO setpoints.

    **Arguments:**

    - `feeder`: the feeder.
    - `models`: label -> surrogate (`LinDistFlow`, `LeastSquares`, one-hidden-layer `MLP`).
    - `p`, `q`: the test scenarios, `(B, N)`.
    - `reference`: add the exact-AC optimum row.
    - `workers`: worker processes for the solves (see [`neogrid_jax.solve_vvo_batch`][]).
    - `progress`: show a progress bar.

    **Returns:**

    `(table, details)`: the [`neogrid_jax.Table`][] (mean deviation %, % of entries above
    1 %, 3 %, 5 %, median and max solve time per scenario), and per label the setpoints,
    exact voltages, objectives and solve times.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape != q.shape or p.shape[1] != feeder.n_bus:
        raise ValueError(f"`p` and `q` must have shape (B, {feeder.n_bus}).")
    der = np.asarray(feeder.der_buses)
    details = {}
    labels = list(models) + (["Exact AC (reference)"] if reference else [])
    for label in labels:
        model = models.get(label, "ac")
        if progress:
            print(f"  VVO with {label} ...", flush=True)
        sols = solve_vvo_batch(model, feeder, p, q, workers=workers, progress=progress)
        qg = np.stack([s.q_g for s in sols])
        qn = q.copy()
        qn[:, der] -= qg
        pf = power_flow(feeder, jnp.asarray(p), jnp.asarray(qn))
        if not bool(jnp.all(pf.converged)):
            raise VVOError(f"{label}: the AC power flow at the VVO setpoints did not converge.")
        details[label] = dict(q_g=qg, v=np.asarray(pf.v), objective=[s.objective for s in sols],
                              solve_time=[s.solve_time for s in sols],
                              n_binary=[s.n_binary for s in sols])  # fmt: skip
    pf0 = power_flow(feeder, jnp.asarray(p), jnp.asarray(q))
    details["No correction"] = dict(q_g=np.zeros((p.shape[0], der.size)), v=np.asarray(pf0.v),
                                    solve_time=[0.0])  # fmt: skip
    rows = []
    for label, dd in details.items():
        s = deviation_stats(dd["v"], thresholds=(0.01, 0.03, 0.05))
        st = np.asarray(dd["solve_time"])
        rows.append((label, (s["mean_deviation_pct"], s["pct_above_1"], s["pct_above_3"],
                             s["pct_above_5"], float(np.median(st)), float(st.max()))))  # fmt: skip
    table = Table("VVO on the exact AC power flow",
                  ("mean |v-1| (%)", "> 1 % (%)", "> 3 % (%)", "> 5 % (%)", "median solve (s)",
                   "max solve (s)"), tuple(rows), (".2f", ".2f", ".2f", ".2f", ".3f", ".3f"))  # fmt: skip
    return table, details
