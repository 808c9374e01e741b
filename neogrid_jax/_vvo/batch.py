"""VVO over many scenarios: in worker processes, and Table 2 on the exact AC power flow."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_pq
from .._errors import VVOError, renamed
from .._grids.base import AbstractFeeder, feeder_fields, feeder_from_fields
from .._highs import silence_highs_banner
from .._metrics import Table, deviation_table
from .._powerflow.base import ExactPowerFlow, exact_power_flow
from .._progress import progress_bar
from .._serialise import load_model, save_model
from .exact import ExactVVO
from .milp import vvo_problem
from .solution import AbstractVVO, VVOSolution


def _exact_as_name(model):
    """`model`, with the exact power flow as a model object (`ExactPowerFlow`) given its
    short name `"ac"`, which worker processes rebuild without a file."""
    return "ac" if isinstance(model, ExactPowerFlow) else model


def vvo_method(model, feeder: AbstractFeeder, **options) -> AbstractVVO:
    """The VVO method for `model` on `feeder`: for the exact power flow
    ([`neogrid_jax.ExactPowerFlow`][], or `"ac"` for short) the exact-AC optimum
    ([`neogrid_jax.ExactVVO`][]), else the surrogate's problem
    ([`neogrid_jax.vvo_problem`][]). `options` go to its constructor."""
    model = _exact_as_name(model)
    if isinstance(model, str):
        if model != "ac":
            raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
        return ExactVVO(feeder, **options)
    return vvo_problem(model, feeder, **options)


class _BatchSolver:
    """What one process solves scenarios with: one VVO method and its solve options."""

    def __init__(self, model, feeder: AbstractFeeder, options: dict):
        self.options = dict(options)
        self.method = vvo_method(model, feeder)

    def __call__(self, scenario) -> VVOSolution:
        p, q, q0, scale = scenario
        start = {} if q0 is None else {"q0": q0}
        return self.method.solve(p, q, load_scale=scale, **start, **self.options)


_worker_solver: _BatchSolver | None = None  # the solver of a worker process (see below)


def _worker_init(kind: str, fields: dict, model_path: str | None, options: dict) -> None:
    global _worker_solver
    jax.config.update("jax_enable_x64", True)
    silence_highs_banner()
    feeder = feeder_from_fields(kind, fields)
    model = "ac" if model_path is None else load_model(model_path)
    _worker_solver = _BatchSolver(model, feeder, options)


def _worker_solve(scenario) -> VVOSolution:
    assert _worker_solver is not None, "internal error: a VVO worker without its solver"
    return _worker_solver(scenario)


def solve_vvo_batch(
    model,
    feeder: AbstractFeeder,
    p,
    q,
    *,
    workers: int = 1,
    cvxpy_solver: str = "HIGHS",
    time_limit: float | None = None,
    mip_gap: float = 1e-7,
    q0=None,
    progress: bool | None = None,
    solver: str | None = None,
    load_scale=None,
    require_agreement: bool = True,
    throw: bool | None = None,
) -> list[VVOSolution]:
    """Solve (and verify) the VVO problem for every scenario, optionally in parallel.

    One problem is built per process and re-solved for every scenario.

    **Arguments:**

    - `model`: a surrogate as for [`neogrid_jax.solve_vvo`][], or the exact power flow
        ([`neogrid_jax.ExactPowerFlow`][], or `"ac"` for short) for the exact-AC optimum
        ([`neogrid_jax.ExactVVO`][]).
    - `feeder`: the feeder; `p`, `q`: `(B, N)` scenarios.
    - `workers`: number of worker processes (spawned; each loads the model from a
        temporary `.npz` written by `save_model`, so no model object is pickled).
    - `cvxpy_solver`, `time_limit`, `mip_gap`: as for `solve_vvo`.
    - `q0`: `(B, d)` starting setpoints of the exact-AC reference (default 0).
    - `progress`: show a progress bar (default: only on a terminal).
    - `solver`: the deprecated old name of `cvxpy_solver`.
    - `load_scale`: `(B, L)` multipliers of a multiphase feeder's own loads for the
        exact-AC reference (see [`neogrid_jax.exact_power_flow`][]); surrogates see `p`,
        `q` only.
    - `require_agreement`: for `"ac"`, raise if a scenario's two starts disagree
        (default); with `False` keep the better one, its status "not_reproducible" (see
        [`neogrid_jax.ExactVVO`][]). `throw` is its deprecated old name.

    **Returns:**

    One [`neogrid_jax.VVOSolution`][] per scenario, in order.

    **Raises:**

    `ValueError` for scenarios of the wrong shape or a bad `workers`; `VVOError` (naming
    the scenario) unless every solve is optimal (or, with `require_agreement=False`, a
    non-reproducible reference) and verified.
    """
    cvxpy_solver = renamed(
        cvxpy_solver,
        solver,
        "solve_vvo_batch(solver=...)",
        "solve_vvo_batch(cvxpy_solver=...)",
        "HIGHS",
    )
    require_agreement = renamed(
        require_agreement,
        throw,
        "solve_vvo_batch(throw=...)",
        "solve_vvo_batch(require_agreement=...)",
        True,
    )
    p, q = check_pq(p, q, feeder.n_bus, batch=True, numpy=True)
    model = _exact_as_name(model)
    if int(workers) != workers or workers < 1:
        raise ValueError(f"`workers` must be a positive integer, got {workers}.")
    if isinstance(model, str) and model != "ac":
        raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
    if q0 is not None and np.shape(q0) != (p.shape[0], feeder.n_der):
        raise ValueError(f"`q0` must have shape ({p.shape[0]}, {feeder.n_der}).")
    if q0 is not None and not isinstance(model, str):
        raise ValueError(
            "`q0`: starting setpoints are for the exact-AC reference ('ac'); a "
            "surrogate's problem is solved to its optimum from any start."
        )
    options = (
        dict(require_agreement=bool(require_agreement))
        if isinstance(model, str)
        else dict(cvxpy_solver=cvxpy_solver, time_limit=time_limit, mip_gap=mip_gap)
    )
    starts = [None] * p.shape[0] if q0 is None else list(np.asarray(q0, dtype=np.float64))
    scales = (
        [None] * p.shape[0]
        if load_scale is None
        else list(np.asarray(load_scale, dtype=np.float64))
    )
    if len(scales) != p.shape[0]:
        raise ValueError(f"`load_scale` must have one row per scenario ({p.shape[0]}).")
    if not isinstance(model, str):
        scales = [None] * p.shape[0]  # surrogates see `p`, `q` only (documented above)
    scenarios = list(zip(p, q, starts, scales))
    bar = progress_bar(
        total=len(scenarios),
        progress=progress,
        desc=f"solve_vvo[{'ac' if isinstance(model, str) else type(model).__name__}]",
    )
    sols = []
    if workers == 1:
        solve = _BatchSolver(model, feeder, options)
        for k, scenario in enumerate(scenarios):
            try:
                sols.append(solve(scenario))
            except VVOError as e:
                raise VVOError(f"Scenario {k}: {e}") from e
            bar.update()
    else:
        kind, fields = feeder_fields(feeder)
        with tempfile.TemporaryDirectory() as tmp:
            path = None
            if not isinstance(model, str):
                path = f"{tmp}/model.npz"
                save_model(path, model)
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(
                workers,
                mp_context=ctx,
                initializer=_worker_init,
                initargs=(kind, fields, path, options),
            ) as pool:
                results = pool.map(_worker_solve, scenarios)
                for k in range(len(scenarios)):
                    try:
                        sols.append(next(results))
                    except VVOError as e:
                        raise VVOError(f"Scenario {k}: {e}") from e
                    bar.update()
    bar.close()
    allowed = ("optimal",) if require_agreement else ("optimal", "not_reproducible")
    for k, sol in enumerate(sols):
        if sol.status not in allowed:
            raise VVOError(f"Scenario {k} ended with status {sol.status!r}.")
    return sols


AC_REFERENCE = "Exact AC (reference)"


def evaluate_vvo(
    feeder: AbstractFeeder,
    models: dict,
    p,
    q,
    *,
    reference: bool = True,
    workers: int = 1,
    limits: bool = False,
    progress: bool | None = None,
    load_scale=None,
    require_agreement: bool = True,
    throw: bool | None = None,
) -> tuple[Table, dict]:
    """Paper Table 2: exact AC voltages at each method's VVO setpoints.

    **Arguments:**

    - `feeder`: the feeder.
    - `models`: label -> surrogate (`LinDistFlow`, `LeastSquares`, one-hidden-layer `MLP`).
    - `p`, `q`: the test scenarios, `(B, N)`.
    - `reference`: add the exact-AC optimum row, started in each scenario from the
        models' setpoints with the lowest exact-AC objective (the reference is a local
        method: from a poor start on a large grid it can stop at a local optimum that its
        mirrored second start does not reproduce).
    - `workers`: worker processes for the solves (see [`neogrid_jax.solve_vvo_batch`][]).
    - `limits`: add max v and the shares above 1.03 / 1.05 and below 0.97 / 0.95 p.u.
    - `progress`: show progress bars (default: only on a terminal).
    - `load_scale`: `(B, L)` multipliers of a multiphase feeder's own loads, for every
        exact power flow here (see [`neogrid_jax.exact_power_flow`][]).
    - `require_agreement`: raise if the reference's two starts disagree in a scenario
        (default); with `False` the better one is kept and counted in `not_reproducible`.
        `throw` is its deprecated old name.

    **Returns:**

    `(table, details)`: the [`neogrid_jax.Table`][] (mean deviation %, % of entries above
    1 %, 3 %, 5 %, the limit columns, median and max solve time per scenario), and per
    label the setpoints `q_g`, exact voltages `v`, objectives, solve times, free
    binaries, `fallbacks` (MILPs answered by the plain interval-bound MILP) and, for the
    reference, `not_reproducible` (scenarios whose two starts disagreed,
    `require_agreement=False`)
    and `max_start_gap` (the largest absolute gap between two starts' objectives).

    **Raises:**

    `ValueError` for scenarios of the wrong shape; [`neogrid_jax.VVOError`][] (a
    [`neogrid_jax.SolveError`][]) if a solve or a power flow at its setpoints fails.
    """
    require_agreement = renamed(
        require_agreement,
        throw,
        "evaluate_vvo(throw=...)",
        "evaluate_vvo(require_agreement=...)",
        True,
    )
    p, q = check_pq(p, q, feeder.n_bus, batch=True, numpy=True)
    der = np.asarray(feeder.der_buses)
    scale = {} if load_scale is None else {"load_scale": jnp.asarray(load_scale)}
    details = {}
    runs = list(models.items()) + ([(AC_REFERENCE, "ac")] if reference else [])
    q0 = best = None  # per scenario: the models' best setpoints on the exact AC power flow
    for label, model in runs:
        sols = solve_vvo_batch(
            model,
            feeder,
            p,
            q,
            workers=workers,
            progress=progress,
            q0=q0 if isinstance(model, str) else None,
            load_scale=load_scale,
            require_agreement=require_agreement,
        )
        qg = np.stack([s.q_g for s in sols])
        qn = q.copy()
        qn[:, der] -= qg
        sol_ac = exact_power_flow(feeder, jnp.asarray(p), jnp.asarray(qn), **scale)
        v_exact, ok = sol_ac.v, sol_ac.converged
        if not bool(jnp.all(ok)):
            raise VVOError(f"{label}: the AC power flow at the VVO setpoints did not converge.")
        exact = np.sum(np.abs(np.asarray(v_exact) - 1), axis=1)
        # the reference starts where the exact AC objective is lowest so far (ties: the
        # later model, as before, when the last model's setpoints were the start)
        take = np.ones(len(sols), dtype=bool) if best is None else exact <= best
        q0 = qg if q0 is None else np.where(take[:, None], qg, q0)
        best = exact if best is None else np.where(take, exact, best)
        details[label] = dict(
            q_g=qg,
            v=np.asarray(v_exact),
            objective=[s.objective for s in sols],
            solve_time=[s.solve_time for s in sols],
            n_binary=[s.n_binary for s in sols],
            n_binary_interval=[s.n_binary_interval for s in sols],
            fallbacks=int(sum(s.fallback for s in sols)),
        )
        if isinstance(model, str):
            details[label].update(
                not_reproducible=int(sum(s.status == "not_reproducible" for s in sols)),
                max_start_gap=float(max(s.gap for s in sols)),
            )
    none = exact_power_flow(feeder, jnp.asarray(p), jnp.asarray(q), **scale)
    v0, ok0 = none.v, none.converged
    if not bool(jnp.all(ok0)):
        raise VVOError("The uncontrolled AC power flow of a scenario did not converge.")
    details["No correction"] = dict(
        q_g=np.zeros((p.shape[0], der.size)), v=np.asarray(v0), solve_time=[0.0], fallbacks=0
    )
    times = {
        label: (float(np.median(d["solve_time"])), float(np.max(d["solve_time"])))
        for label, d in details.items()
    }
    table = deviation_table(
        "VVO on the exact AC power flow",
        {label: d["v"] for label, d in details.items()},
        thresholds=(0.01, 0.03, 0.05),
        limits=limits,
        extra=(("median solve (s)", "max solve (s)"), (".3f", ".3f"), times),
    )
    return table, details
