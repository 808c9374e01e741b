"""Every name renamed by the one-vocabulary change still works for one release: it warns
(`DeprecationWarning` naming the new name) and gives the new name's answer. Giving both
names is an error. See CHANGELOG.md."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import neogrid_jax as ng
from neogrid_jax import internal


def _warns(new: str):
    return pytest.warns(DeprecationWarning, match=re.escape(f"use `{new}"))


@pytest.fixture(scope="module")
def feeder():
    return ng.ieee33(der_buses="paper8")


@pytest.fixture(scope="module")
def scenario(feeder):
    p, q = internal.sample_loads(feeder, 2, seed=0)
    return np.asarray(p), np.asarray(q)


def test_power_flow_method_sweep_is_tree(feeder, scenario):
    p, q = scenario
    with _warns('method="tree"'):
        old = ng.power_flow(feeder, p, q, method="sweep")
    new = ng.power_flow(feeder, p, q, method="tree")
    np.testing.assert_array_equal(np.asarray(old.v), np.asarray(new.v))
    with _warns("exact_power_flow"):
        v, ok = ng.exact_voltages(feeder, p, q)
    np.testing.assert_allclose(np.asarray(v), np.asarray(new.v), rtol=0, atol=1e-11)
    assert bool(np.all(ok))


def test_tolerance_and_slack_names(feeder, scenario):
    """`tol` and then `slack` were the tolerance's names; `atol` is (slack is the bus)."""
    p, q = scenario
    rule = ng.ieee1547_default(feeder)
    new = ng.check_rule(rule, feeder, atol=1e-9)
    for old_name in ("tol", "slack"):
        with _warns("check_rule(atol=...)"):
            assert ng.check_rule(rule, feeder, **{old_name: 1e-9}) == new
        with _warns("active_constraints(atol=...)"):
            old = ng.active_constraints(rule, feeder, **{old_name: 1e-6})
        assert old == ng.active_constraints(rule, feeder, atol=1e-6)
    with pytest.raises(ValueError, match="not both"):
        ng.check_rule(rule, feeder, tol=1e-9, slack=1e-3)
    with pytest.raises(ValueError, match="not both"):
        ng.check_rule(rule, feeder, atol=1e-3, slack=1e-6)
    sol = ng.solve_vvo(ng.LinDistFlow(feeder), feeder, p[0], q[0])
    for old_name in ("tol", "slack"):
        with _warns("verify_vvo(atol=...)"):
            ng.verify_vvo(ng.LinDistFlow(feeder), feeder, p[0], q[0], sol, **{old_name: 1e-6})
    with _warns("ExactVVO(radius_tol=...)"):
        old = ng.ExactVVO(feeder, tol=1e-9)
    assert old.radius_tol == ng.ExactVVO(feeder, radius_tol=1e-9).radius_tol


def test_solver_is_cvxpy_solver(feeder, scenario):
    p, q = scenario
    model = ng.LinDistFlow(feeder)
    new = ng.solve_vvo(model, feeder, p[0], q[0], cvxpy_solver="HIGHS")
    with _warns("solve_vvo(cvxpy_solver=...)"):
        old = ng.solve_vvo(model, feeder, p[0], q[0], solver="HIGHS")
    np.testing.assert_allclose(old.q_g, new.q_g, atol=1e-9)
    with _warns("solve(cvxpy_solver=...)"):
        ng.vvo_problem(model, feeder).solve(p[0], q[0], solver="HIGHS")
    with _warns("vvo_problem(model, feeder)"):  # the old factory, and still the same problem
        old_problem = ng.VVOProblem(model, feeder)
    assert type(old_problem) is ng.LinearVVO
    np.testing.assert_allclose(old_problem.solve(p[0], q[0]).q_g, new.q_g, atol=1e-9)
    with _warns("solve_vvo_batch(cvxpy_solver=...)"):
        ng.solve_vvo_batch(model, feeder, p, q, solver="HIGHS", workers=1)
    with pytest.raises(ValueError, match="not both"):
        ng.solve_vvo(model, feeder, p[0], q[0], solver="HIGHS", cvxpy_solver="SCIP")


def test_closed_loop_and_training_names(feeder):
    data = ng.make_dataset(feeder, 200, seed=0)
    with _warns("fit_mlp(callback=...)"):
        model, history = ng.fit_mlp(
            data, hidden=4, key=jax.random.PRNGKey(0), steps=20, progress=False, return_history=True
        )
    seen = []
    again = ng.fit_mlp(
        data,
        hidden=4,
        key=jax.random.PRNGKey(0),
        steps=20,
        progress=False,
        callback=lambda step, loss: seen.append((step, loss)),
    )
    assert [loss for _, loss in seen] == list(history)
    assert jax.tree.all(jax.tree.map(jnp.array_equal, model, again))


def test_pandapower_closed_loop_is_pandapower_loop(feeder):
    import pandapower.networks as pn
    from helpers import quiet_pandapower_network

    net = quiet_pandapower_network(pn.case33bw)
    rule = ng.ieee1547_default(feeder)
    p, q = np.asarray(feeder.p_nom), np.asarray(feeder.q_nom)
    with _warns("pandapower_loop"):
        old = ng.pandapower_closed_loop(net, feeder, rule, p, q)
    new = ng.pandapower_loop(net, feeder, rule, p, q)
    np.testing.assert_array_equal(old, np.asarray(new.v))
    assert isinstance(new, ng.ClosedLoopSolution) and bool(new.converged)


def test_multiphase_names(ieee13):
    feeder = ieee13
    p = jnp.zeros((1, feeder.n_bus))
    sol = ng.power_flow_3ph(feeder, net_p=p, net_q=p)
    with _warns("MultiphaseSolution.v_node"):
        np.testing.assert_array_equal(np.asarray(sol.v_pu), np.asarray(sol.v_node))
    with _warns("MultiphaseSolution.v"):
        np.testing.assert_array_equal(np.asarray(sol.v_port), np.asarray(sol.v))
    with _warns("ExactPowerFlow"):
        old = ng.ExactMultiphase(feeder)
    np.testing.assert_array_equal(
        np.asarray(old(p, p)), np.asarray(ng.ExactPowerFlow(feeder)(p, p))
    )
    path = ng.circuit_path("ieee13")
    with _warns("var_ratio"):
        a = ng.from_opendss(path, q_ratio=0.3)
    b = ng.from_opendss(path, var_ratio=0.3)
    np.testing.assert_array_equal(np.asarray(a.q_hat), np.asarray(b.q_hat))
    with _warns("tol"):
        ng.opendss_voltages(path, tolerance=1e-10)


def test_files_stamped_by_0_1_0_still_load(feeder, tmp_path):
    # 0.1.0 hashed a radial feeder's defining arrays only; its stamp on IEEE 33 (32 DERs),
    # computed by 0.1.0 itself, is pinned here.
    full = ng.ieee33()
    assert full.former_fingerprints() == ("1f39d350cda0061f",)
    assert full.fingerprint() != "1f39d350cda0061f" and full.made_for("1f39d350cda0061f")
    assert not feeder.made_for("1f39d350cda0061f")  # another feeder's stamp
    data = ng.make_dataset(full, 80, seed=0)
    old = type(data)(
        data.p, data.q, data.v, data.feeder_name, "1f39d350cda0061f", data.seed, data.recipe
    )
    old.save(tmp_path / "old.npz")
    again = ng.load_dataset(tmp_path / "old.npz", full)
    assert again.feeder_hash == full.fingerprint()  # restamped with today's fingerprint
    with pytest.raises(ValueError, match="was made for feeder"):
        ng.load_dataset(tmp_path / "old.npz", feeder)
    model = ng.fit_least_squares(old)
    ng.save_model(tmp_path / "ls.npz", model)
    assert ng.load_model(tmp_path / "ls.npz", full).feeder_hash == full.fingerprint()


def test_one_meaning_per_word(feeder, scenario):
    """The renames of issue 48: each old name still works, with a warning, and gives what
    the new one gives (`var_ratio` of the load-scaled limits, `method` of the gradient and
    of the exact VVO's linearisation, `throw` of the reference's agreement)."""
    with _warns("cigre_lv(var_per_load=...)"):
        old = ng.cigre_lv(var_ratio=2.0)
    np.testing.assert_array_equal(old.q_hat, ng.cigre_lv(var_per_load=2.0).q_hat)
    with _warns("cigre_mv(var_per_load=...)"):
        ng.cigre_mv(var_ratio=2.0)
    p, q = scenario
    rule, model = ng.ieee1547_default(feeder), ng.LinDistFlow(feeder)
    new = ng.vvc_loss(model, feeder, rule, p, q, gradient="unroll", unroll_steps=5)
    with _warns("vvc_loss(gradient=...)"):
        assert ng.vvc_loss(model, feeder, rule, p, q, method="unroll", unroll_steps=5) == new
    with _warns("train_vvc(gradient=...)"), pytest.raises(ValueError, match="`gradient`"):
        ng.train_vvc(model, feeder, (p, q), method="rnn", key=jax.random.PRNGKey(0))
    with _warns("ExactVVO(linearisation=...)"):
        exact = ng.ExactVVO(feeder, method="dense", max_steps=1)
    with _warns("ExactVVO.solve(require_agreement=...)"):
        kept = exact.solve(p[0], q[0], throw=False)
    assert kept.status == "not_reproducible"
    with pytest.raises(ValueError, match="not both"):
        ng.solve_vvo_batch("ac", feeder, p[:1], q[:1], throw=False, require_agreement=False)


def test_grid_source_was_scenarios(tmp_path):
    with _warns("grid_by_name(source=...)"):
        old = ng.grid_by_name("ieee13", scenarios="random")
    assert old.recipe == ng.grid_by_name("ieee13", source="random").recipe == "multiphase"
