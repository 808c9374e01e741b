"""Table 4: what forecast error costs, every schedule judged on the realised loads through
the exact AC power flow."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .._errors import VVOError
from .._forecast import Forecast
from .._grids.base import AbstractFeeder
from .._metrics import Table
from .._powerflow.base import exact_power_flow
from .._progress import progress_bar
from .milp import vvo_problem
from .stochastic import V_MAX, V_MIN, ExactStochasticVVO, StochasticVVO, check_epsilon

COLUMNS = (
    "mean |v-1| (%)",
    "> 1.05 p.u. (%)",
    "< 0.95 p.u. (%)",
    "P(violation) (%)",
    "CVaR95 max |v-1| (%)",
    "median solve (s)",
)
FORMATS = (".3f", ".3f", ".3f", ".2f", ".3f", ".3f")
HINDSIGHT, DETERMINISTIC, STOCHASTIC = "in hindsight", "deterministic", "stochastic"
EXACT_STOCHASTIC = "Exact AC, stochastic (sequential LPs)"
NO_CONTROL = "No correction"


def chance_label(epsilon: float) -> str:
    """The formulation's name of a chance constraint at `epsilon`."""
    return f"chance-constrained, eps = {100 * epsilon:g} %"


def cvar(x, alpha: float = 0.95) -> float:
    """The mean of the worst `1 - alpha` share of `x` (CVaR at level `alpha`; the tail's
    mean, the `alpha`-quantile's share counted by its fraction)."""
    x = np.sort(np.asarray(x, dtype=np.float64).reshape(-1))[::-1]
    k = (1 - alpha) * x.size  # the tail's size, possibly fractional
    whole = int(np.floor(k))
    tail = x[:whole].sum() + (k - whole) * (x[whole] if whole < x.size else 0.0)
    return float(tail / k)


def uncertainty_row(v: np.ndarray, seconds) -> tuple[float, ...]:
    """Table 4's columns for the exact voltages `v` `(B, N)` of one row and its solve times."""
    dev = np.abs(v - 1)
    return (
        100 * float(dev.mean()),
        100 * float(np.mean(v > V_MAX)),
        100 * float(np.mean(v < V_MIN)),
        100 * float(np.mean(np.any((v > V_MAX) | (v < V_MIN), axis=1))),
        100 * cvar(dev.max(axis=1)),
        float(np.median(seconds)),
    )


def evaluate_uncertainty(
    feeder: AbstractFeeder,
    models: dict,
    forecast: Forecast,
    *,
    rows=None,
    n_scenarios: int = 20,
    epsilons=(0.05, 0.01),
    seed: int = 0,
    exact: bool = True,
    time_limit: float | None = None,
    progress: bool | None = None,
) -> tuple[Table, dict]:
    """Table 4: each formulation's schedules, judged on the realised loads (exact AC).

    For every selected forecast row and every surrogate: the deterministic VVO on the
    point forecast, the sample-average VVO over `n_scenarios` error scenarios
    ([`neogrid_jax.Forecast.scenarios`][]), the chance-constrained one at each epsilon,
    and the VVO in hindsight (on the realised loads: the bound no schedule beats). With
    `exact`, the exact-AC sample-average schedule is added, started from the best
    surrogate's sample-average schedule on the scenarios. Every schedule is then judged by
    the exact AC power flow at the realised loads.

    **Arguments:**

    - `feeder`: the feeder; `models`: label -> surrogate (as for `solve_vvo`).
    - `forecast`: a [`neogrid_jax.Forecast`][] for this feeder.
    - `rows`: indices into the forecast's rows (default: every row).
    - `n_scenarios`: scenarios per row `S`; `epsilons`: the chance constraints' levels.
    - `seed`: the scenarios' numpy seed.
    - `exact`: add the exact-AC sample-average row.
    - `time_limit`: seconds per scenario-formulation solve (see
        [`neogrid_jax.StochasticVVO`][]: a ReLU network's MILP keeps its local optimum
        where the time runs out); `None`: to optimality.
    - `progress`: a progress bar (default: only on a terminal).

    **Returns:**

    `(table, details)`: the [`neogrid_jax.Table`][] (rows `"<formulation> (<label>)"`, the
    exact-AC row and `No correction`), and per row label its setpoints `q_g` `(B, d)`,
    exact voltages `v` `(B, N)`, solve times, and for the scenario formulations the
    in-sample count of violating scenarios and whether the chance constraint was relaxed.

    **Raises:**

    `ValueError` for `epsilon` outside (0, 1), `n_scenarios < 1`, `rows` outside the
    forecast, or a forecast of another feeder; [`neogrid_jax.VVOError`][] if a solve or a power flow at its setpoints fails.
    """
    epsilons = tuple(check_epsilon(e) for e in epsilons)
    if int(n_scenarios) != n_scenarios or n_scenarios < 1:
        raise ValueError(f"`n_scenarios` must be a positive integer (S >= 1), got {n_scenarios}.")
    if forecast.realised.n_bus != feeder.n_bus or not feeder.made_for(
        forecast.realised.feeder_hash
    ):
        raise ValueError(
            f"`forecast` was made for feeder {forecast.realised.feeder_name!r}, not "
            f"for {feeder.name!r}."
        )
    rows = np.arange(len(forecast)) if rows is None else np.asarray(rows, dtype=np.int64)
    if rows.ndim != 1 or rows.size == 0 or rows.min() < 0 or rows.max() >= len(forecast):
        raise ValueError(f"`rows` must be indices into the forecast's {len(forecast)} rows.")
    b, s = rows.size, int(n_scenarios)
    real = forecast.realised.subset(rows)
    pred = forecast.predicted.subset(rows)
    pr, qr = np.asarray(real.p, dtype=np.float64), np.asarray(real.q, dtype=np.float64)
    pf, qf = np.asarray(pred.p, dtype=np.float64), np.asarray(pred.q, dtype=np.float64)
    scen = forecast.scenarios(s, seed=seed, rows=rows)
    ps = np.asarray(scen.p).reshape(b, s, -1)
    qs = np.asarray(scen.q).reshape(b, s, -1)
    schedules: dict[str, dict] = {}

    def record(label, k, q_g, seconds, sol=None):
        d = schedules.setdefault(
            label,
            dict(
                q_g=[None] * b,
                solve_time=[0.0] * b,
                violating=[0] * b,
                relaxed=[False] * b,
                status={},
                gap=[0.0] * b,
            ),
        )
        d["q_g"][k], d["solve_time"][k] = q_g, seconds
        if sol is not None:
            d["violating"][k], d["relaxed"][k] = sol.n_violating, sol.relaxed
            d["status"][sol.status] = d["status"].get(sol.status, 0) + 1
            d["gap"][k] = sol.gap

    problems = {}
    for label, m in models.items():
        problems[label] = dict(
            det=vvo_problem(m, feeder),
            saa=StochasticVVO(m, feeder),
            cc={e: StochasticVVO(m, feeder, epsilon=e) for e in epsilons},
        )
    ac = ExactStochasticVVO(feeder) if exact else None
    bar = progress_bar(total=b, progress=progress, desc="uncertainty")
    for k in range(b):
        best = None
        for label, pb in problems.items():
            sol = pb["det"].solve(pr[k], qr[k])
            record(f"{HINDSIGHT} ({label})", k, sol.q_g, sol.solve_time)
            sol = pb["det"].solve(pf[k], qf[k])
            record(f"{DETERMINISTIC} ({label})", k, sol.q_g, sol.solve_time)
            saa = pb["saa"].solve(ps[k], qs[k], time_limit=time_limit)
            record(f"{STOCHASTIC} ({label})", k, saa.q_g, saa.solve_time, saa)
            if best is None or saa.objective < best.objective:
                best = saa
            for e, cc in pb["cc"].items():
                sol = cc.solve(ps[k], qs[k], time_limit=time_limit, sample_average=saa)
                # its time includes the sample average it starts from
                sol = dataclasses.replace(sol, solve_time=sol.solve_time + saa.solve_time)
                record(f"{chance_label(e)} ({label})", k, sol.q_g, sol.solve_time, sol)
        if ac is not None:
            sol = ac.solve(ps[k], qs[k], q0=None if best is None else best.q_g)
            record(EXACT_STOCHASTIC, k, sol.q_g, sol.solve_time, sol)
        bar.update()
    bar.close()
    der = np.asarray(feeder.der_buses)
    details, table_rows = {}, []
    for label, d in list(schedules.items()) + [(NO_CONTROL, None)]:
        qg = np.zeros((b, der.size)) if d is None else np.stack(d["q_g"])
        qn = qr.copy()
        qn[:, der] -= qg
        sol = exact_power_flow(feeder, jnp.asarray(pr), jnp.asarray(qn))
        if not bool(np.all(np.asarray(sol.converged))):
            raise VVOError(f"{label}: the AC power flow at the realised loads did not converge.")
        v = np.asarray(sol.v, dtype=np.float64)
        seconds = [0.0] if d is None else d["solve_time"]
        details[label] = dict(
            q_g=qg,
            v=v,
            solve_time=list(seconds),
            violating=None if d is None else list(d["violating"]),
            relaxed=None if d is None else int(sum(d["relaxed"])),
            status={} if d is None else d["status"],
            gap=np.asarray([] if d is None else d["gap"], dtype=float),
        )
        table_rows.append((label, uncertainty_row(v, seconds)))
    table = Table(
        "VVO under forecast error, on the exact AC power flow at the realised loads",
        COLUMNS,
        tuple(table_rows),
        FORMATS,
    )
    return table, details
