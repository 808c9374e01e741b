"""Unbalanced multiphase feeders from OpenDSS: the exact power flow against OpenDSS itself."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference

import neogrid_jax as ng

FEEDERS = Path(__file__).resolve().parents[2] / "shared" / "feeders" / "opendss"
IEEE13 = FEEDERS / "13Bus" / "IEEE13Nodeckt.dss"
IEEE123 = FEEDERS / "123Bus" / "IEEE123Master.dss"
pytestmark = pytest.mark.skipif(not IEEE13.exists(), reason="../shared/feeders/opendss is absent")


@pytest.fixture(scope="module")
def ieee13():
    return ng.from_opendss(IEEE13)


def _opendss(path, feeder, scale=None, der=None, p=None, q=None):
    names, v = ng.opendss_voltages(path, taps=feeder.taps, load_scale=scale, der=der, der_p=p,
                                   der_q=q)  # fmt: skip
    pos = {n: i for i, n in enumerate(names)}
    return v[[pos[n] for n in feeder.node_names]]


def _scenario(feeder, rng, n_der=5):
    scale = rng.uniform(0.5, 1.5, feeder.n_load)
    k = np.sort(rng.choice(feeder.n_der, n_der, replace=False))
    p, q = np.zeros(feeder.n_der), np.zeros(feeder.n_der)
    p[k], q[k] = rng.uniform(0.0, 0.05, n_der), rng.uniform(-0.02, 0.02, n_der)
    return scale, k, p, q


@pytest.mark.parametrize("path", [IEEE13, IEEE123], ids=["ieee13", "ieee123"])
def test_agrees_with_opendss(path):
    feeder = ng.from_opendss(path)
    ref = _opendss(path, feeder)
    for method in ("dense", "tree"):  # the tree: IEEE 123's ungrounded bus 610 merged
        sol = ng.power_flow_3ph(feeder, method=method)
        assert bool(sol.converged), method
        assert np.max(np.abs(np.asarray(sol.v) - ref) / np.abs(ref)) <= 1e-8, method
    rng = np.random.default_rng(1)
    scenarios = [_scenario(feeder, rng) for _ in range(3)]
    batch = ng.power_flow_3ph(feeder, np.stack([s[0] for s in scenarios]),
                              np.stack([s[2] for s in scenarios]),
                              np.stack([s[3] for s in scenarios]))  # fmt: skip
    assert bool(jnp.all(batch.converged))
    for row, (scale, k, p, q) in enumerate(scenarios):
        ref = _opendss(path, feeder, scale, [feeder.der_names[i] for i in k], p[k], q[k])
        assert np.max(np.abs(np.asarray(batch.v[row]) - ref) / np.abs(ref)) <= 1e-8


def test_feeder_data(ieee13):
    assert ieee13.n_node == 41 and ieee13.n_load == 15
    assert dict(ieee13.taps) == {"reg1": pytest.approx(1.05625), "reg2": pytest.approx(1.0375),
                                 "reg3": pytest.approx(1.05625)}  # fmt: skip
    # delta loads draw between two nodes, wye loads from a node to ground
    assert np.sum(np.asarray(ieee13.load_b) >= 0) == 5 and np.all(np.asarray(ieee13.load_a) >= 0)
    assert set(np.asarray(ieee13.load_model).tolist()) == {1, 2, 5}
    np.testing.assert_allclose(np.asarray(ieee13.q_min), -np.asarray(ieee13.q_hat))
    # given taps are used as given
    other = ng.from_opendss(IEEE13, taps={"reg1": 1.0, "reg2": 1.0, "reg3": 1.0})
    assert dict(other.taps) == {"reg1": 1.0, "reg2": 1.0, "reg3": 1.0}
    v_nom = ng.power_flow_3ph(ieee13).v_pu
    v_one = ng.power_flow_3ph(other).v_pu
    assert float(jnp.max(v_nom - v_one)) > 0.03  # the regulators raise the voltages


@pytest.mark.parametrize(
    "path, meter", [(IEEE13, "Transformer.Sub"), (IEEE123, "Line.sw1")], ids=["ieee13", "ieee123"]
)
def test_distances_match_opendss_energy_meter(path, meter, monkeypatch):
    # The circuits define no energy meter, so OpenDSS leaves Bus.Distance at zero; the
    # importer walks the lines itself. Against OpenDSS with a meter at the source:
    import dss

    feeder = ng.from_opendss(path)
    monkeypatch.chdir(Path.cwd())  # OpenDSS's compile moves the working directory
    engine = dss.DSS
    engine.Text.Command = f'compile "{path}"'
    engine.Text.Command = f"new energymeter.m element={meter} terminal=1"
    c = engine.ActiveCircuit
    c.Solution.Solve()
    ref = []
    for node in feeder.node_names:
        c.SetActiveBus(node.split(".")[0])
        ref.append(c.ActiveBus.Distance)
    assert max(ref) > 1.0  # km
    np.testing.assert_allclose(np.asarray(feeder.distance), ref, atol=1e-12)


def test_gradients_match_finite_differences(ieee13):
    w = jnp.linspace(0.5, 1.5, ieee13.n_node)
    scale0 = jnp.full(ieee13.n_load, 1.1)
    q0 = jnp.zeros(ieee13.n_der).at[3].set(0.05)

    @jax.jit
    def loss(scale, q):
        return jnp.sum(w * ng.power_flow_3ph(ieee13, scale, None, q).v_pu ** 2)

    gs, gq = jax.grad(loss, argnums=(0, 1))(scale0, q0)
    for i in (0, 4, 11):
        fd = central_difference(lambda s: loss(s, q0), scale0, i, h=1e-5)
        assert abs(float(gs[i]) - fd) <= 1e-6 * max(abs(fd), 1e-3), (i, float(gs[i]), fd)
    for i in (0, 3, 9):
        fd = central_difference(lambda q: loss(scale0, q), q0, i, h=1e-6)
        assert abs(float(gq[i]) - fd) <= 1e-6 * max(abs(fd), 1e-3), (i, float(gq[i]), fd)


def test_non_converging_scenario_is_flagged(ieee13):
    sol = ng.power_flow_3ph(ieee13, jnp.stack([jnp.ones(15), jnp.full(15, 60.0)]))
    assert np.asarray(sol.converged).tolist() == [True, False]
    assert bool(jnp.all(jnp.isnan(sol.v_pu[1]))) and bool(jnp.all(jnp.isfinite(sol.v_pu[0])))


def test_replicated_copies_see_the_original_voltages(ieee13):
    big = ng.replicate(ieee13, 4)
    assert big.n_node == 3 + 4 * (ieee13.n_node - 3) and big.n_load == 4 * ieee13.n_load
    a, b = ng.power_flow_3ph(ieee13), ng.power_flow_3ph(big)
    rest = np.setdiff1d(np.arange(ieee13.n_node), np.asarray(ieee13.source_nodes))
    for k in range(4):
        part = np.asarray(b.v_pu)[3 + k * rest.size : 3 + (k + 1) * rest.size]
        assert np.max(np.abs(part - np.asarray(a.v_pu)[rest])) <= 1e-8


def test_bad_inputs(ieee13, tmp_path):
    with pytest.raises(ValueError, match="No OpenDSS circuit"):
        ng.from_opendss(tmp_path / "missing.dss")
    storage = tmp_path / "storage.dss"
    storage.write_text(f'redirect "{IEEE13}"\nnew storage.s1 bus1=675 kv=4.16 kwrated=100\n')
    with pytest.raises(ValueError, match="Unsupported OpenDSS elements"):
        ng.from_opendss(storage)
    zipv = tmp_path / "zipv.dss"
    zipv.write_text(f'redirect "{IEEE13}"\nedit load.671 model=3\n')
    with pytest.raises(ValueError, match="load model 3"):
        ng.from_opendss(zipv)
    with pytest.raises(ValueError, match="unknown nodes"):
        ng.from_opendss(IEEE13, der=["675.1", "999.1"])
    with pytest.raises(ValueError, match="taps"):
        ng.from_opendss(IEEE13, taps="newton")
    with pytest.raises(ValueError, match="load_scale"):
        ng.power_flow_3ph(ieee13, jnp.ones(3))
    with pytest.raises(ValueError, match="der_q"):
        ng.power_flow_3ph(ieee13, None, None, jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="MultiphaseFeeder"):
        ng.power_flow_3ph(ng.ieee33())
    with pytest.raises(ValueError, match="copies"):
        ng.replicate(ieee13, 0)
    with jax.enable_x64(False), pytest.raises(ValueError, match="jax_enable_x64"):
        ng.power_flow_3ph(ieee13)


def test_tree_and_dense_agree_and_line_to_line_ders_match_opendss(ieee13, tmp_path):
    # The block tree (switch-joined and ungrounded buses merged) against the dense Z-bus.
    rng = np.random.default_rng(3)
    scale, _, p, q = _scenario(ieee13, rng)
    dense = ng.power_flow_3ph(ieee13, scale, p, q, method="dense")
    tree = ng.power_flow_3ph(ieee13, scale, p, q, method="tree")
    assert bool(dense.converged) and bool(tree.converged)
    assert np.max(np.abs(np.asarray(tree.v - dense.v)) / np.abs(np.asarray(dense.v))) <= 1e-8
    # Line-to-line inverters, against OpenDSS with the same injections.
    sites = ["671.1.2", "675.2.3", "692.3"]
    feeder = ng.from_opendss(IEEE13, der=sites, q_hat=0.1)
    assert np.asarray(feeder.der_b).tolist()[2] == -1 and feeder.der_names == tuple(sites)
    p, q = np.array([0.08, 0.05, 0.03]), np.array([0.02, -0.03, 0.01])
    for method in ("dense", "tree"):
        sol = ng.power_flow_3ph(feeder, None, p, q, method=method)
        ref = _opendss(IEEE13, feeder, None, sites, p, q)
        assert np.max(np.abs(np.asarray(sol.v) - ref) / np.abs(ref)) <= 1e-8, method
    with pytest.raises(ValueError, match="node-to-ground DERs"):
        ng.multiphase_dataset(feeder, 4)


@pytest.mark.parametrize("edit", ["vminpu=1.02", "vmaxpu=0.97", "model=4 cvrwatts=0.8 cvrvars=3",
                                  "model=5 vminpu=1.0 vlowpu=0.9"])  # fmt: skip
def test_load_laws_in_every_voltage_region_match_opendss(tmp_path, edit):
    # Push every load into the interpolated low-voltage region, the high-voltage impedance,
    # the CVR law, or constant |I| below vmin: OpenDSS's own answer is the reference.
    path = tmp_path / "edited.dss"
    path.write_text(f'redirect "{IEEE13}"\nbatchedit load..* {edit}\n')
    feeder = ng.from_opendss(path)
    sol = ng.power_flow_3ph(feeder)
    ref = _opendss(path, feeder)
    assert bool(sol.converged)
    assert np.max(np.abs(np.asarray(sol.v) - ref) / np.abs(ref)) <= 1e-8


def test_relative_paths_survive_opendss_changing_directory(monkeypatch):
    monkeypatch.chdir(FEEDERS)
    a = ng.from_opendss("13Bus/IEEE13Nodeckt.dss")
    b = ng.from_opendss("13Bus/IEEE13Nodeckt.dss")  # OpenDSS's compile moves the cwd
    assert Path.cwd() == FEEDERS and a.fingerprint() == b.fingerprint()


def test_linear_model_is_the_derivative_at_no_load(ieee13):
    # With the feeder's own loads off, the linearisation point is the no-load voltage, so
    # R and X are exactly the derivatives of |v| in the per-node net loads there.
    import dataclasses

    empty = dataclasses.replace(ieee13, load_s=jnp.zeros_like(ieee13.load_s))
    v0, r, x = ng.linear_model_3ph(empty)
    zero = jnp.zeros(ieee13.n_node)
    np.testing.assert_allclose(v0, ng.power_flow_3ph(empty, net_p=zero, net_q=zero).v_pu,
                               atol=1e-10)  # fmt: skip
    for i in (5, 20, 33):
        for mat, which in ((r, 0), (x, 1)):

            def volts(t, i=i, which=which):
                pq = [zero, zero]
                pq[which] = zero.at[i].set(t)
                return ng.power_flow_3ph(empty, net_p=pq[0], net_q=pq[1]).v_pu

            fd = (volts(1e-4) - volts(-1e-4)) / 2e-4
            np.testing.assert_allclose(-np.asarray(mat[:, i]), np.asarray(fd), atol=1e-6)


def test_closed_loop_on_the_unbalanced_power_flow_is_an_equilibrium(ieee13):
    # The fused loop (one Z-bus step per loop step) against an independent check: the
    # exact power flow at the rule's own injections reproduces the equilibrium voltages.
    data = ng.multiphase_dataset(ieee13, 3, seed=2)
    rule = ng.ieee1547_default(ieee13)
    sol = ng.closed_loop("ac", ieee13, rule, data.p, data.q)
    assert bool(jnp.all(sol.result == ng.RESULTS.successful))
    der = np.asarray(ieee13.der_nodes)
    q_net = np.asarray(data.q).copy()
    q_net[:, der] -= np.asarray(rule(sol.v[:, der]))
    check = ng.power_flow_3ph(ieee13, net_p=data.p, net_q=q_net)
    np.testing.assert_allclose(np.asarray(check.v_pu), np.asarray(sol.v), atol=1e-9)
    assert float(jnp.max(jnp.abs(sol.q_g))) > 1e-4  # the rule acts


def test_pvsystems_and_generators_become_der_sites(ieee13, tmp_path):
    path = tmp_path / "pv.dss"
    path.write_text(
        f'redirect "{IEEE13}"\n'
        "new pvsystem.pv1 phases=1 bus1=675.1 kv=2.4 kva=100 pmpp=80 irradiance=1\n"
        "new generator.g1 phases=3 bus1=680 kv=4.16 kw=300 kva=350\n"
        "new generator.g2 phases=1 bus1=671.1.2 conn=delta kv=4.16 kw=50 kva=60\n"
    )
    feeder = ng.from_opendss(path, taps=dict(ieee13.taps))
    assert feeder.der_names == ("675.1", "680.1", "680.2", "680.3", "671.1.2")
    np.testing.assert_allclose(
        np.asarray(feeder.q_hat), 0.44 * np.array([100, *[350 / 3] * 3, 60]) / 1e3
    )
    # They leave the network (their output is der_p, der_q): the same voltages at zero.
    np.testing.assert_allclose(np.asarray(ng.power_flow_3ph(feeder).v),
                               np.asarray(ng.power_flow_3ph(ieee13).v), rtol=1e-12)  # fmt: skip
    p, q = np.array([0.08, 0.1, 0.1, 0.1, 0.05]), np.array([0.0, 0.02, -0.01, 0.0, 0.01])
    sol = ng.power_flow_3ph(feeder, None, p, q)
    ref = _opendss(path, feeder, None, list(feeder.der_names), p, q)
    assert np.max(np.abs(np.asarray(sol.v) - ref) / np.abs(ref)) <= 1e-8


def test_vvo_on_a_multiphase_feeder_in_worker_processes(ieee13):
    # The linear model's VVO is an LP, a surrogate's a MILP; both verified against the
    # model, and worker processes rebuild the multiphase feeder.
    data = ng.multiphase_dataset(ieee13, 2, seed=5)
    linear = ng.MultiphaseLinear(ieee13)
    serial = ng.solve_vvo_batch(linear, ieee13, data.p, data.q, workers=1)
    parallel = ng.solve_vvo_batch(linear, ieee13, data.p, data.q, workers=2)
    for a, b in zip(serial, parallel):
        assert a.status == b.status == "optimal"
        np.testing.assert_allclose(np.asarray(a.q_g), np.asarray(b.q_g), atol=1e-9)
        assert np.all(np.asarray(a.q_g) <= np.asarray(ieee13.q_max) + 1e-9)
        assert np.all(np.asarray(a.q_g) >= np.asarray(ieee13.q_min) - 1e-9)
