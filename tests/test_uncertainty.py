"""Forecasts, and VVO under forecast error: sample average, chance constraints, exact AC."""

import itertools

import jax
import numpy as np
import pytest
from scipy.optimize import linprog

import neogrid_jax as ng
from neogrid_jax._vvo import stochastic as S
from neogrid_jax._vvo.uncertain import cvar, evaluate_uncertainty

HOURS = 24


def _year(weeks: int = 9, n: int = 3, seed: int = 0) -> ng.Profiles:
    """Hourly per-bus loads over `weeks` weeks: a daily shape, a weekend dip, noise."""
    feeder = ng.ieee33()
    rng = np.random.default_rng(seed)
    t = np.arange(weeks * 7 * HOURS)
    day = 1 + 0.5 * np.sin(2 * np.pi * t / HOURS) - 0.2 * ((t // HOURS) % 7 >= 5)
    p = 0.1 * day[:, None] * (1 + 0.3 * rng.standard_normal((t.size, n)))
    q = 0.3 * p + 0.01 * rng.standard_normal((t.size, n))
    pad = np.zeros((t.size, feeder.n_bus - n))
    # 2024-01-01 is a Monday
    return ng.Profiles(
        np.hstack([p, pad]),
        np.hstack([q, pad]),
        t,
        3600,
        "2024-01-01T00:00",
        feeder.name,
        feeder.fingerprint(),
    )


@pytest.mark.parametrize("method", ["seasonal-naive", "regression"])
def test_a_forecast_never_sees_the_future(method):
    year = _year()
    horizon = 30
    fc = ng.forecast(year, horizon=horizon, method=method)
    steps = np.asarray(fc.predicted.step)
    t0 = int(steps[len(steps) // 2])  # a held-out row: change it and the held-out rows after it
    moved_p = np.asarray(year.p).copy()
    later = (np.arange(len(year)) >= t0) & (np.asarray(year.week()) % 4 == 3)
    moved_p[later] += 5.0
    moved = ng.Profiles(
        moved_p, year.q, year.step, 3600, year.start, year.feeder_name, year.feeder_hash
    )
    fc2 = ng.forecast(moved, horizon=horizon, method=method)
    before = steps < t0 + horizon  # made at origins before t0
    a, b = np.asarray(fc.predicted.p), np.asarray(fc2.predicted.p)
    assert np.array_equal(a[before], b[before])
    assert not np.allclose(a[~before], b[~before])  # the later ones do see the change
    # the realised rows are the year's own, and each forecast is of its own step
    assert np.array_equal(np.asarray(fc.realised.step), steps)


@pytest.mark.parametrize("method", ["seasonal-naive", "regression"])
def test_forecast_errors_come_from_the_training_weeks_only(method):
    year = _year()
    fc = ng.forecast(year, horizon=HOURS, method=method)
    held = (np.asarray(year.week()) % 4) == 3
    assert not held[np.asarray(fc.error_step)].any()
    assert np.all(held[np.asarray(fc.realised.step)])
    # changing every held-out value changes no error and no training-week forecast
    p = np.asarray(year.p).copy()
    p[held] *= 3.0
    other = ng.Profiles(p, year.q, year.step, 3600, year.start, year.feeder_name, year.feeder_hash)
    fc2 = ng.forecast(other, horizon=HOURS, method=method)
    assert np.array_equal(np.asarray(fc.error), np.asarray(fc2.error))
    # errors are realised minus forecast: a lower RMSE than the data's own spread
    spread = np.std(np.asarray(year.p)[:, :3])
    assert np.sqrt(np.mean(np.asarray(fc.error)[:, :3] ** 2)) < spread
    # scenarios are the forecast plus whole error rows of about the same time of day
    sc = fc.scenarios(5, seed=1, rows=[0, 7])
    assert np.asarray(sc.p).shape == (10, year.n_bus)
    diff = np.asarray(sc.p)[:5] - np.asarray(fc.predicted.p)[0]
    err = np.asarray(fc.error)[:, : year.n_bus]
    assert all(np.any(np.all(np.abs(err - d) < 1e-12, axis=1)) for d in diff)


def test_the_regression_beats_the_seasonal_naive_forecast_an_hour_ahead():
    year = _year()
    rmse = {}
    for method in ("seasonal-naive", "regression"):
        fc = ng.forecast(year, horizon=1, method=method)
        rmse[method] = np.sqrt(
            np.mean((np.asarray(fc.realised.p) - np.asarray(fc.predicted.p))[:, :3] ** 2)
        )
    assert rmse["regression"] < rmse["seasonal-naive"]


def test_forecast_bad_inputs_name_the_argument():
    year = _year()
    with pytest.raises(ValueError, match="`horizon`"):
        ng.forecast(year, horizon=3 * 7 * HOURS)  # as long as the training weeks
    with pytest.raises(ValueError, match="`horizon`"):
        ng.forecast(year, horizon=0)
    with pytest.raises(ValueError, match="`profiles`.*week"):
        ng.forecast(year.subset(slice(0, 7 * HOURS)), horizon=1)
    with pytest.raises(ValueError, match="`method`"):
        ng.forecast(year, method="oracle")
    fc = ng.forecast(year, horizon=1)
    with pytest.raises(ValueError, match="`n`"):
        fc.scenarios(0, seed=0)


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33(der_buses="paper8")


@pytest.fixture(scope="module")
def data(feeder):
    return ng.make_dataset(feeder, 1500, seed=0)


@pytest.fixture(scope="module")
def forecast33(feeder):
    d = ng.make_dataset(feeder, 6, seed=1, q_perturbation=None)
    return ng.synthetic_forecast(feeder, d.p, d.q, sigma=0.15, seed=2)


@pytest.fixture(scope="module")
def tiny_nn(data):
    return ng.fit_mlp(data, hidden=4, key=jax.random.PRNGKey(3), steps=300, progress=False)


def _scenarios(fc, row, n, seed=0):
    sc = fc.scenarios(n, seed=seed, rows=[row])
    return np.asarray(sc.p), np.asarray(sc.q)


def _mean_deviation(model, feeder, p, q, q_g):
    der = np.asarray(feeder.der_buses)
    out = []
    for ps, qs in zip(p, q):
        qn = qs.copy()
        qn[der] -= q_g
        out.append(np.sum(np.abs(np.asarray(model(ps, qn)) - 1)))
    return float(np.mean(out))


def test_one_scenario_without_error_is_todays_vvo(feeder, data, tiny_nn, forecast33):
    p, q = np.asarray(forecast33.predicted.p)[:1], np.asarray(forecast33.predicted.q)[:1]
    for model in (ng.linear_model(feeder), ng.fit_least_squares(data), tiny_nn):
        today = ng.solve_vvo(model, feeder, p[0], q[0], mip_gap=1e-9)
        sol = ng.StochasticVVO(model, feeder).solve(p, q, mip_gap=1e-9)
        assert sol.status == "optimal"
        assert abs(sol.objective - today.objective) <= 1e-9 * max(1.0, today.objective)


def test_the_sample_average_objective_is_the_mean_deviation_at_its_schedule(
    feeder, data, forecast33
):
    p, q = _scenarios(forecast33, 2, 8)
    for model in (ng.linear_model(feeder), ng.fit_least_squares(data)):
        sol = ng.StochasticVVO(model, feeder).solve(p, q)
        assert abs(sol.objective - _mean_deviation(model, feeder, p, q, sol.q_g)) <= 1e-9
        # optimal for the scenarios together: no single scenario's schedule does better
        for k in range(len(p)):
            alone = ng.solve_vvo(model, feeder, p[k], q[k]).q_g
            assert sol.objective <= _mean_deviation(model, feeder, p, q, alone) + 1e-9


def _joint_brute_force(model, feeder, p, q):
    """min over every joint activation pattern of the scenarios (scipy's HiGHS)."""
    w1, b1, w2, b2 = (np.asarray(a) for a in model.affine_relu())
    n, der = feeder.n_bus, np.asarray(feeder.der_buses)
    d, k, s = der.size, w1.shape[0], len(p)
    a = -w1[:, n + der]
    z0 = [w1 @ np.concatenate([ps, qs]) + b1 for ps, qs in zip(p, q)]
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    best = np.inf
    for pattern in itertools.product([0.0, 1.0], repeat=k * s):
        pat = np.reshape(pattern, (s, k))
        rows, rhs = [], []
        for j in range(s):  # variables [q (d), t_j (n) per scenario]
            g = w2 @ (pat[j][:, None] * a)
            c = w2 @ (pat[j] * z0[j]) + b2
            pick = np.zeros((n, s * n))
            pick[:, j * n : (j + 1) * n] = np.eye(n)
            rows += [np.hstack([g, -pick]), np.hstack([-g, -pick])]
            rhs += [1 - c, c - 1]
            sign = np.where(pat[j] > 0, -1.0, 1.0)
            rows.append(np.hstack([sign[:, None] * a, np.zeros((k, s * n))]))
            rhs.append(-sign * z0[j])
        res = linprog(
            np.r_[np.zeros(d), np.full(s * n, 1.0 / s)],
            A_ub=np.vstack(rows),
            b_ub=np.concatenate(rhs),
            bounds=[*zip(lo, hi), *[(0, None)] * (s * n)],
            method="highs",
        )
        if res.status == 0:
            best = min(best, res.fun)
    return best


def test_the_relu_sample_average_milp_equals_brute_force(feeder, tiny_nn, forecast33):
    p, q = _scenarios(forecast33, 3, 2)
    sol = ng.StochasticVVO(tiny_nn, feeder).solve(p, q, mip_gap=1e-9)
    brute = _joint_brute_force(tiny_nn, feeder, p, q)
    assert sol.status == "optimal"
    assert abs(sol.objective - brute) <= 1e-7 * max(1.0, brute)
    assert abs(sol.objective - _mean_deviation(tiny_nn, feeder, p, q, sol.q_g)) <= 1e-9


def _chance_reference(model, feeder, p, q, allowed, v_min, v_max):
    """The chance-constrained optimum of an affine model by enumeration: for every set of
    at most `allowed` scenarios let go, the LP with the others kept in the band."""
    der = np.asarray(feeder.der_buses)
    g = np.asarray(model.X)[:, der]
    c = [np.asarray(model(ps, qs)) for ps, qs in zip(p, q)]
    s, n, d = len(p), feeder.n_bus, der.size
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    best = np.inf
    for r in range(allowed + 1):
        for free in itertools.combinations(range(s), r):
            rows, rhs = [], []
            for j in range(s):
                pick = np.zeros((n, s * n))
                pick[:, j * n : (j + 1) * n] = np.eye(n)
                rows += [np.hstack([g, -pick]), np.hstack([-g, -pick])]
                rhs += [1 - c[j], c[j] - 1]
                if j not in free:
                    rows += [
                        np.hstack([g, np.zeros((n, s * n))]),
                        np.hstack([-g, np.zeros((n, s * n))]),
                    ]
                    rhs += [v_max - c[j], c[j] - v_min]
            res = linprog(
                np.r_[np.zeros(d), np.full(s * n, 1.0 / s)],
                A_ub=np.vstack(rows),
                b_ub=np.concatenate(rhs),
                bounds=[*zip(lo, hi), *[(0, None)] * (s * n)],
                method="highs",
            )
            if res.status == 0:
                best = min(best, res.fun)
    return best


def test_a_binding_chance_constraint_equals_enumeration(feeder):
    model = ng.linear_model(feeder)
    d = ng.make_dataset(feeder, 6, seed=1, q_perturbation=None)
    fc = ng.synthetic_forecast(
        feeder, 0.5 * np.asarray(d.p), 0.5 * np.asarray(d.q), sigma=0.5, seed=2
    )
    p, q = _scenarios(fc, 0, 6, seed=4)
    band = dict(v_min=0.985, v_max=1.015)  # a band the wide errors make bind
    free = ng.StochasticVVO(model, feeder, **band).solve(p, q)
    assert free.n_violating >= 2  # the sample average alone leaves scenarios out of the band
    sol = ng.StochasticVVO(model, feeder, epsilon=0.2, **band).solve(p, q)
    assert sol.allowed == 1 and not sol.relaxed and sol.n_violating <= 1
    ref = _chance_reference(model, feeder, p, q, 1, **band)
    assert abs(sol.objective - ref) <= 1e-7 * max(1.0, ref)
    assert sol.objective > free.objective + 1e-6  # it costs mean deviation
    again = ng.StochasticVVO(model, feeder, epsilon=0.2, **band).solve(p, q, sample_average=free)
    assert again.objective == pytest.approx(sol.objective, abs=1e-12)
    with pytest.raises(ValueError, match="`sample_average`"):
        ng.StochasticVVO(model, feeder, epsilon=0.2, **band).solve(
            p[::-1], q[::-1], sample_average=free
        )
    # at epsilon -> 1 the constraint lets every scenario but one go: here it is the free one
    loose = ng.StochasticVVO(model, feeder, epsilon=0.999, **band).solve(p, q)
    assert abs(loose.objective - free.objective) <= 1e-9
    assert np.allclose(loose.q_g, free.q_g)


def test_an_infeasible_chance_constraint_is_relaxed_to_the_fewest_violations(feeder, forecast33):
    model = ng.linear_model(feeder)
    p, q = _scenarios(forecast33, 0, 4, seed=4)
    sol = ng.StochasticVVO(model, feeder, epsilon=0.2, v_min=0.999, v_max=1.001).solve(p, q)
    assert sol.relaxed and sol.allowed > 0 and sol.n_violating == sol.allowed


def test_a_wrong_solver_answer_is_caught(feeder, forecast33, monkeypatch):
    model = ng.linear_model(feeder)
    p, q = _scenarios(forecast33, 1, 3)
    real = S._Problem.solve

    def lying(self, *args, **kwargs):
        x, obj, status, gap = real(self, *args, **kwargs)
        return x, obj * 0.9, status, gap  # a wrong "optimal" objective

    monkeypatch.setattr(S._Problem, "solve", lying)
    with pytest.raises(ng.VVOError, match="Verification failed"):
        ng.StochasticVVO(model, feeder).solve(p, q)


def test_stochastic_bad_inputs_name_the_argument(feeder):
    model = ng.linear_model(feeder)
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="`epsilon`"):
            ng.StochasticVVO(model, feeder, epsilon=bad)
    n = feeder.n_bus
    with pytest.raises(ValueError, match="S >= 1|at least one"):
        ng.StochasticVVO(model, feeder).solve(np.zeros((0, n)), np.zeros((0, n)))
    with pytest.raises(ValueError, match="`n_scenarios`"):
        fc = ng.synthetic_forecast(feeder, np.zeros((1, n)), np.zeros((1, n)))
        evaluate_uncertainty(feeder, {"lin": model}, fc, n_scenarios=0)
    with pytest.raises(ValueError, match="`rows`"):
        evaluate_uncertainty(feeder, {"lin": model}, fc, rows=[1])  # one row only
    with pytest.raises(ValueError, match="`forecast`"):
        evaluate_uncertainty(ng.ieee33(), {"lin": model}, fc)  # made for another feeder
    with pytest.raises(ValueError, match="`q0`"):
        ng.ExactStochasticVVO(feeder).solve(np.zeros((1, n)), np.zeros((1, n)), q0=np.zeros(3))
    bad = np.zeros((2, n))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ng.StochasticVVO(model, feeder).solve(bad, np.zeros((2, n)))
    with pytest.raises(ValueError, match="`p` holds NaN"):
        ng.synthetic_forecast(feeder, bad, np.zeros((2, n)))


def test_the_exact_sample_average_is_the_exact_reference_for_one_scenario(feeder, forecast33):
    p, q = _scenarios(forecast33, 0, 1)
    ref = ng.ExactVVO(feeder).solve(p[0], q[0])
    sol = ng.ExactStochasticVVO(feeder).solve(p, q)
    assert abs(sol.objective - ref.objective) <= 1e-6 * max(1.0, ref.objective)
    p3, q3 = _scenarios(forecast33, 0, 3)
    sol3 = ng.ExactStochasticVVO(feeder).solve(p3, q3)
    lin = ng.StochasticVVO(ng.linear_model(feeder), feeder).solve(p3, q3)
    exact = ng.ExactStochasticVVO(feeder)
    # on the exact power flow, no worse than the linear model's schedule
    assert sol3.objective <= exact._objective(lin.q_g, p3, q3)[0] + 1e-9


def test_cvar_is_the_tail_mean():
    x = np.arange(1.0, 101.0)
    assert cvar(x, 0.95) == pytest.approx(np.mean(x[-5:]))
    assert cvar(x, 0.0) == pytest.approx(np.mean(x))


def test_table4_on_the_paper_feeder(feeder, data, forecast33):
    models = {"LinDistFlow": ng.linear_model(feeder), "LS": ng.fit_least_squares(data)}
    table, details = evaluate_uncertainty(
        feeder, models, forecast33, rows=[0, 1], n_scenarios=5, epsilons=(0.2,), progress=False
    )
    labels = [label for label, _ in table.rows]
    assert labels[-1] == "No correction" and "Exact AC, stochastic (sequential LPs)" in labels
    mean = table.column("mean |v-1| (%)")
    for label in models:
        # the schedule made on the realised loads is the best of the surrogate's
        assert mean[f"in hindsight ({label})"] <= mean[f"deterministic ({label})"] + 1e-9
    assert mean["No correction"] > max(v for k, v in mean.items() if k != "No correction")
    # each row's voltages are the exact power flow's at the realised loads and its setpoints
    d = details["stochastic (LS)"]
    der = np.asarray(feeder.der_buses)
    p, q = np.asarray(forecast33.realised.p)[:2], np.asarray(forecast33.realised.q)[:2].copy()
    q[:, der] -= d["q_g"]
    v = np.asarray(ng.exact_power_flow(feeder, p, q).v)
    assert np.allclose(v, d["v"], atol=1e-12)
