import itertools
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import jax_compile_log

import neogrid_jax as ng
from neogrid_jax.internal import project_delta_sigma as _project_delta_sigma, stability_row_sums


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33()


@pytest.fixture(scope="module")
def scenarios(feeder):
    return ng.make_dataset(feeder, 24, seed=1, q_perturbation=None)


def _rule(d=1, v_ref=1.0, delta=0.02, sigma=0.08, q_bar=0.5):
    return ng.VoltVarRule(
        jnp.full(d, v_ref), jnp.full(d, delta), jnp.full(d, sigma), jnp.full(d, q_bar)
    )


def test_rule_breakpoints_symmetry_saturation():
    r = _rule()
    v = jnp.array([[0.90], [0.92], [0.95], [0.98], [1.0], [1.02], [1.05], [1.08], [1.2]])
    q = np.asarray(r(v))[:, 0]
    assert np.allclose(q, [0.5, 0.5, 0.25, 0.0, 0.0, 0.0, -0.25, -0.5, -0.5], atol=1e-12)
    x = jnp.linspace(0.0, 0.3, 31)[:, None]
    assert np.allclose(np.asarray(r(1.0 + x)), -np.asarray(r(1.0 - x)), atol=1e-12)
    vp, qp = r.curve()
    assert np.allclose(np.asarray(vp), [[0.92, 0.98, 1.02, 1.08]])
    back = ng.VoltVarRule.from_curve(vp, qp)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(r)):
        assert np.allclose(np.asarray(a), np.asarray(b))


def test_projection_feasible_idempotent_and_closest(feeder):
    key = jax.random.PRNGKey(0)
    ks = jax.random.split(key, 4)
    d = feeder.n_der
    raw = ng.VoltVarRule(
        1 + 0.2 * jax.random.normal(ks[0], (d,)),
        0.05 * jax.random.normal(ks[1], (d,)),
        0.1 + 0.1 * jax.random.normal(ks[2], (d,)),
        jax.random.uniform(ks[3], (d,), maxval=1.0),
    )
    proj = ng.project_rule(raw, feeder)
    assert not any(ng.check_rule(proj, feeder).values())
    again = ng.project_rule(proj, feeder)
    for a, b in zip(jax.tree.leaves(proj), jax.tree.leaves(again)):
        assert np.allclose(np.asarray(a), np.asarray(b), atol=1e-15)
    # the (delta, sigma) projection is the closest feasible point: brute force on a fine grid
    grid_d, grid_s = np.meshgrid(np.linspace(0, 0.03, 301), np.linspace(0.02, 0.18, 1601))
    feas = grid_s >= grid_d + 0.02 - 1e-12
    pts = np.stack([grid_d[feas], grid_s[feas]], 1)
    for dl, sg in itertools.product([-0.02, 0.01, 0.05], [-0.05, 0.03, 0.1, 0.3]):
        pd, ps = (float(a) for a in _project_delta_sigma(jnp.array(dl), jnp.array(sg)))
        ours = (pd - dl) ** 2 + (ps - sg) ** 2
        brute = np.min((pts[:, 0] - dl) ** 2 + (pts[:, 1] - sg) ** 2)
        assert ours <= brute + 1e-9
        assert 0 <= pd <= 0.03 and pd + 0.02 - 1e-12 <= ps <= 0.18
    # the joint (delta, sigma, q_bar) projection with the stability half-space, per DER
    c = np.asarray(0.9 / stability_row_sums(feeder))
    grid = np.meshgrid(
        np.linspace(0, 0.03, 31),
        np.linspace(0.02, 0.18, 161),
        np.linspace(0, 0.6, 301),
        indexing="ij",
    )
    for i in (int(np.argmin(c)), int(np.argmax(c)), 5):
        ok = (grid[1] >= grid[0] + 0.02 - 1e-12) & (grid[2] <= c[i] * (grid[1] - grid[0]) + 1e-12)
        pts3 = np.stack([g[ok] for g in grid], 1)
        for x in ([0.0, 0.03, 0.6], [0.04, 0.01, 0.3], [0.01, 0.2, 0.05]):
            d = feeder.n_der
            r = ng.VoltVarRule(jnp.ones(d), jnp.full(d, x[0]), jnp.full(d, x[1]), jnp.full(d, x[2]))
            pr = ng.project_rule(r, feeder)
            ours = np.array([float(pr.delta[i]), float(pr.sigma[i]), float(pr.q_bar[i])])
            assert np.sum((ours - x) ** 2) <= np.min(np.sum((pts3 - x) ** 2, 1)) + 1e-9


def test_default_rule_is_feasible_and_stable(feeder):
    r = ng.ieee1547_default(feeder)
    assert not any(ng.check_rule(r, feeder).values())
    assert float(ng.spectral_radius(r, feeder)) < 1.0


@pytest.mark.parametrize("model_kind", ["lin", "ac"])
def test_closed_loop_equals_direct_iteration(feeder, scenarios, model_kind):
    model = ng.LinDistFlow(feeder) if model_kind == "lin" else ng.ExactPowerFlow(feeder)
    rule = ng.ieee1547_default(feeder)
    p, q = scenarios.p[0], scenarios.q[0]
    sol = ng.closed_loop(model, feeder, rule, p, q)
    v = jnp.ones(feeder.n_bus)
    der = feeder.der_buses
    for _ in range(600):
        v = model(p, q.at[der].add(-rule(v[der])))
    assert float(jnp.max(jnp.abs(sol.v - v))) <= 1e-9
    assert np.allclose(np.asarray(sol.q_g), np.asarray(rule(sol.v[der])))


def _fd_check(
    loss,
    rule,
    fields=("v_ref", "delta", "sigma", "q_bar"),
    idx=(5, 25),
    h=1e-6,
    rtol=1e-6,
    floor=1e-4,
):
    """Gradient against central differences at DERs whose rule is active (not in its
    deadband: a DER there has zero gradient and would make the check vacuous)."""
    loss = jax.jit(loss)
    g = jax.grad(loss)(rule)
    largest = 0.0
    for field in fields:
        for i in idx:
            arr = getattr(rule, field)
            plus = eqx.tree_at(lambda r, f=field: getattr(r, f), rule, arr.at[i].add(h))
            minus = eqx.tree_at(lambda r, f=field: getattr(r, f), rule, arr.at[i].add(-h))
            fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
            got = float(getattr(g, field)[i])
            assert abs(got - fd) <= rtol * max(abs(fd), floor), (field, i, got, fd)
            largest = max(largest, abs(fd))
    assert largest > 10 * floor  # the derivatives checked are not all zero


def _off_default(feeder):
    rule = ng.ieee1547_default(feeder)
    return ng.VoltVarRule(rule.v_ref + 0.01, rule.delta + 0.005, rule.sigma, 0.8 * rule.q_bar)


def test_deq_gradient_matches_finite_differences(feeder, scenarios):
    model = ng.LinDistFlow(feeder)
    p, q = scenarios.p[:4], scenarios.q[:4]
    _fd_check(lambda r: ng.vvc_loss(model, feeder, r, p, q), _off_default(feeder))


def test_exact_ac_deq_gradient_matches_finite_differences(feeder, scenarios):
    """The gradient that trains the "Exact AC" rule: the joint power-flow / loop fixed point."""
    p, q = scenarios.p[:3], scenarios.q[:3]
    _fd_check(lambda r: ng.vvc_loss("ac", feeder, r, p, q), _off_default(feeder))


def test_mlp_deq_gradient_matches_finite_differences(feeder, scenarios):
    train = ng.make_dataset(feeder, 600, seed=2)
    nn = ng.fit_mlp(train, hidden=16, key=jax.random.PRNGKey(0), steps=300, progress=False)
    p, q = scenarios.p[:3], scenarios.q[:3]
    # The MLP is piecewise linear: a step of 1e-7 stays inside one linear region.
    _fd_check(lambda r: ng.vvc_loss(nn, feeder, r, p, q), _off_default(feeder), h=1e-7, rtol=1e-5)


def test_unrolled_gradient_approaches_deq(feeder, scenarios):
    model = ng.LinDistFlow(feeder)
    rule = ng.ieee1547_default(feeder)
    p, q = scenarios.p[:4], scenarios.q[:4]
    g = jax.grad(lambda r: ng.vvc_loss(model, feeder, r, p, q))(rule)
    gu = jax.grad(
        lambda r: ng.vvc_loss(model, feeder, r, p, q, gradient="unroll", unroll_steps=300)
    )(rule)
    a = jnp.concatenate(jax.tree.leaves(g))
    b = jnp.concatenate(jax.tree.leaves(gu))
    assert float(a @ b / (jnp.linalg.norm(a) * jnp.linalg.norm(b))) > 0.9999


def test_short_training_lowers_the_loss(feeder, scenarios):
    model = ng.LinDistFlow(feeder)
    rule, hist = ng.train_vvc(
        model, feeder, scenarios, epochs=5, batch_size=8, key=jax.random.PRNGKey(0), progress=False
    )
    init = ng.ieee1547_default(feeder)
    before = float(ng.vvc_loss(model, feeder, init, scenarios.p, scenarios.q))
    after = float(ng.vvc_loss(model, feeder, rule, scenarios.p, scenarios.q))
    assert after < before and len(hist["loss"]) == 5
    assert not any(ng.check_rule(rule, feeder).values())


def test_train_vvc_traces_its_step_once(feeder, scenarios):
    """A second call with the same shapes (another learning rate, key and epoch count)
    reuses the compiled step: nothing is traced or compiled again (it used to be, on every
    call: 4.6 s for three epochs on IEEE 33 that now take 0.05 s)."""
    model = ng.LinDistFlow(feeder)
    kw = dict(batch_size=8, progress=False)
    first, _ = ng.train_vvc(model, feeder, scenarios, epochs=1, key=jax.random.PRNGKey(0), **kw)
    with jax_compile_log() as messages:
        again, _ = ng.train_vvc(
            model, feeder, scenarios, epochs=2, learning_rate=3e-3, key=jax.random.PRNGKey(1), **kw
        )
    assert not [m for m in messages if "step" in m], messages
    # the learning rate is an argument of the compiled step, not a stale constant
    slow, _ = ng.train_vvc(
        model, feeder, scenarios, epochs=2, learning_rate=1e-9, key=jax.random.PRNGKey(1), **kw
    )
    init = jax.tree.leaves(ng.ieee1547_default(feeder))

    def moved(rule):
        return max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(rule), init))

    assert moved(again) > 1e3 * moved(slow) > 0


def test_default_rule_and_training_share_one_compiled_projection():
    """`ieee1547_default` projects strongly typed leaves, as every training step does, so
    the projection compiles once for both (weakly typed `jnp.full(d, 0.02)` leaves compiled
    it a second time for each feeder). Seven DERs: a size no other test projects."""
    feeder = ng.ieee33(der_buses=[3, 7, 11, 15, 19, 23, 27])
    init = ng.ieee1547_default(feeder)
    moved = jax.tree.map(lambda x: x * 0.999, init)  # strongly typed, as Adam's updates are
    with jax_compile_log() as messages:
        ng.project_rule(moved, feeder)
    assert not [m for m in messages if "project" in m], messages


def test_evaluate_vvc_reduce_keeps_the_table_and_only_what_it_returns(feeder, scenarios):
    """`reduce` bounds the memory of Table 3 (one row's voltages at a time): the table is
    the same to the bit, and each row keeps what `reduce` made of its voltages."""
    rules = {
        "default": ng.ieee1547_default(feeder),
        "steep": ng.project_rule(_rule(d=feeder.n_der, sigma=0.04), feeder),
    }
    rows = (scenarios.p[:6], scenarios.q[:6])
    table, volts = ng.evaluate_vvc(feeder, rules, rows, limits=True)
    seen = []

    def reduce(v):
        seen.append(v.shape)
        return v.max(axis=1)

    small, kept = ng.evaluate_vvc(feeder, rules, rows, limits=True, reduce=reduce)
    assert small == table
    assert list(kept) == list(volts) == ["default", "steep", "No correction"]
    assert seen == [(6, feeder.n_bus)] * 3
    for label, v in volts.items():
        np.testing.assert_array_equal(kept[label], v.max(axis=1))
    assert (
        table.column("mean |v-1| (%)")["No correction"] > table.column("mean |v-1| (%)")["default"]
    )
    # in windows of 4 (the last one padded), from a factored year: the same numbers
    year = ng.Profiles(
        None,
        None,
        jnp.arange(6),
        900,
        "2016-01-01T00:00:00",
        feeder.name,
        "",
        factors=ng.ProfileFactors(jnp.eye(6), *rows),
    )
    windowed, kept = ng.evaluate_vvc(feeder, rules, year, limits=True, window=4)
    for (label, a), (_, b) in zip(table.rows, windowed.rows, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14, err_msg=label)
    for label, v in volts.items():
        np.testing.assert_allclose(kept[label], v, rtol=0, atol=1e-13)
    for window in (0, True, 2.5):
        with pytest.raises(ValueError, match="window"):
            ng.evaluate_vvc(feeder, rules, rows, window=window)
    with pytest.raises(ValueError, match="reduce"):
        ng.evaluate_vvc(feeder, rules, rows, reduce="max")


def test_bad_inputs(feeder, scenarios):
    with pytest.raises(ValueError, match="DERs"):
        ng.closed_loop("ac", feeder, _rule(d=3), scenarios.p[0], scenarios.q[0])
    wild = _rule(d=feeder.n_der, q_bar=5.0)
    with pytest.raises(ValueError, match="project"):
        ng.evaluate_vvc(feeder, {"wild": wild}, scenarios)
    nan_p = scenarios.p.at[0, 0].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        ng.train_vvc(
            "ac", feeder, (nan_p, scenarios.q), epochs=1, key=jax.random.PRNGKey(0), progress=False
        )
    with pytest.raises(ValueError, match="NaN"):
        ng.evaluate_vvc(feeder, {}, (nan_p, scenarios.q))
    with pytest.raises(ValueError, match="`gradient`"):
        ng.train_vvc("ac", feeder, scenarios, gradient="rnn", key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="learning_rate"):
        ng.train_vvc("ac", feeder, scenarios, learning_rate=-1.0, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="'ac'"):
        ng.closed_loop("dc", feeder, ng.ieee1547_default(feeder), scenarios.p[0], scenarios.q[0])
    rule = ng.ieee1547_default(feeder)
    with pytest.raises(ValueError, match="shape"):
        ng.closed_loop("ac", feeder, rule, scenarios.p[0, :5], scenarios.q[0, :5])
    with pytest.raises(ValueError, match="DERs"):
        ng.project_rule(_rule(d=3), feeder)
    with pytest.raises(ValueError, match="eps"):
        ng.project_rule(rule, feeder, eps=1.0)
    with pytest.raises(ValueError, match="positive"):
        ng.train_vvc("ac", feeder, scenarios, epochs=0, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="DERs"):
        ng.train_vvc("ac", feeder, scenarios, init=_rule(d=3), epochs=1, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="scenarios"):
        ng.train_vvc("ac", feeder, (scenarios.p[0], scenarios.q[0]), key=jax.random.PRNGKey(0))


def test_ac_closed_loop_agrees_with_pandapower_der_controller(feeder, scenarios):
    import pandapower.networks as pn
    from helpers import quiet_pandapower_network

    net = quiet_pandapower_network(pn.case33bw)
    base = ng.ieee1547_default(feeder)
    other = ng.project_rule(
        ng.VoltVarRule(base.v_ref + 0.03, base.delta - 0.01, base.sigma + 0.02, base.q_bar),
        feeder,
    )
    for rule, k in ((base, 0), (other, 1)):
        v = ng.closed_loop("ac", feeder, rule, scenarios.p[k], scenarios.q[k]).v
        ref = ng.pandapower_loop(
            net, feeder, rule, np.asarray(scenarios.p[k]), np.asarray(scenarios.q[k])
        ).v
        assert np.max(np.abs(ref - np.asarray(v))) <= 1e-6


def _jumping_model(feeder):
    """A discontinuous 'surrogate': v = 1.1 where the DER buses' net q is negative, else 0.9.

    With the default rule and 0 < |q| < q_bar at the DER buses the loop has no equilibrium:
    v = 1.1 makes the DERs absorb (net q > 0, so v = 0.9), v = 0.9 makes them inject.
    """
    der = feeder.der_buses

    def model(p, q):
        return 1.0 - 0.1 * jnp.sign(jnp.sum(q[..., der], axis=-1, keepdims=True)) + 0.0 * p

    return model


def test_closed_loop_without_equilibrium_is_flagged(feeder, scenarios):
    rule = ng.ieee1547_default(feeder)
    model = _jumping_model(feeder)
    q = jnp.full((2, feeder.n_bus), 1e-3)
    p = jnp.zeros((2, feeder.n_bus))
    sol = ng.closed_loop(model, feeder, rule, p, q, throw=False)
    assert not bool(jnp.any(sol.converged))
    with pytest.raises(eqx.EquinoxRuntimeError):
        jax.block_until_ready(ng.closed_loop(model, feeder, rule, p, q).v)
    # beside a good scenario, inside one batch: the good one is solved, the bad one flagged
    mixed = ng.closed_loop(model, feeder, rule, p, q.at[0].set(0.0), throw=False)
    assert np.asarray(mixed.converged).tolist() == [True, False]
    # the exact loop at a load far beyond voltage collapse is flagged too, never a number
    over = ng.closed_loop("ac", feeder, rule, 8 * scenarios.p[:2], 8 * scenarios.q[:2], throw=False)
    assert not bool(jnp.any(over.converged))
    table_input = (
        jnp.concatenate([scenarios.p[:1], 8 * scenarios.p[:1]]),
        jnp.concatenate([scenarios.q[:1], 8 * scenarios.q[:1]]),
    )
    with pytest.raises(ng.SolveError, match="scenario 1 did not converge"):
        ng.evaluate_vvc(feeder, {"default": rule}, table_input)


def test_projection_equals_a_qp_and_satisfies_the_variational_inequality(feeder):
    """Against cvxpy + Clarabel on random points, to 1e-8, per DER; output feasible."""
    import cvxpy as cp

    rng = np.random.default_rng(5)
    d = feeder.n_der
    c = np.asarray(0.9 / stability_row_sums(feeder))
    q_hat = np.asarray(feeder.q_hat)
    for trial in range(4):
        x = np.stack(
            [rng.normal(0.015, 0.04, d), rng.normal(0.08, 0.1, d), rng.normal(0.3, 0.5, d)]
        )
        v_ref = rng.normal(1.0, 0.06, d)
        rule = ng.VoltVarRule(jnp.asarray(v_ref), *(jnp.asarray(a) for a in x))
        pr = ng.project_rule(rule, feeder)
        ours = np.stack([np.asarray(pr.delta), np.asarray(pr.sigma), np.asarray(pr.q_bar)])
        assert not any(ng.check_rule(pr, feeder, tol=1e-12).values())
        np.testing.assert_allclose(np.asarray(pr.v_ref), np.clip(v_ref, 0.95, 1.05))
        y = cp.Variable((3, d))
        cons = [
            y[0] >= 0,
            y[0] <= 0.03,
            y[1] >= y[0] + 0.02,
            y[1] <= 0.18,
            y[2] >= 0,
            y[2] <= q_hat,
            y[2] <= cp.multiply(c, y[1] - y[0]),
        ]
        cp.Problem(cp.Minimize(cp.sum_squares(y - x)), cons).solve(
            solver="CLARABEL", tol_gap_abs=1e-14, tol_gap_rel=1e-14, tol_feas=1e-14
        )
        assert np.max(np.abs(ours - y.value)) <= 1e-8, trial
        # (x - P x) . (z - P x) <= 0 for feasible z: the polytope's vertices per DER
        for z in ([0.0, 0.02, 0.0], [0.0, 0.18, 0.0], [0.03, 0.05, 0.0], [0.03, 0.18, 0.0]):
            z = np.asarray(z)[:, None] + 0 * ours
            assert np.all(np.sum((x - ours) * (z - ours), axis=0) <= 1e-12)
        top = np.stack([np.zeros(d), np.full(d, 0.18), np.minimum(q_hat, c * 0.18)])
        assert np.all(np.sum((x - ours) * (top - ours), axis=0) <= 1e-12)


def test_deq_gradient_memory_does_not_grow_with_the_solver_iterations(feeder, scenarios):
    """The DEQ gradient's compiled memory is the same for 10 or 1000 forward steps; the
    unrolled loop's grows with T."""
    model = ng.LinDistFlow(feeder)
    rule = ng.ieee1547_default(feeder)
    p, q = scenarios.p[:8], scenarios.q[:8]

    def temp_bytes(method, steps):
        solver = ng.Anderson(history=3, max_steps=steps, rtol=1e-10, atol=1e-12)
        f = jax.jit(
            jax.grad(
                lambda r: ng.vvc_loss(
                    model, feeder, r, p, q, gradient=method, unroll_steps=steps, solver=solver
                )
            )
        )
        return f.lower(rule).compile().memory_analysis().temp_size_in_bytes

    deq = [temp_bytes("deq", s) for s in (10, 1000)]
    unroll = [temp_bytes("unroll", s) for s in (10, 100)]
    assert deq[0] == deq[1]
    assert unroll[1] > 5 * unroll[0] and unroll[1] > deq[1]


def test_default_chunk_size_and_chunk_independence():
    """Small feeders keep one wide chunk; a grid of thousands of buses gets a few scenarios
    per chunk (cache-sized); the equilibria do not depend on the chunk beyond round-off."""
    from neogrid_jax import internal
    from neogrid_jax._sharding import default_chunk

    assert default_chunk(None, 32, 256) == 256 and default_chunk(None, 5478, 256) == 8
    assert default_chunk(None, 10452, 256) == 4 and default_chunk(7, 5478, 256) == 7
    assert default_chunk(None, 10452, 256, ng.default_mesh()) == 4  # one CPU device here
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="chunk_size"):
            default_chunk(bad, 32, 256)
    feeder = ng.ieee33()
    p, q = internal.sample_loads(feeder, 10, seed=3)
    rule = ng.ieee1547_default(feeder)
    wide = ng.closed_loop("ac", feeder, rule, p, q)
    narrow = ng.closed_loop("ac", feeder, rule, p, q, chunk_size=3)
    assert np.max(np.abs(np.asarray(wide.v) - np.asarray(narrow.v))) <= 1e-14
    assert np.array_equal(np.asarray(wide.steps), np.asarray(narrow.steps))
    # A chunk is one batched solve (rows); each scenario alone is the unbatched solve.
    for i in (0, 7):
        alone = ng.closed_loop("ac", feeder, rule, p[i], q[i])
        assert np.max(np.abs(np.asarray(alone.v) - np.asarray(narrow.v[i]))) <= 1e-14
        assert int(alone.steps) == int(narrow.steps[i])


def test_deviation_stats_values_and_one_temporary():
    """Table 3's statistics against hand counts, and their memory: one temporary the size
    of `v` (a row's voltages are 383 MB on 1-MVLV-rural; `np.abs(v - 1.0)` held two)."""
    import tracemalloc

    v = np.ones((400, 250))
    v[:100], v[100:150] = 1.02, 0.94  # 100 rows 2 % high, 50 rows 6 % low
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        s = ng.deviation_stats(v, thresholds=(0.01, 0.03, 0.05))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # mean |v-1| = (100 * 0.02 + 50 * 0.06) / 400; 150, 50 and 50 of 400 rows above
    assert s["mean_deviation_pct"] == pytest.approx(100 * (2.0 + 3.0) / 400, rel=1e-12)
    assert s["pct_above_1"] == pytest.approx(37.5) and s["pct_above_3"] == pytest.approx(12.5)
    assert s["pct_above_5"] == pytest.approx(12.5)
    assert peak < 1.5 * v.nbytes, peak / v.nbytes
    v[3, 7] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ng.deviation_stats(v)


def test_closed_loop_in_float32_says_so_up_front():
    """Without x64 the default solver's rtol (1e-10) is below float32's resolution: a
    ValueError naming `solver.rtol` and x64, not a run into `max_steps` with a "may not
    be a contraction" hint (run in a fresh process: this one has x64 on)."""
    import subprocess
    import sys

    code = (
        "import warnings; warnings.simplefilter('ignore')\n"
        "import neogrid_jax as ng\n"
        "f = ng.ieee33(); r = ng.ieee1547_default(f)\n"
        "try:\n"
        "    ng.closed_loop('ac', f, r, f.p_nom, f.q_nom)\n"
        "except ValueError as e:\n"
        "    print('REFUSED', e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert "REFUSED `solver.rtol`=1e-10 cannot be met in float32" in out.stdout, out.stderr[-2000:]
    assert "jax_enable_x64" in out.stdout


def test_scenarios_is_the_one_form(feeder, scenarios):
    """Every form the VVC functions take becomes one `Scenarios` with the same loads, and
    `evaluate_vvc` gives the same table from each (fails where a form is read otherwise)."""
    p, q = scenarios.p[:3], scenarios.q[:3]
    forms = [scenarios, (scenarios.p, scenarios.q), ng.Scenarios(scenarios.p, scenarios.q)]
    for form in forms:
        s = ng.Scenarios.of(form)
        np.testing.assert_array_equal(np.asarray(s.p), np.asarray(scenarios.p))
        assert s.load_scale is None
    scale = jnp.ones((3, 2))
    assert ng.Scenarios.of((p, q, scale)).load_scale is scale
    rules = {"default": ng.ieee1547_default(feeder)}
    tables = [
        ng.evaluate_vvc(feeder, rules, form)[0].as_dict() for form in ((p, q), ng.Scenarios(p, q))
    ]
    assert tables[0] == tables[1]
    with pytest.raises(ValueError, match="`scenarios` must be"):
        ng.Scenarios.of((p, q, scale, scale))
