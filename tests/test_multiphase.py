"""Unbalanced multiphase feeders from OpenDSS: the exact power flow against OpenDSS itself.

Every feeder is the one shipped with the package (`ng.ieee13()` ... `ng.ieee123()`), so
nothing here depends on files beside the checkout.
"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, opendss_ports

import neogrid_jax as ng

IEEE13 = ng.circuit_path("ieee13")
IEEE37 = ng.circuit_path("ieee37")
IEEE123 = ng.circuit_path("ieee123")


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b) / np.abs(b)))


def _scenario(feeder, rng, n_der=5):
    scale = rng.uniform(0.5, 1.5, feeder.n_load)
    k = np.sort(rng.choice(feeder.n_der, n_der, replace=False))
    p, q = np.zeros(feeder.n_der), np.zeros(feeder.n_der)
    p[k], q[k] = rng.uniform(0.0, 0.05, n_der), rng.uniform(-0.02, 0.02, n_der)
    return scale, k, p, q


def _ports(feeder, v):
    """Complex port voltages (node to ground, or between two phases) from node voltages."""
    a, b = np.asarray(feeder.port_a), np.asarray(feeder.port_b)
    v = np.asarray(v)
    return v[..., a] - np.where(b >= 0, v[..., np.maximum(b, 0)], 0.0)


@pytest.mark.parametrize("name", ["ieee13", "ieee34", "ieee37", "ieee123"])
def test_agrees_with_opendss(name):
    # Complex port voltages: the nodes to ground on the grounded feeders, the phase pairs
    # on IEEE 37 (a three-wire delta, whose node-to-ground voltages float on the lines'
    # capacitance, so round-off anywhere moves them by 1e-8 while the voltages across the
    # loads agree to 1e-13). IEEE 37's DER sites are its line-to-line defaults.
    feeder = getattr(ng, name)()
    path = ng.circuit_path(name)
    assert np.all(np.asarray(feeder.der_b) >= 0) == (name == "ieee37")
    ref = opendss_ports(path, feeder)
    for method in ("dense", "tree"):  # the tree: IEEE 123's ungrounded bus 610 merged
        sol = ng.power_flow_3ph(feeder, method=method)
        assert bool(sol.converged), method
        assert _rel(_ports(feeder, sol.voltage), ref) <= 1e-8, method
        np.testing.assert_allclose(np.asarray(sol.v), np.abs(ref) / feeder.port_base, rtol=1e-8)
    rng = np.random.default_rng(1)
    scenarios = [_scenario(feeder, rng) for _ in range(3)]
    batch = ng.power_flow_3ph(
        feeder,
        np.stack([s[0] for s in scenarios]),
        np.stack([s[2] for s in scenarios]),
        np.stack([s[3] for s in scenarios]),
    )
    assert bool(jnp.all(batch.converged))
    for row, (scale, k, p, q) in enumerate(scenarios):
        ref = opendss_ports(
            path,
            feeder,
            load_scale=scale,
            der=[feeder.der_names[i] for i in k],
            der_p=p[k],
            der_q=q[k],
        )
        assert _rel(_ports(feeder, batch.voltage[row]), ref) <= 1e-8


def test_feeder_data(ieee13):
    assert ieee13.n_node == 41 and ieee13.n_load == 15 and ieee13.name == "ieee13"
    assert dict(ieee13.taps) == {
        "reg1": pytest.approx(1.05625),
        "reg2": pytest.approx(1.0375),
        "reg3": pytest.approx(1.05625),
    }
    # delta loads draw between two nodes, wye loads from a node to ground
    assert np.sum(np.asarray(ieee13.load_b) >= 0) == 5 and np.all(np.asarray(ieee13.load_a) >= 0)
    assert set(np.asarray(ieee13.load_model).tolist()) == {1, 2, 5}
    np.testing.assert_allclose(np.asarray(ieee13.q_min), -np.asarray(ieee13.q_hat))
    # a grounded feeder's ports are its nodes, to ground; its DERs sit at their nodes
    assert ieee13.port_names == ieee13.node_names and ieee13.n_bus == ieee13.n_node
    np.testing.assert_array_equal(np.asarray(ieee13.der_port), np.asarray(ieee13.der_nodes))
    np.testing.assert_array_equal(np.asarray(ieee13.port_base), np.asarray(ieee13.v_base))
    # given taps are used as given
    other = ng.ieee13(taps={"reg1": 1.0, "reg2": 1.0, "reg3": 1.0})
    assert dict(other.taps) == {"reg1": 1.0, "reg2": 1.0, "reg3": 1.0}
    v_nom = ng.power_flow_3ph(ieee13).v_node
    v_one = ng.power_flow_3ph(other).v_node
    assert float(jnp.max(v_nom - v_one)) > 0.03  # the regulators raise the voltages


def test_delta_feeder_ports_and_line_to_line_sites(ieee37):
    # A three-wire delta: every port is a phase pair with the line-to-line base, and each
    # default DER sits on its load's pair.
    f = ieee37
    assert f.n_node == 117 and f.n_port == 117 and f.n_der == 32
    assert np.all(np.asarray(f.port_b) >= 0)
    assert set(f.port_phases) == {"ab", "bc", "ca"}
    i701 = f.port_names.index("701.1.2")
    assert f.port_base[i701] == pytest.approx(4800.0, rel=1e-12)
    assert f.port_base[f.port_names.index("sourcebus.3.1")] == pytest.approx(230e3, rel=1e-12)
    assert [f.port_names[k] for k in np.asarray(f.der_port)] == list(f.der_names)
    # capacity 0.44 x the kVA of the loads on each site (S701a: 140 + j70 kVA on 701.1.2)
    assert f.q_hat[f.der_names.index("701.1.2")] == pytest.approx(0.44 * abs(140 + 70j) / 1e3)
    # a line-to-line site on a grounded feeder becomes a port of its own
    g = ng.ieee13(der=["671.1.2", "675.1"])
    assert g.n_port == g.n_node + 1 and g.port_names[-1] == "671.1.2"
    assert [g.port_names[k] for k in np.asarray(g.der_port)] == ["671.1.2", "675.1"]
    assert g.port_base[-1] == pytest.approx(4160.0, rel=1e-9)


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


@pytest.mark.parametrize("method", ["dense", "tree"])
def test_gradients_match_finite_differences(ieee13, method):
    # With respect to every input: load scalings, DER injections and per-port net loads,
    # on both methods (the tree's adjoint runs through its block LU).
    n, d = ieee13.n_port, ieee13.n_der
    w = jnp.linspace(0.5, 1.5, ieee13.n_node)
    # strongly typed inputs (not weak like `jnp.full(n, 1.1)`), as the differences' shifted
    # points are: one compilation of `loss` serves every evaluation
    x0 = dict(
        scale=jnp.full(ieee13.n_load, 1.1, jnp.float64),
        der_q=jnp.zeros(d).at[3].set(0.05),
        net_p=jnp.zeros(n).at[20].set(0.02),
        net_q=jnp.zeros(n).at[30].set(-0.01),
    )

    @jax.jit
    def loss(x):
        sol = ng.power_flow_3ph(
            ieee13, x["scale"], jnp.zeros(d), x["der_q"], x["net_p"], x["net_q"], method=method
        )
        return jnp.sum(w * sol.v_node**2)

    grads = jax.grad(loss)(x0)
    for key, idx, h in (
        ("scale", (0, 4, 11), 1e-5),
        ("der_q", (0, 3, 9), 1e-6),
        ("net_p", (5, 20, 33), 1e-4),
        ("net_q", (5, 30, 38), 1e-4),
    ):
        for i in idx:

            def along(t, key=key):
                return loss({**x0, key: t})

            fd = central_difference(along, x0[key], i, h=h)
            got = float(grads[key][i])
            assert abs(got - fd) <= 1e-6 * max(abs(fd), 1e-3), (key, i, got, fd)
            assert abs(fd) > 1e-4, (key, i)  # the derivatives checked are not all zero


def test_non_converging_scenario_is_flagged(ieee13):
    sol = ng.power_flow_3ph(ieee13, jnp.stack([jnp.ones(15), jnp.full(15, 60.0)]))
    assert np.asarray(sol.converged).tolist() == [True, False]
    assert bool(jnp.all(jnp.isnan(sol.v_node[1]))) and bool(jnp.all(jnp.isfinite(sol.v_node[0])))


def test_non_finite_inputs_give_flagged_scenarios_never_numbers(ieee13):
    n = ieee13.n_port
    scale = jnp.ones((3, ieee13.n_load)).at[1, 2].set(jnp.nan).at[2, 0].set(jnp.inf)
    sol = ng.power_flow_3ph(ieee13, scale)
    assert np.asarray(sol.converged).tolist() == [True, False, False]
    assert np.asarray(sol.result == ng.RESULTS.nonfinite).tolist() == [False, True, True]
    assert bool(jnp.all(jnp.isnan(sol.voltage[1:]))) and bool(jnp.all(jnp.isnan(sol.voltage[1:])))
    net = jnp.zeros((2, n)).at[1, 7].set(jnp.nan)
    sol = ng.power_flow_3ph(ieee13, net_p=net, net_q=jnp.zeros((2, n)))
    assert np.asarray(sol.converged).tolist() == [True, False]
    assert bool(jnp.all(jnp.isnan(sol.v[1])))


def test_replicated_copies_see_the_original_voltages(ieee13, ieee37):
    for feeder in (ieee13, ieee37):
        big = ng.replicate(feeder, 4)
        rest = np.setdiff1d(np.arange(feeder.n_node), np.asarray(feeder.source_nodes))
        assert big.n_node == 3 + 4 * rest.size and big.n_load == 4 * feeder.n_load
        a, b = ng.power_flow_3ph(feeder), ng.power_flow_3ph(big)
        for k in range(4):
            part = np.asarray(b.v_node)[3 + k * rest.size : 3 + (k + 1) * rest.size]
            assert np.max(np.abs(part - np.asarray(a.v_node)[rest])) <= 1e-8
        # ports are copied with the network (those on the source alone are shared)
        names = {n.split("#")[0] for n in big.port_names}
        assert names == set(feeder.port_names)
        by_name = dict(zip(big.port_names, np.asarray(b.v)))
        for name, v in zip(feeder.port_names, np.asarray(a.v)):
            for key in (name, f"{name}#0", f"{name}#3"):
                if key in by_name:
                    assert abs(by_name[key] - v) <= 1e-8
        assert [big.port_names[k].split("#")[0] for k in np.asarray(big.der_port)] == [
            feeder.port_names[k] for k in np.asarray(feeder.der_port)
        ] * 4


def _edited(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(f'redirect "{IEEE13}"\n{text}\n')
    return path


def test_bad_opendss_files(tmp_path):
    with pytest.raises(ValueError, match="`path`: no OpenDSS circuit"):
        ng.from_opendss(tmp_path / "missing.dss")
    garbage = tmp_path / "garbage.dss"
    garbage.write_text("this is not a circuit\nnew foo.bar x=1\n")
    with pytest.raises(ValueError, match="could not compile"):
        ng.from_opendss(garbage)
    empty = tmp_path / "empty.dss"
    empty.write_text("clear\n")
    with pytest.raises(ValueError, match="could not compile|defines no circuit"):
        ng.from_opendss(empty)
    with pytest.raises(ValueError, match="exactly one enabled Vsource"):
        ng.from_opendss(_edited(tmp_path, "nosource.dss", "vsource.source.enabled=no"))
    with pytest.raises(ValueError, match=r"exactly one enabled Vsource.*found 2"):
        ng.from_opendss(_edited(tmp_path, "two.dss", "new vsource.s2 bus1=650 basekv=4.16"))
    storage = _edited(tmp_path, "storage.dss", "new storage.s1 bus1=675 kv=4.16 kwrated=100")
    with pytest.raises(ValueError, match="Unsupported OpenDSS elements"):
        ng.from_opendss(storage)
    for model in (3, 6, 7, 8):
        path = _edited(tmp_path, f"model{model}.dss", f"edit load.671 model={model}")
        with pytest.raises(ValueError, match=f"load model {model}"):
            ng.from_opendss(path)
    text = IEEE13.read_text()
    nobase = tmp_path / "nobase.dss"
    lines = [
        ln
        for ln in text.splitlines()
        if not ln.lower().startswith(("set voltagebases", "calcv", "buscoords"))
    ]
    nobase.write_text(
        "\n".join(lines).replace(
            "redirect IEEELineCodes.DSS", f'redirect "{IEEE13.parent / "IEEELineCodes.DSS"}"'
        )
    )
    with pytest.raises(ValueError, match="no voltage base"):
        ng.from_opendss(nobase)
    stuck = _edited(tmp_path, "stuck.dss", "set maxcontroliter=1")
    with pytest.raises(ValueError, match="taps='solve'.*Max Control Iterations"):
        ng.from_opendss(stuck)


def test_bad_import_options(ieee13):
    with pytest.raises(ValueError, match="unknown transformer 'nope'"):
        ng.from_opendss(IEEE13, taps={"nope": 1.0})
    with pytest.raises(ValueError, match="tap of 'reg1' must be a positive"):
        ng.from_opendss(IEEE13, taps={"reg1": -1.0})
    with pytest.raises(ValueError, match="`taps` must be"):
        ng.from_opendss(IEEE13, taps="newton")
    with pytest.raises(ValueError, match="unknown nodes"):
        ng.from_opendss(IEEE13, der=["675.1", "999.1"])
    for bad in (-0.1, np.nan, [0.1, 0.2, 0.3], "lots"):
        with pytest.raises(ValueError, match="`q_hat`"):
            ng.from_opendss(IEEE13, der=["675.1", "692.3"], q_hat=bad)
    with pytest.raises(ValueError, match="`var_ratio`"):
        ng.ieee13(var_ratio=-1.0)
    # `der=` without `q_hat`: 0.44 x the kVA of the load branches on each site, as the
    # docstring says (675.1: load 675a, 485 + j190 kVA; 671.1.2: a third of load 671,
    # 1155 + j660 kVA, delta), and a site on no load is refused rather than left at zero.
    f = ng.from_opendss(IEEE13, der=["675.1", "671.1.2"])
    np.testing.assert_allclose(
        np.asarray(f.q_hat),
        0.44 * np.array([abs(485 + 190j), abs(1155 + 660j) / 3]) / 1e3,
        rtol=1e-12,
    )
    with pytest.raises(ValueError, match=r"\['633.1'\] carry no load.*give `q_hat`"):
        ng.from_opendss(IEEE13, der=["675.1", "633.1"])
    assert float(ng.from_opendss(IEEE13, der=["633.1"], q_hat=0.2).q_hat[0]) == 0.2
    with pytest.raises(ValueError, match="unknown circuit"):
        ng.circuit_path("ieee8500")


def test_bad_power_flow_inputs(ieee13):
    n, d, L = ieee13.n_port, ieee13.n_der, ieee13.n_load
    with pytest.raises(ValueError, match="load_scale"):
        ng.power_flow_3ph(ieee13, jnp.ones(3))
    with pytest.raises(ValueError, match="der_q"):
        ng.power_flow_3ph(ieee13, None, None, jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="`load_scale` has an empty batch"):
        ng.power_flow_3ph(ieee13, jnp.ones((0, L)))
    with pytest.raises(ValueError, match="`net_p` has an empty batch"):
        ng.power_flow_3ph(ieee13, net_p=jnp.ones((0, n)), net_q=jnp.ones((0, n)))
    with pytest.raises(ValueError, match=r"one batch size.*'scale': 3.*'der_p': 2"):
        ng.power_flow_3ph(ieee13, jnp.ones((3, L)), jnp.ones((2, d)), jnp.ones((2, d)))
    with pytest.raises(ValueError, match="net_q"):
        ng.power_flow_3ph(ieee13, net_p=jnp.ones(n), net_q=jnp.ones(n + 1))
    with pytest.raises(ValueError, match="MultiphaseFeeder"):
        ng.power_flow_3ph(ng.ieee33())
    with pytest.raises(ValueError, match="copies"):
        ng.replicate(ieee13, 0)
    with jax.enable_x64(False), pytest.raises(ValueError, match="jax_enable_x64"):
        ng.power_flow_3ph(ieee13)


def test_tree_and_dense_agree_and_line_to_line_ders_match_opendss(ieee13):
    # The block tree (switch-joined and ungrounded buses merged) against the dense Z-bus.
    rng = np.random.default_rng(3)
    scale, _, p, q = _scenario(ieee13, rng)
    dense = ng.power_flow_3ph(ieee13, scale, p, q, method="dense")
    tree = ng.power_flow_3ph(ieee13, scale, p, q, method="tree")
    assert bool(dense.converged) and bool(tree.converged)
    assert (
        np.max(np.abs(np.asarray(tree.voltage - dense.voltage)) / np.abs(np.asarray(dense.voltage)))
        <= 1e-8
    )
    # Line-to-line inverters, against OpenDSS with the same injections.
    sites = ["671.1.2", "675.2.3", "692.3"]
    feeder = ng.from_opendss(IEEE13, der=sites, q_hat=0.1)
    assert np.asarray(feeder.der_b).tolist()[2] == -1 and feeder.der_names == tuple(sites)
    p, q = np.array([0.08, 0.05, 0.03]), np.array([0.02, -0.03, 0.01])
    ref = opendss_ports(IEEE13, feeder, der=sites, der_p=p, der_q=q)
    for method in ("dense", "tree"):
        sol = ng.power_flow_3ph(feeder, None, p, q, method=method)
        assert _rel(_ports(feeder, sol.voltage), ref) <= 1e-8, method


@pytest.mark.parametrize("feeder_name", ["ieee13", "ieee37"])
def test_a_der_injection_is_a_net_load_at_its_port(feeder_name):
    # The identity every per-port vector relies on (datasets, surrogates, VVO, the closed
    # loop): a DER's injection at its site equals minus a net load at its port, node to
    # ground or line to line alike.
    feeder = getattr(ng, feeder_name)()
    rng = np.random.default_rng(4)
    p = rng.uniform(0.0, 0.04, (2, feeder.n_der))
    q = rng.uniform(-0.03, 0.03, (2, feeder.n_der))
    der = np.asarray(feeder.der_port)
    net_p, net_q = np.zeros((2, feeder.n_port)), np.zeros((2, feeder.n_port))
    np.add.at(net_p, (slice(None), der), -p)
    np.add.at(net_q, (slice(None), der), -q)
    a = ng.power_flow_3ph(feeder, None, p, q)
    b = ng.power_flow_3ph(feeder, net_p=net_p, net_q=net_q)
    assert bool(jnp.all(a.converged)) and bool(jnp.all(b.converged))
    np.testing.assert_allclose(np.asarray(b.v), np.asarray(a.v), rtol=1e-11)


@pytest.mark.parametrize(
    "edit, region",
    [
        ("vminpu=1.2", "interpolated"),  # every law between Vlowpu and Vminpu
        ("vlowpu=1.15 vminpu=1.2", "low"),  # every law below Vlowpu: a plain impedance
        ("vmaxpu=0.93", "high"),  # above Vmaxpu: the impedance over vmax^2
        ("model=4 cvrwatts=0.8 cvrvars=3", "band"),  # CVR inside its band
        ("model=4 cvrwatts=0.8 cvrvars=3 vminpu=1.2", "interpolated"),  # CVR below its band
        ("model=4 cvrwatts=0.8 cvrvars=3 vmaxpu=0.94", "high"),  # CVR above its band
        ("model=4 cvrwatts=0.8 cvrvars=2", "band"),  # CVR with cvrvars=2: an impedance for Q
        ("model=5 vminpu=1.2 vlowpu=0.85", "interpolated"),  # constant |I| below Vminpu
        ("model=5 vmaxpu=0.93", "high"),  # constant |I| above Vmaxpu
    ],
)
def test_load_laws_in_every_voltage_region_match_opendss(ieee13, tmp_path, edit, region):
    # Push every load into each region of its law: OpenDSS's own answer is the reference,
    # and the branch voltages show that every load really sits in that region. The taps
    # stay at the nominal case's (the regulators' own solve need not settle here).
    path = _edited(tmp_path, "edited.dss", f"batchedit load..* {edit}")
    feeder = ng.from_opendss(path, taps=dict(ieee13.taps))
    sol = ng.power_flow_3ph(feeder)
    assert bool(sol.converged)
    assert _rel(_ports(feeder, sol.voltage), opendss_ports(path, feeder)) <= 1e-8
    a, b = np.asarray(feeder.load_a), np.asarray(feeder.load_b)
    v = np.asarray(sol.voltage)
    vm = np.abs(v[a] - np.where(b >= 0, v[np.maximum(b, 0)], 0.0)) / np.asarray(feeder.load_vbase)
    lo, vmin, vmax = (np.asarray(x) for x in (feeder.load_vlow, feeder.load_vmin, feeder.load_vmax))
    inside = {
        "low": vm < lo,
        "interpolated": (vm > lo) & (vm < vmin),
        "high": vm > vmax,
        "band": (vm > vmin) & (vm < vmax),
    }[region]
    assert np.all(inside), (region, vm.min(), vm.max())


def test_relative_paths_survive_opendss_changing_directory(monkeypatch):
    root = IEEE13.parent.parent
    monkeypatch.chdir(root)
    a = ng.from_opendss("13Bus/IEEE13Nodeckt.dss")
    b = ng.from_opendss("13Bus/IEEE13Nodeckt.dss")  # OpenDSS's compile moves the cwd
    assert Path.cwd() == root and a.fingerprint() == b.fingerprint()


@pytest.mark.parametrize("feeder_name", ["ieee13", "ieee37"])
def test_linear_model_is_the_derivative_at_no_load(feeder_name):
    # With the feeder's own loads off, the linearisation point is the no-load voltage, so
    # R and X are exactly the derivatives of the port voltages in the per-port net loads
    # there (line-to-line ports on IEEE 37).
    feeder = getattr(ng, feeder_name)()
    empty = dataclasses.replace(feeder, load_s=jnp.zeros_like(feeder.load_s))
    v0, r, x = ng.linear_model_3ph(empty)
    zero = jnp.zeros(feeder.n_port)
    np.testing.assert_allclose(v0, ng.power_flow_3ph(empty, net_p=zero, net_q=zero).v, atol=1e-10)
    for i in np.linspace(5, feeder.n_port - 5, 3).astype(int):
        for mat, which in ((r, 0), (x, 1)):

            def volts(t, i=i, which=which):
                pq = [zero, zero]
                pq[which] = zero.at[i].set(t)
                return ng.power_flow_3ph(empty, net_p=pq[0], net_q=pq[1]).v

            fd = (volts(1e-4) - volts(-1e-4)) / 2e-4
            np.testing.assert_allclose(-np.asarray(mat[:, i]), np.asarray(fd), atol=1e-6)
            assert float(jnp.max(jnp.abs(fd))) > 1e-5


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
    np.testing.assert_allclose(
        np.asarray(ng.power_flow_3ph(feeder).voltage),
        np.asarray(ng.power_flow_3ph(ieee13).voltage),
        rtol=1e-12,
    )
    p, q = np.array([0.08, 0.1, 0.1, 0.1, 0.05]), np.array([0.0, 0.02, -0.01, 0.0, 0.01])
    sol = ng.power_flow_3ph(feeder, None, p, q)
    ref = opendss_ports(path, feeder, der=list(feeder.der_names), der_p=p, der_q=q)
    assert _rel(_ports(feeder, sol.voltage), ref) <= 1e-8


def test_second_starts_flag_ieee37s_two_answers(ieee37):
    # In a few percent of random IEEE 37 scenarios a CVR load sits at its Vminpu switch,
    # where OpenDSS's law jumps, and the equations have a solution on each side: OpenDSS
    # and the first start here can land on different ones (1e-3 apart). Both satisfy the
    # network equations; `check_unique` finds the second one and flags the scenario.
    scale = np.random.default_rng(0).uniform(0.5, 1.5, (300, ieee37.n_load))[[0, 48, 204]]
    sol = ng.power_flow_3ph(ieee37, scale, check_unique=True)
    plain = ng.power_flow_3ph(ieee37, scale)
    assert bool(jnp.all(sol.converged)) and not bool(jnp.any(plain.ambiguous))
    np.testing.assert_array_equal(
        np.asarray(sol.voltage), np.asarray(plain.voltage)
    )  # the same answer
    assert np.asarray(sol.ambiguous).tolist() == [False, True, True]
    for row in range(3):
        ref = opendss_ports(IEEE37, ieee37, load_scale=scale[row])
        gap = _rel(_ports(ieee37, sol.voltage[row]), ref)
        assert (gap > 1e-4) if row else (gap <= 1e-8), (row, gap)


def test_cli_powerflow_on_a_packaged_feeder(tmp_path, capsys):
    from PIL import Image

    from neogrid_jax.internal import main

    assert main(["powerflow", "--feeder", "ieee37", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "117 of 117 ports line to line" in text and "| 701.1 |" in text
    assert "min v = 0.9232 p.u. at 799.3.1" in text  # OpenDSS's own puVLL there: 0.9232
    with Image.open(tmp_path / "ieee37_nominal_profile.png") as im:
        im.verify()
    assert main(["powerflow", "--feeder", "opendss:" + str(IEEE13), "--out", str(tmp_path)]) == 0
    assert "41 nodes" in capsys.readouterr().out
