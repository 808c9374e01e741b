import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

import neogrid_jax as ng
from neogrid_jax import internal


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33(der_buses="paper8")


@pytest.fixture(scope="module")
def data(feeder):
    return ng.make_dataset(feeder, 1500, seed=0)


@pytest.fixture(scope="module")
def scenarios(feeder):
    return ng.make_dataset(feeder, 5, seed=1, q_perturbation=None)


@pytest.fixture(scope="module")
def small_nn(data):
    return ng.fit_mlp(
        data, hidden=6, key=jax.random.PRNGKey(3), steps=400, ls_units=2, progress=False
    )


def _brute_force(model, feeder, p, q):
    """min over all activation patterns of the LP with that pattern fixed (scipy HiGHS)."""
    w1, b1, w2, b2 = (np.asarray(a) for a in model.affine_relu())
    n, der = feeder.n_bus, np.asarray(feeder.der_buses)
    d, k = der.size, w1.shape[0]
    z0 = w1 @ np.concatenate([p, q]) + b1
    a = -w1[:, n + der]
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    best = np.inf
    for pattern in itertools.product([0, 1], repeat=k):
        s = np.array(pattern, float)
        c_s = w2 @ (s * z0) + b2
        g_s = w2 @ (s[:, None] * a)
        # variables [qg (d), t (n)]: min sum t, t >= +-(c + G qg - 1)
        a_ub = np.block([[g_s, -np.eye(n)], [-g_s, -np.eye(n)]])
        b_ub = np.concatenate([1 - c_s, c_s - 1])
        sign = np.where(s > 0, -1.0, 1.0)  # active: z >= 0 -> -A qg <= z0
        a_ub = np.vstack([a_ub, np.hstack([sign[:, None] * a, np.zeros((k, n))])])
        b_ub = np.concatenate([b_ub, -sign * z0])
        res = linprog(
            np.r_[np.zeros(d), np.ones(n)],
            A_ub=a_ub,
            b_ub=b_ub,
            bounds=[*zip(lo, hi), *[(0, None)] * n],
            method="highs",
            options=dict(primal_feasibility_tolerance=1e-10, dual_feasibility_tolerance=1e-10),
        )
        if res.status == 0:
            best = min(best, res.fun)
    return best


def test_milp_equals_brute_force_over_activation_patterns(feeder, small_nn, scenarios):
    fast = ng.vvo_problem(small_nn, feeder)
    plain = ng.vvo_problem(small_nn, feeder, incumbent=False, tighten_rounds=0)
    free = []
    for k in range(5):
        p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
        brute = _brute_force(small_nn, feeder, p, q)
        for prob in (fast, plain):
            sol = prob.solve(p, q, mip_gap=1e-9)
            assert sol.status == "optimal" and not sol.fallback
            assert abs(sol.objective - brute) <= 1e-9 * max(1.0, brute), (k, sol.objective, brute)
        free.append(sol.n_binary_interval)
    assert max(free) > 0  # the MILP really branches: some unit is free over the q_g box


def test_whole_grid_region_enumeration_equals_brute_force(feeder, small_nn, scenarios, monkeypatch):
    # The whole-grid settings (primal simplex; the MILP's optimum as the best region LP of
    # the units tightening leaves free), forced on IEEE 33 with its 6 hidden units.
    monkeypatch.setattr(internal.fast_path, "LARGE_ROWS", 0)
    monkeypatch.setattr(internal.milp, "ENUMERATE_MAX_FREE", 6)
    prob = ng.vvo_problem(small_nn, feeder)
    untightened = ng.vvo_problem(small_nn, feeder, tighten_rounds=0)  # more units left free
    free = []
    for k in range(3):
        p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
        brute = _brute_force(small_nn, feeder, p, q)
        for pr in (prob, untightened):
            sol = pr.solve(p, q)
            assert sol.status == "optimal" and not sol.fallback and "regions" in sol.stage_times
            assert "milp" not in sol.stage_times
            assert abs(sol.objective - brute) <= 1e-9 * max(1.0, brute), (k, sol.objective, brute)
        free.append(sol.n_binary)
    assert max(free) > 0  # some scenario enumerated more than one region
    for seed, hidden in ((0, 12), (2, 8)):  # random networks with optima in mixed patterns
        nn = _random_mlp(jax.random.PRNGKey(seed), feeder, hidden)
        fast = ng.vvo_problem(nn, feeder, tighten_rounds=0)
        plain = ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0)
        for k in range(2):
            p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
            a, b = fast.solve(p, q), plain.solve(p, q, mip_gap=1e-9)
            assert not a.fallback and "milp" not in a.stage_times and "milp" in b.stage_times
            assert abs(a.objective - b.objective) <= 1e-9 * max(1.0, b.objective)
    # above ENUMERATE_MAX_FREE free units the MILP answers as before
    monkeypatch.setattr(internal.milp, "ENUMERATE_MAX_FREE", -1)
    sol = prob.solve(np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0]))
    assert "milp" in sol.stage_times and "regions" not in sol.stage_times


def test_region_lps_from_the_relaxation_equal_the_region_lps(feeder, scenarios):
    # Whole grids solve each region LP as the relaxation with the free units fixed, warm
    # from the last basis: the same optimum as the region LP built on its own, for every
    # pattern of the free units, in any order (flips back and forth included).
    import itertools

    fp = internal.fast_path
    for seed, hidden in ((0, 12), (2, 8)):
        net = internal.ReluNet(_random_mlp(jax.random.PRNGKey(seed), feeder, hidden), feeder)
        lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
        search = fp.IncumbentSearch(net, lo, hi)
        for k in range(2):
            z0 = net.z0(np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k]))
            low, up = net.interval_bounds(z0, lo, hi)
            free = (low < 0) & (up > 0)
            assert 2 <= free.sum() <= 10
            lp = fp.relaxation(net, lo, hi, z0, low, up, np.inf)
            assert lp.solve(fp.deviation_cost(net))
            solver = fp._RegionSolver(net, lo, hi, z0, low, up, free, lp.highs.getBasis())
            idx = np.nonzero(free)[0][:4]
            patterns = []
            for bits in itertools.product((False, True), repeat=idx.size):
                pattern = low >= 0
                pattern[idx] = bits
                patterns.append(pattern)
            for pattern in patterns + patterns[::-1]:
                pattern[np.nonzero(free)[0][4:]] = False  # the rest inactive
                a, b = solver.solve(pattern), search.region_lp(z0, pattern, free)
                assert (a is None) == (b is None)
                if a is not None:
                    assert abs(a[1] - b[1]) <= 1e-9 * max(1.0, b[1]), (a[1], b[1])
                    # both minimisers lie in the piece: the network equals the LP there
                    qa = np.clip(a[0], lo, hi)
                    assert abs(net.objective(z0, qa) - a[1]) <= 1e-7 * max(1.0, a[1])


def _random_mlp(key, feeder, hidden):
    """A random one-hidden-layer network on the feeder's inputs, outputs near 1 p.u."""
    n = feeder.n_bus
    k1, k2, k3 = jax.random.split(key, 3)
    w1 = jax.random.normal(k1, (hidden, 2 * n))
    b1 = 0.3 * jax.random.normal(k2, (hidden,))
    w2 = 0.3 * jax.random.normal(k3, (n, hidden)) / hidden
    x_min = jnp.concatenate([jnp.zeros(n), -jnp.full(n, 0.8)])
    x_max = jnp.concatenate([jnp.full(n, 0.3), jnp.full(n, 0.4)])
    return ng.MLP((w1, w2), (b1, jnp.zeros(n)), x_min, x_max, jnp.full(n, 0.9), jnp.full(n, 1.1))


def test_fast_path_equals_plain_milp_and_scip_on_random_networks(feeder, scenarios):
    import pyscipopt  # noqa: F401 - in the test extras: a missing SCIP fails, never skips

    for seed in range(3):
        nn = _random_mlp(jax.random.PRNGKey(seed), feeder, 10)
        fast, plain = (
            ng.vvo_problem(nn, feeder),
            ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0),
        )
        for k in range(2):
            p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
            a, b = fast.solve(p, q, mip_gap=1e-9), plain.solve(p, q, mip_gap=1e-9)
            c = plain.solve(p, q, cvxpy_solver="SCIP", mip_gap=1e-9)
            assert not a.fallback
            assert abs(a.objective - b.objective) <= 1e-9 * max(1.0, b.objective)
            assert abs(a.objective - c.objective) <= 1e-6 * max(1.0, c.objective)
            assert a.n_binary <= a.n_binary_interval


def test_fast_path_equals_plain_milp_and_scip_on_a_trained_network(data, scenarios):
    import pyscipopt  # noqa: F401 - in the test extras: a missing SCIP fails, never skips

    feeder = ng.ieee33()  # 32 DERs: the setting where units are free over the q_g box
    nn = ng.fit_mlp(data, hidden=64, key=jax.random.PRNGKey(0), steps=300, progress=False)
    fast, plain = (
        ng.vvo_problem(nn, feeder),
        ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0),
    )
    for k in range(2):
        p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
        a, b = fast.solve(p, q, mip_gap=1e-9), plain.solve(p, q, mip_gap=1e-9)
        c = fast.solve(p, q, cvxpy_solver="SCIP", mip_gap=1e-9)
        assert not a.fallback and a.n_bound_lp > 0  # the fast path answered, not the plain MILP
        assert abs(a.objective - b.objective) <= 1e-9 * max(1.0, b.objective)
        assert abs(a.objective - c.objective) <= 1e-6
        assert a.n_binary < a.n_binary_interval  # the tightening fixed units


def test_lagrangian_bounds_are_valid_and_tight_at_the_optimal_duals(feeder, scenarios):
    # The bound-tightening LPs of the free units, solved exactly, against the weak-duality
    # bounds that stage 2 uses to settle units without their own LP.
    nn = _random_mlp(jax.random.PRNGKey(2), feeder, 10)
    prob = ng.vvo_problem(nn, feeder)
    net = prob.net
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    z0 = net.z0(p, q)
    low, up = net.interval_bounds(z0, prob.lo, prob.hi)
    ub = prob.search.find(z0, low, up).objective
    lp = internal.fast_path.relaxation(net, prob.lo, prob.hi, z0, low, up, 1.01 * ub)
    free = np.nonzero((low < 0) & (up > 0))[0]
    assert free.size >= 3
    costs = np.zeros((2 * free.size, lp.n_col))
    costs[: free.size, : net.d], costs[free.size :, : net.d] = net.a[free], -net.a[free]
    exact = np.array([lp.solve(c)[1] for c in costs])  # min and max of each z_j - z0_j
    rng = np.random.default_rng(0)
    for k, c in enumerate(costs):
        lp.solve(c)
        y = np.asarray(lp.last_solution.row_dual)
        own = lp.lagrangian_bounds(c[None], y)[0]
        assert abs(own - exact[k]) <= 1e-7 * (1 + abs(exact[k]))  # tight at its own duals
        for mult in (y, rng.normal(size=y.size), -y):  # any multipliers: lower bounds
            plain = lp.lagrangian_bounds(costs, mult, scale=False)
            lb = lp.lagrangian_bounds(costs[:, : net.d], mult, slice(0, net.d))  # best beta
            assert np.all(np.isfinite(lb))  # every column is bounded, signs are clipped
            assert np.all(lb <= exact + 1e-9 * (1 + abs(exact)))
            # The best scaling beta >= 0 of the multipliers: never below beta = 1, and at
            # least the best of a fine grid of betas.
            grid = [
                lp.lagrangian_bounds(costs, b * mult, scale=False)
                for b in np.linspace(0.0, 4.0, 401)
            ]
            assert np.all(lb >= plain - 1e-12)
            assert np.all(lb >= np.max(grid, axis=0) - 1e-9 * (1 + abs(lb)))
    sol = prob.solve(p, q)
    assert sol.n_bound_lp > 0 and not sol.fallback


def test_corrupted_bounds_or_incumbent_fall_back_to_the_plain_milp(feeder, scenarios, monkeypatch):
    fp = internal.fast_path
    nn = _random_mlp(jax.random.PRNGKey(1), feeder, 10)
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    truth = ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0).solve(p, q, mip_gap=1e-9)
    honest_tighten, honest_find = fp.BoundTightening.tighten, fp.IncumbentSearch.find

    def bad_bounds(self, z0, low, up, incumbent, cutoff):
        low, up, counts = honest_tighten(self, z0, low, up, incumbent, cutoff)
        z_inc = z0 + self.net.a @ incumbent.q
        return np.where(z_inc < 0, 0.01, low), up, counts  # "proves" inactive units active

    def subtle_bounds(self, z0, low, up, incumbent, cutoff):
        # One bound moved just past the incumbent: the MILP stays feasible, but the
        # optimum (here the incumbent) is cut off, so the answer would be worse.
        low, up, counts = honest_tighten(self, z0, low, up, incumbent, cutoff)
        z_inc = z0 + self.net.a @ incumbent.q
        j = int(np.argmax(np.where(z_inc < 0, up - z_inc, -np.inf)))
        low = low.copy()
        low[j] = 0.5 * (z_inc[j] + up[j])  # between the incumbent's value and the upper bound
        return low, up, counts

    def bad_incumbent(self, z0, low, up):
        inc = honest_find(self, z0, low, up)
        inc.objective = 0.5 * inc.objective  # claims a better objective than it has
        return inc

    for cls, name, patch in (
        (fp.BoundTightening, "tighten", bad_bounds),
        (fp.BoundTightening, "tighten", subtle_bounds),
        (fp.IncumbentSearch, "find", bad_incumbent),
    ):
        monkeypatch.setattr(cls, name, patch)
        sol = ng.vvo_problem(nn, feeder).solve(p, q, mip_gap=1e-9)
        assert sol.fallback, patch.__name__
        assert abs(sol.objective - truth.objective) <= 1e-9 * max(1.0, truth.objective), name
        monkeypatch.undo()


def test_every_answer_is_verified_end_to_end(feeder, data, scenarios, small_nn, monkeypatch):
    """A solver interface that returns a wrong point is caught, on the fast path too."""
    honest = ng.VVOProblem._run

    def perturbed(self, solver, opts):
        q_g, v, obj, status, gap = honest(self, solver, opts)
        return np.clip(q_g - 0.05, self.lo, self.hi), v, obj, status, gap

    monkeypatch.setattr(ng.VVOProblem, "_run", perturbed)
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    for model in (ng.LinDistFlow(feeder), ng.fit_least_squares(data), small_nn):
        with pytest.raises(ng.VVOError, match="Verification failed"):
            ng.solve_vvo(model, feeder, p, q)


def test_solver_failures_give_vvo_errors(feeder, small_nn, scenarios, monkeypatch):
    import cvxpy as cp

    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    for status in ("infeasible", "unbounded"):

        def fake_solve(self, *args, status=status, **kwargs):
            self._status = status
            return None

        monkeypatch.setattr(cp.Problem, "solve", fake_solve)
        for model in (ng.LinDistFlow(feeder), small_nn):
            with pytest.raises(ng.VVOError, match=f"is {status}"):
                ng.solve_vvo(model, feeder, p, q)
        monkeypatch.undo()


@pytest.mark.parametrize("whole_grid", [False, True])
def test_lp_models_verified_within_limits_and_optimal(
    feeder, data, scenarios, whole_grid, monkeypatch
):
    if whole_grid:  # the dense (least-squares) LP as its dual in HiGHS, forced on IEEE 33
        monkeypatch.setattr(internal.fast_path, "LARGE_ROWS", 0)
    der = np.asarray(feeder.der_buses)
    n, d = feeder.n_bus, der.size
    for model in (ng.LinDistFlow(feeder), ng.fit_least_squares(data)):
        problem = ng.vvo_problem(model, feeder)
        dual = whole_grid and isinstance(model, ng.LeastSquares)
        assert (problem.dual is not None) == dual
        for k in range(3):
            p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
            sol = problem.solve(p, q)
            assert sol.status == "optimal" and sol.n_binary == 0 and not sol.fallback
            assert ("dual" in sol.stage_times) == dual
            assert np.all(sol.q_g <= np.asarray(feeder.q_max) + 1e-9)
            assert np.all(sol.q_g >= np.asarray(feeder.q_min) - 1e-9)
            # an independent LP: v = c + G q_g from the model itself, solved by scipy
            c = np.asarray(model(jnp.asarray(p), jnp.asarray(q)))
            g = np.stack(
                [
                    np.asarray(model(jnp.asarray(p), jnp.asarray(q).at[der[j]].add(-1.0))) - c
                    for j in range(d)
                ],
                axis=1,
            )
            a_ub = np.block([[g, -np.eye(n)], [-g, -np.eye(n)]])
            res = linprog(
                np.r_[np.zeros(d), np.ones(n)],
                A_ub=a_ub,
                b_ub=np.r_[1 - c, c - 1],
                bounds=[*zip(np.asarray(feeder.q_min), np.asarray(feeder.q_max)), *[(0, None)] * n],
                method="highs",
            )
            assert res.status == 0 and abs(res.fun - sol.objective) <= 1e-9
    if whole_grid:  # a dual that fails its certificate: cvxpy's LP answers, marked fallback
        monkeypatch.setattr(internal.milp.DenseDualLP, "solve", lambda self, c, t=None: None)
        again = problem.solve(p, q)
        assert again.fallback and abs(again.objective - sol.objective) <= 1e-9


def test_highs_agrees_with_scip(feeder, data, scenarios):
    import pyscipopt  # noqa: F401 - in the test extras: a missing SCIP fails, never skips

    nn = ng.fit_mlp(data, hidden=64, key=jax.random.PRNGKey(0), steps=300, progress=False)
    prob = ng.vvo_problem(nn, feeder)
    for k in range(2):
        p, q = np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
        a = prob.solve(p, q, mip_gap=1e-9)
        b = prob.solve(p, q, cvxpy_solver="SCIP", mip_gap=1e-9)
        assert abs(a.objective - b.objective) <= 1e-6


def test_verification_catches_a_wrong_optimum(feeder, data, scenarios):
    """The cvxpy 1.9.3 + HiGHS bug returned 'optimal' points inconsistent with the model
    (an expression divided by a scalar, e.g. `X @ q / 10`). With the pinned cvxpy we
    reproduce its effect on the returned point and check that verification rejects it."""
    import cvxpy as cp

    model = ng.LinDistFlow(feeder)
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    sol = ng.solve_vvo(model, feeder, p, q)
    ng.verify_vvo(model, feeder, p, q, sol)  # the genuine answer passes
    fields = dict(v_model=sol.v_model, status="optimal", solve_time=0.0, n_binary=0, gap=0.0)
    wrong = ng.VVOSolution(**fields, q_g=sol.q_g / 10, objective=sol.objective)
    with pytest.raises(ng.VVOError, match="Verification failed"):
        ng.verify_vvo(model, feeder, p, q, wrong)
    # a misreported objective is caught too (tolerance: 1e-6 per bus, 3.2e-5 here)
    off = ng.VVOSolution(**fields, q_g=sol.q_g, objective=sol.objective + 1e-4)
    with pytest.raises(ng.VVOError, match="objective differing.*wrong 'optimal'"):
        ng.verify_vvo(model, feeder, p, q, off)
    # a solver stopped short of an optimum (a time limit) is named as such, with its status
    stopped = ng.VVOSolution(
        **(fields | {"status": "user_limit"}), q_g=sol.q_g, objective=sol.objective + 1e-4
    )
    with pytest.warns(DeprecationWarning, match="VVOSolution"):  # positional: one more release
        old = ng.VVOSolution(sol.q_g, sol.v_model, sol.objective, "optimal", 0.0, 0, 0.0)
    assert old.objective == sol.objective and old.stage_times == {} and old.n_bound_lp == 0
    with pytest.raises(ng.VVOError, match="solver status 'user_limit': it stopped before"):
        ng.verify_vvo(model, feeder, p, q, stopped)
    # the original case: an LP written with `X @ q / 10`, solved through cvxpy + HiGHS
    x = np.asarray(model.X)[:, np.asarray(feeder.der_buses)]
    qv = cp.Variable(x.shape[1])
    t = cp.Variable(x.shape[0])
    c = np.asarray(model(jnp.asarray(p), jnp.asarray(q)))
    v = c + 10 * (x @ qv / 10)
    prob = cp.Problem(cp.Minimize(cp.sum(t)), [t >= v - 1, t >= 1 - v, qv >= -0.1, qv <= 0.6])
    prob.solve(solver=cp.HIGHS)
    answer = ng.VVOSolution(
        q_g=np.asarray(qv.value),
        v_model=np.asarray(v.value),
        objective=float(prob.value),
        status=prob.status,
        solve_time=0.0,
        n_binary=0,
        gap=0.0,
    )
    if tuple(int(a) for a in cp.__version__.split(".")[:2]) >= (1, 9):
        with pytest.raises(ng.VVOError):
            ng.verify_vvo(model, feeder, p, q, answer)
    else:
        ng.verify_vvo(model, feeder, p, q, answer)  # correct on the pinned cvxpy
        assert abs(answer.objective - sol.objective) <= 1e-7


def test_bad_inputs(feeder, data, scenarios, small_nn):
    p, q = scenarios.p[0], scenarios.q[0]
    inverted = eqx.tree_at(lambda f: f.q_min, feeder, feeder.q_max + 0.1)
    with pytest.raises(ValueError, match="(?i)inverted"):
        ng.solve_vvo(ng.LinDistFlow(feeder), inverted, p, q)
    with pytest.raises(ValueError, match="(?i)inverted"):
        ng.ExactVVO(inverted)
    nonfinite = eqx.tree_at(lambda f: f.q_max, feeder, feeder.q_max.at[0].set(jnp.inf))
    with pytest.raises(ValueError, match="finite"):
        ng.solve_vvo(ng.LinDistFlow(feeder), nonfinite, p, q)
    other = ng.radial_feeder([-1, 0, 1], [0.1] * 3, [0.1] * 3, [0.1] * 3, [0.0] * 3)
    with pytest.raises(ValueError, match="buses"):
        ng.solve_vvo(ng.LinDistFlow(other), feeder, p, q)
    deep = ng.fit_mlp(data, hidden=(4, 4), key=jax.random.PRNGKey(0), steps=10, progress=False)
    with pytest.raises(ValueError, match="one hidden layer"):
        ng.solve_vvo(deep, feeder, p, q)
    with pytest.raises(ValueError, match="supports LinDistFlow"):
        ng.solve_vvo(ng.ExactPowerFlow(feeder), feeder, p, q)
    with pytest.raises(ValueError, match="finite"):
        ng.solve_vvo(small_nn, feeder, p.at[0].set(jnp.nan), q)


def test_exact_ac_reference_beats_or_matches_surrogate_setpoints(feeder, data, scenarios):
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    ref = ng.vvo_reference(feeder, p, q)
    der = np.asarray(feeder.der_buses)
    for model in (ng.LinDistFlow(feeder), ng.fit_least_squares(data)):
        sol = ng.solve_vvo(model, feeder, p, q)
        qn = q.copy()
        qn[der] -= sol.q_g
        v = np.asarray(ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(qn)).v)
        assert ref.objective <= np.sum(np.abs(v - 1)) + 1e-9


def test_exact_reference_that_does_not_reproduce_raises_or_is_kept_and_counted(
    feeder, scenarios, monkeypatch
):
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    der = np.asarray(feeder.der_buses)
    short = ng.ExactVVO(feeder, max_steps=1)  # one step from two starts: they disagree
    with pytest.raises(ng.VVOError, match="not reproducible"):
        short.solve(p, q)
    kept = short.solve(p, q, require_agreement=False)
    assert kept.status == "not_reproducible" and not kept.converged
    assert kept.gap > 1e-6 * max(1.0, kept.objective)
    qn = q.copy()
    qn[der] -= kept.q_g
    v = np.asarray(ng.power_flow(feeder, jnp.asarray(p), jnp.asarray(qn)).v)
    assert abs(kept.objective - np.sum(np.abs(v - 1))) <= 1e-12  # the better start's point
    full = ng.ExactVVO(feeder).solve(p, q)
    assert full.status == "optimal" and full.objective <= kept.objective + 1e-12
    # every scenario made to disagree: the batch names the scenario; the table counts them
    monkeypatch.setattr("neogrid_jax._vvo.exact.REFERENCE_RTOL", -1.0)
    models = {"lin": ng.LinDistFlow(feeder)}
    with pytest.raises(ng.VVOError, match="Scenario 0: The exact-AC reference"):
        ng.evaluate_vvo(feeder, models, scenarios.p[:2], scenarios.q[:2])
    _, details = ng.evaluate_vvo(
        feeder, models, scenarios.p[:2], scenarios.q[:2], require_agreement=False
    )
    ref = details["Exact AC (reference)"]
    assert ref["not_reproducible"] == 2 and ref["max_start_gap"] >= 0.0


def test_parallel_workers_give_the_same_answers(feeder, small_nn, scenarios):
    p, q = scenarios.p[:3], scenarios.q[:3]
    serial = ng.solve_vvo_batch(small_nn, feeder, p, q, workers=1)
    parallel = ng.solve_vvo_batch(small_nn, feeder, p, q, workers=2)
    for a, b in zip(serial, parallel):
        assert abs(a.objective - b.objective) <= 1e-9
        assert np.allclose(a.q_g, b.q_g, atol=1e-7)
    with pytest.raises(ValueError, match="workers"):
        ng.solve_vvo_batch(small_nn, feeder, p, q, workers=0)
    with pytest.raises(ValueError, match="shape"):
        ng.solve_vvo_batch(small_nn, feeder, p[0], q[0])
    with pytest.raises(ValueError, match="q0"):
        ng.solve_vvo_batch("ac", feeder, p, q, q0=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="shape"):
        ng.evaluate_vvo(feeder, {"nn": small_nn}, p[:, :4], q[:, :4])


def test_dense_lp_retries_a_warm_start_that_ends_without_a_verdict():
    # HiGHS once ended a warm-started bound LP with status Unknown on SimBench MV (a
    # numerical failure from the previous basis; the LP was feasible and a fresh solve
    # found its optimum). HighsLP retries such a solve once from scratch.
    import highspy

    from neogrid_jax.internal import HighsLP

    lp = HighsLP(
        np.array([[1.0, 1.0]]), np.array([1.0]), np.array([np.inf]), np.zeros(2), np.full(2, 10.0)
    )

    class Flaky:  # the first verdict after a run is "Unknown"
        def __init__(self, h):
            self.h, self.runs, self.cleared, self.flaky = h, 0, 0, True

        def __getattr__(self, name):
            return getattr(self.h, name)

        def run(self):
            self.runs += 1
            return self.h.run()

        def clearSolver(self):
            self.cleared += 1
            return self.h.clearSolver()

        def getModelStatus(self):
            if self.flaky:
                self.flaky = False
                return highspy.HighsModelStatus.kUnknown
            return self.h.getModelStatus()

    lp.highs = Flaky(lp.highs)
    x, obj = lp.solve(np.array([1.0, 2.0]))
    assert (lp.highs.runs, lp.highs.cleared) == (2, 1)
    np.testing.assert_allclose(x, [1.0, 0.0], atol=1e-12)
    assert abs(obj - 1.0) <= 1e-12
    # An infeasible LP is a verdict: no retry, no answer.
    bad = HighsLP(
        np.array([[1.0, 1.0]]), np.array([30.0]), np.array([np.inf]), np.zeros(2), np.full(2, 10.0)
    )
    bad.highs = Flaky(bad.highs)
    bad.highs.flaky = False
    assert bad.solve(np.array([1.0, 2.0])) is None and bad.highs.runs == 1


def test_stability_penalty_bounds_match_vvo_and_remove_binaries(data, scenarios):
    from neogrid_jax.internal import box_bounds as _box_bounds

    feeder = ng.ieee33()  # 32 DERs: a box wide enough to leave units unstable
    train = ng.make_dataset(feeder, 600, seed=0)
    fit = dict(hidden=16, key=jax.random.PRNGKey(4), steps=600, ls_units=0, progress=False)
    nets = {w: ng.fit_mlp(train, stability=w, feeder=feeder, **fit) for w in (0.0, 1e-2)}
    n, der = feeder.n_bus, np.asarray(feeder.der_buses)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    x = np.concatenate([np.asarray(train.p), np.asarray(train.q)], axis=1)
    unstable = {}
    for w, nn in nets.items():
        span = np.asarray(nn.x_max - nn.x_min)
        cols = n + der
        low, up = _box_bounds(
            nn.weights[0],
            nn.biases[0],
            jnp.asarray((x - np.asarray(nn.x_min)) / span),
            cols,
            -hi / span[cols],
            -lo / span[cols],
        )
        # The penalty's bounds (scaled inputs) are the VVO problem's interval bounds.
        net = internal.ReluNet(nn, feeder)
        for k in range(3):
            ref_lo, ref_up = net.interval_bounds(net.z0(x[k, :n], x[k, n:]), lo, hi)
            np.testing.assert_allclose(low[k], ref_lo, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(up[k], ref_up, rtol=1e-10, atol=1e-10)
        unstable[w] = float(jnp.mean(jnp.sum((low < 0) & (up > 0), axis=1)))
    assert unstable[0.0] >= 1.0 and unstable[1e-2] < 0.5 * unstable[0.0], unstable
    # The fast path on the penalised network still equals the plain MILP.
    stable = nets[1e-2]
    fast = ng.vvo_problem(stable, feeder)
    plain = ng.vvo_problem(stable, feeder, incumbent=False, tighten_rounds=0)
    for k in range(2):
        p, q = np.asarray(train.p[k]), np.asarray(train.q[k])
        a, b = fast.solve(p, q, mip_gap=1e-9), plain.solve(p, q, mip_gap=1e-9)
        assert not a.fallback
        assert abs(a.objective - b.objective) <= 1e-9 * max(1.0, b.objective)
    with pytest.raises(ValueError, match="feeder"):
        ng.fit_mlp(
            data, hidden=4, key=jax.random.PRNGKey(0), steps=1, stability=1.0, progress=False
        )
    with pytest.raises(ValueError, match="one hidden layer"):
        ng.fit_mlp(
            data,
            hidden=(4, 4),
            key=jax.random.PRNGKey(0),
            steps=1,
            stability=1.0,
            feeder=feeder,
            progress=False,
        )
    with pytest.raises(ValueError, match="non-negative"):
        ng.fit_mlp(
            data,
            hidden=4,
            key=jax.random.PRNGKey(0),
            steps=1,
            stability=-1.0,
            feeder=feeder,
            progress=False,
        )
    with pytest.raises(ValueError, match="fingerprint"):  # data is the 8-DER feeder's
        ng.fit_mlp(
            data,
            hidden=4,
            key=jax.random.PRNGKey(0),
            steps=1,
            stability=1.0,
            feeder=feeder,
            progress=False,
        )


def test_each_fast_path_check_alone_forces_the_fallback(feeder, scenarios, monkeypatch):
    # Each check of the fast path, with everything else consistent: the MILP stage returns
    # an answer that passes verification and every other check, so only the check under
    # test can send the scenario to the plain MILP (`fallback=True`). The cutoff reaches
    # HiGHS as `objective_bound`.
    fp = internal.fast_path
    nn = _random_mlp(jax.random.PRNGKey(1), feeder, 10)
    p, q = np.asarray(scenarios.p[0]), np.asarray(scenarios.q[0])
    prob = ng.vvo_problem(nn, feeder)
    net = prob.net
    truth = ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0).solve(p, q, mip_gap=1e-9)
    z0 = net.z0(p, q)
    low, up = net.interval_bounds(z0, prob.lo, prob.hi)
    ub = prob.search.find(z0, low, up).objective

    def answer(q_g, status="optimal"):
        v = net.w2 @ np.maximum(z0 + net.a @ q_g, 0.0) + net.b2
        return lambda self, solver, opts: (q_g, v, float(np.sum(np.abs(v - 1))), status, 0.0)

    honest = prob.solve(p, q, mip_gap=1e-9)
    assert not honest.fallback and abs(honest.objective - truth.objective) <= 1e-9

    # 1. the incumbent outside the tightened bounds (the MILP's answer itself is right)
    honest_tighten = fp.BoundTightening.tighten

    def excluding(self, z0, low, up, incumbent, cutoff):
        low, up, counts = honest_tighten(self, z0, low, up, incumbent, cutoff)
        z_inc = z0 + self.net.a @ incumbent.q
        j = int(np.argmax(z_inc))
        up = up.copy()
        up[j] = z_inc[j] - 1e-3  # one bound moved just past the incumbent
        return low, up, counts

    with monkeypatch.context() as m:
        m.setattr(fp.BoundTightening, "tighten", excluding)
        m.setattr(ng.VVOProblem, "_run", answer(truth.q_g))
        assert ng.vvo_problem(nn, feeder).solve(p, q).fallback
    # 2. a MILP objective above the incumbent's (a feasible, consistent, worse point)
    worse = np.clip(truth.q_g + 0.3 * (prob.hi - prob.lo), prob.lo, prob.hi)
    assert answer(worse)(None, None, None)[2] > ub + 1e-3
    with monkeypatch.context() as m:
        m.setattr(ng.VVOProblem, "_run", answer(worse))
        assert ng.vvo_problem(nn, feeder).solve(p, q).fallback
    # 3. a MILP that does not end "optimal"
    with monkeypatch.context() as m:
        m.setattr(ng.VVOProblem, "_run", answer(truth.q_g, "optimal_inaccurate"))
        assert ng.vvo_problem(nn, feeder).solve(p, q).fallback
    # 4. the cutoff: the incumbent's objective (plus a margin) is HiGHS's objective bound
    seen = []
    honest_run = ng.VVOProblem._run

    def spy(self, solver, opts):
        seen.append(dict(opts))
        return honest_run(self, solver, opts)

    with monkeypatch.context() as m:
        m.setattr(ng.VVOProblem, "_run", spy)
        assert not ng.vvo_problem(nn, feeder).solve(p, q).fallback
    assert len(seen) == 1 and seen[0]["objective_bound"] == pytest.approx(ub, rel=1e-6)
    assert seen[0]["objective_bound"] >= ub


def test_lindistflow_lp_in_branch_flows_only_for_the_feeders_own_sensitivities(feeder, scenarios):
    from neogrid_jax._vvo import milp

    own = ng.LinDistFlow(feeder)
    assert type(milp.affine_in_qg(own, feeder)[1]).__name__ == "BranchFlowMap"
    # a LinDistFlow given other sensitivities keeps the dense rows, and the LP answers agree
    other = ng.LinDistFlow(R=own.R, X=own.X * (1 + 1e-6 * jnp.eye(feeder.n_bus)))
    assert type(milp.affine_in_qg(other, feeder)[1]).__name__ == "DenseMap"
    p, q = np.asarray(scenarios.p[1]), np.asarray(scenarios.q[1])
    a, b = ng.solve_vvo(own, feeder, p, q), ng.solve_vvo(other, feeder, p, q)
    assert abs(a.objective - b.objective) <= 1e-5 * a.objective


def test_exact_reference_sparse_linearisation_is_the_jacobian(feeder, scenarios):
    from scipy.sparse.linalg import spsolve

    p, q = np.asarray(scenarios.p[2]), np.asarray(scenarios.q[2])
    sparse, dense = (
        ng.ExactVVO(feeder, linearisation="sparse"),
        ng.ExactVVO(feeder, linearisation="dense"),
    )
    der = np.asarray(feeder.der_buses)
    qg = np.random.default_rng(1).uniform(feeder.q_min, feeder.q_max)
    args = (jnp.asarray(qg), jnp.asarray(p), jnp.asarray(q), None)
    jac = np.asarray(dense._jac(*args))  # reverse mode through the power flow's adjoint
    qn = q.copy()
    qn[der] -= qg
    eq, dv = sparse._linear.rows(np.asarray(sparse._phasors(*args)), p, qn)
    dq = np.random.default_rng(2).normal(size=der.size)
    ab = spsolve(eq[:, der.size :].tocsc(), -(eq[:, : der.size] @ dq))
    lin = dv @ np.concatenate([dq, ab])
    np.testing.assert_allclose(lin, jac @ dq, rtol=0, atol=1e-12 * np.max(np.abs(jac @ dq)))
    a, b = sparse.solve(p, q), dense.solve(p, q)
    assert abs(a.objective - b.objective) <= 1e-9 * b.objective
    np.testing.assert_allclose(a.q_g, b.q_g, atol=1e-8)
    with pytest.raises(ValueError, match="`linearisation`"):
        ng.ExactVVO(feeder, linearisation="newton")


def test_every_vvo_method_shares_one_interface(feeder, scenarios, small_nn):
    """LP, MILP and the exact-AC optimum answer one scenario through the same
    `solve(p, q, *, load_scale=None)`, `vvo_method` picks each, and the batch solves
    each without knowing which it is; a surrogate refuses `load_scale` and `q0`, by name."""
    p, q = np.asarray(scenarios.p[:2]), np.asarray(scenarios.q[:2])
    kinds = {"lin": ng.LinDistFlow(feeder), "nn": small_nn, "ac": "ac"}
    expected = {"lin": ng.LinearVVO, "nn": ng.ReluVVO, "ac": ng.ExactVVO}
    for key, model in kinds.items():
        method = ng.vvo_method(model, feeder)
        assert isinstance(method, ng.AbstractVVO) and type(method) is expected[key]
        one = method.solve(p[0], q[0], load_scale=None)
        assert isinstance(one, ng.VVOSolution) and one.converged
        batch = ng.solve_vvo_batch(model, feeder, p, q, progress=False)
        np.testing.assert_allclose(batch[0].q_g, one.q_g, atol=1e-7)
    with pytest.raises(ValueError, match="`load_scale`"):
        ng.vvo_method(small_nn, feeder).solve(p[0], q[0], load_scale=np.ones(3))
    with pytest.raises(ValueError, match="`q0`"):
        ng.solve_vvo_batch(small_nn, feeder, p, q, q0=np.zeros((2, feeder.n_der)))
    with pytest.raises(ValueError, match="`model`"):
        ng.vvo_method("exact", feeder)


def test_the_exact_power_flow_is_a_model_like_the_surrogates(feeder, scenarios):
    """`ng.ExactPowerFlow(feeder)` is the exact model everywhere `"ac"` is its short name:
    the batch gives the same optimum from either (fails where the object is taken for a
    surrogate)."""
    p, q = np.asarray(scenarios.p[:1]), np.asarray(scenarios.q[:1])
    assert type(ng.vvo_method(ng.ExactPowerFlow(feeder), feeder)) is ng.ExactVVO
    a = ng.solve_vvo_batch(ng.ExactPowerFlow(feeder), feeder, p, q, progress=False)
    b = ng.solve_vvo_batch("ac", feeder, p, q, progress=False)
    np.testing.assert_array_equal(a[0].q_g, b[0].q_g)
