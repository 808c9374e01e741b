"""From study to field: the exported settings, and what OpenDSS's and pandapower's own
control loops make of them, against the library's closed loop."""

import csv
import json
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import neogrid_jax as ng
import neogrid_jax.internal as ngi
from neogrid_jax._grids.pandapower import pandapower_bus_map

# (load x nominal, PV x the port's load kVA): sagging, mid-day export, heavy load at
# night (no PV: the inverters still give vars), and saturated export (IEEE 37 at PV 3x,
# 1.18 p.u., has several power-flow solutions: see docs/field.md).
LEVELS = ((0.3, 1.5), (1.0, 0.5), (1.4, 0.0), (0.5, 2.5))


def _varied_rule(feeder, seed=0):
    """A projected rule whose settings differ per inverter (as a trained one does)."""
    rng = np.random.default_rng(seed)
    d = feeder.n_der
    rule = ng.VoltVarRule(
        jnp.asarray(rng.uniform(0.97, 1.03, d)),
        jnp.asarray(rng.uniform(0.0, 0.03, d)),
        jnp.asarray(rng.uniform(0.05, 0.12, d)),
        jnp.asarray(np.asarray(feeder.q_hat) * rng.uniform(0.5, 1.0, d)),
    )
    return ng.project_rule(rule, feeder)


def test_settings_table_holds_the_rule(ieee13, tmp_path):
    rule = _varied_rule(ieee13)
    table = ng.settings_table(rule, ieee13)
    v_pts, q_pts = (np.asarray(a) for a in rule.curve())
    np.testing.assert_array_equal(np.array([table[f"V{k}_pu"] for k in range(1, 5)]).T, v_pts)
    np.testing.assert_allclose(
        np.array([table[f"Q{k}_kvar"] for k in range(1, 5)]).T, 1e3 * q_pts, rtol=1e-15
    )
    q_hat = 1e3 * np.asarray(ieee13.q_hat)
    np.testing.assert_allclose(table["Q1_pct_q_hat"], 100 * 1e3 * np.asarray(rule.q_bar) / q_hat)
    # IEEE 1547 states Q in % of the nameplate: the script's PVSystems, rated q_hat / 0.44
    np.testing.assert_allclose(table["Q1_pct_kVA"], 44 * 1e3 * np.asarray(rule.q_bar) / q_hat)
    np.testing.assert_allclose(table["rating_kVA"], q_hat / 0.44, rtol=1e-15)
    port = np.asarray(ieee13.port_base)[np.asarray(ieee13.der_port)] / 1e3
    np.testing.assert_array_equal(table["nominal_kV"], port)
    margin = 1 - np.asarray(rule.alpha * ngi.stability_row_sums(ieee13))
    np.testing.assert_allclose(table["stability_margin"], margin, rtol=1e-14)
    assert min(table["stability_margin"]) >= 0.1 - 1e-12  # the projection's eps
    assert table["site"] == list(ieee13.der_names)
    assert table["der_index"] == list(range(ieee13.n_der))
    named = [f"pvsystem.ng_{n.replace('.', '_')}" for n in ieee13.der_names]
    assert table["device"] == table["controlled_element"] == named
    letters = {"1": "a", "2": "b", "3": "c"}
    for k, site in enumerate(ieee13.der_names):  # every row, not only the first
        bus, *nodes = site.split(".")
        assert table["bus"][k] == bus and table["phases"][k] == "".join(letters[n] for n in nodes)
        node = list(ieee13.node_names).index(f"{bus}.{nodes[0]}")
        assert table["distance_km"][k] == float(np.asarray(ieee13.distance)[node])

    files = ng.export_settings(rule, ieee13, tmp_path / "out", label="nn")
    assert sorted(files) == ["csv", "dss", "json", "meta"]
    with open(files["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == ieee13.n_der
    v = np.array([[float(r[f"V{k}_pu"]) for k in range(1, 5)] for r in rows])
    q = np.array([[float(r[f"Q{k}_kvar"]) / 1e3 for k in range(1, 5)] for r in rows])
    back = ng.VoltVarRule.from_curve(v, q)  # the CSV gives the rule back, to the bit
    for a, b in zip(
        (back.v_ref, back.delta, back.sigma, back.q_bar),
        (rule.v_ref, rule.delta, rule.sigma, rule.q_bar),
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)
    meta = json.loads(files["json"].read_text())
    assert meta["feeder"] == "ieee13" and len(meta["inverters"]) == ieee13.n_der
    assert meta["fingerprint"] == ieee13.fingerprint()
    assert meta["library"] == f"neogrid-jax {ng.__version__}" and meta["rule"] == "nn"
    assert set(meta["units"]) == set(table) and meta["units"]["nominal_kV"] == "kV"
    sidecar = json.loads(files["meta"].read_text())
    assert sidecar == {k: v for k, v in meta.items() if k != "inverters"}
    for k, (row, inv) in enumerate(zip(rows, meta["inverters"])):  # every row, every column
        for col, values in table.items():
            assert inv[col] == values[k], (k, col)
            text = row[col]
            assert (
                (float(text) == values[k])
                if isinstance(values[k], float)
                else (text == ("" if values[k] is None else str(values[k])))
            ), (k, col)
    script = files["dss"].read_text()
    assert script.count("New InvControl.") == ieee13.n_der
    assert "RefReactivePower=VARMAX" in script and "voltage_curvex_ref=rated" in script


def test_export_refuses_bad_targets(ieee13, tmp_path):
    rule = ng.ieee1547_default(ieee13)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ng.OutputError, match="cannot create"):
        ng.export_settings(rule, ieee13, blocker / "settings")
    with pytest.raises(ValueError, match="label"):
        ng.export_settings(rule, ieee13, tmp_path, label="../x")
    with pytest.raises(ValueError, match="DERs"):
        ng.export_settings(ng.ieee1547_default(ng.ieee33()), ieee13, tmp_path)
    radial = ng.ieee33()
    files = ng.export_settings(ng.ieee1547_default(radial), radial, tmp_path / "r")
    assert sorted(files) == ["csv", "json", "meta"]  # no OpenDSS script for a pandapower feeder
    with pytest.raises(ValueError, match="OpenDSS"):
        ng.invcontrol_script(ng.ieee1547_default(radial), radial)


@pytest.mark.parametrize("name", ["ieee13", "ieee13-two-phase", "ieee37", "ieee123"])
def test_opendss_invcontrol_settles_on_the_library_equilibrium(name, request):
    """OpenDSS's own loop (ControlMode=STATIC) with the exported script: every node to
    1e-8 p.u. and every inverter to 1e-5 kvar of `ng.closed_loop("ac")`, from sagging to
    saturated, by night and by day; node-to-ground sites (IEEE 13, 123) and line-to-line
    ones (IEEE 37, and on IEEE 13's two-phase buses 646 and 684, whose nodes the engine's
    InvControl reads by position)."""
    if name == "ieee13-two-phase":
        feeder = ng.ieee13(der=["646.2.3", "684.1.3", "671.1.2", "675.1"], q_hat=0.05)
    else:
        feeder = request.getfixturevalue(name) if name != "ieee123" else ng.ieee123()
    rule = _varied_rule(feeder)
    p, q, der_p = ngi.level_scenarios(feeder, LEVELS)
    ours = ng.closed_loop("ac", feeder, rule, p, q)
    theirs = ng.opendss_loop(feeder, rule, p, q, der_p=der_p)
    assert np.all(np.asarray(theirs.result._value) == 0)
    assert np.abs(np.asarray(ours.v) - np.asarray(theirs.v)).max() <= 1e-8
    assert 1e3 * np.abs(np.asarray(ours.q_g) - np.asarray(theirs.q_g)).max() <= 1e-5
    frac = np.asarray(ours.q_g) / np.asarray(rule.q_bar)
    assert frac.max() > 0.2 and frac.min() < -0.999  # the curves' ramps and ends both act


def test_to_pandapower_runs_in_pandapowers_own_time_series():
    """The exported controllers on the user's own SimBench net, in `run_timeseries` over
    held-out mid-day steps: every bus to 1e-7 p.u. of the library's closed loop."""
    import simbench as sb
    from pandapower.timeseries import OutputWriter, run_timeseries

    code = "1-LV-rural1--2-sw"
    feeder, profiles = ng.simbench(code)
    _, test = profiles.split_weeks()
    steps = np.asarray(test.step)
    noon = steps[(steps % 96 >= 47) & (steps % 96 < 49)][:2]  # about noon of a held-out day
    rule = _varied_rule(feeder, seed=3)
    ours = ng.closed_loop("ac", feeder, rule, profiles.p[noon], profiles.q[noon])
    net = ngi.simbench_net(code)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        absolute = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
        sb.apply_const_controllers(net, absolute)
    n_ctrl = len(net.controller)
    assert ng.to_pandapower(net, feeder, rule) is net  # the user's own net, changed in place
    assert len(net.controller) == n_ctrl + feeder.n_der
    writer = OutputWriter(
        net,
        time_steps=[int(s) for s in noon],
        output_path=None,
        log_variables=[("res_bus", "vm_pu")],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_timeseries(
            net,
            time_steps=[int(s) for s in noon],
            recycle=False,
            verbose=False,
            tolerance_mva=1e-10,
            max_iter=300,
        )
    vm = writer.output["res_bus.vm_pu"].loc[:, list(feeder.bus_names)].to_numpy()
    assert np.abs(vm - np.asarray(ours.v)).max() <= 1e-7
    assert np.asarray(ours.v).max() > 1.0  # the PV raises the voltages at noon


@pytest.fixture(scope="module")
def ieee123_year():
    feeder = ng.ieee123()
    return feeder, ng.profiles_from_opendss(feeder)


def test_profiles_from_opendss_read_the_circuits_own_shapes(ieee123_year, tmp_path):
    """IEEE 123's year: every load on PaperLoadShape.txt, PV on PVShape.dss at the DER
    sites, read against the packaged files themselves."""
    import re

    feeder, year = ieee123_year
    folder = ng.circuit_path("ieee123").parent
    paper = np.loadtxt(folder / "PaperLoadShape.txt")
    assert len(year) == 8760 and year.step_seconds == 3600 and year.load_scale.shape == (8760, 91)
    np.testing.assert_array_equal(np.asarray(year.load_scale), np.repeat(paper[:, None], 91, 1))
    text = (folder / "PVShape.dss").read_text()
    pv = np.array(re.search(r"mult=\[([^\]]*)\]", text).group(1).split(), float)
    hour = np.arange(8760) + 1  # OpenDSS's time after each step: minute 60 h of the day
    expected = pv[(60 * hour) % 1440 - 1]
    pmpp = np.asarray(feeder.q_hat) / 0.44  # MW
    # per-port net loads at nominal voltage: the loads' change (s - 1) S0 (here every load
    # on one shape) minus the PV, in total over the ports
    s0 = np.asarray(feeder.load_s).sum() / 1e6
    np.testing.assert_allclose(
        np.asarray(year.p).sum(axis=1), (paper - 1) * s0.real - expected * pmpp.sum(), rtol=1e-12
    )
    np.testing.assert_allclose(np.asarray(year.q).sum(axis=1), (paper - 1) * s0.imag, rtol=1e-12)
    # the exact power flow at the year's steps is the closed loop of a rule with no vars
    rows = slice(4000, 4006)
    sol = ng.exact_power_flow(feeder, year.p[rows], year.q[rows], load_scale=year.load_scale[rows])
    idle = ng.ieee1547_default(feeder)
    idle = ng.VoltVarRule(idle.v_ref, idle.delta, idle.sigma, 0 * idle.q_bar)
    loop = ng.closed_loop(
        "ac", feeder, idle, year.p[rows], year.q[rows], load_scale=year.load_scale[rows]
    )
    np.testing.assert_allclose(np.asarray(sol.v), np.asarray(loop.v), atol=1e-10)
    train, test = year.split_weeks()
    assert train.load_scale.shape[0] + test.load_scale.shape[0] == 8760
    year.subset(slice(0, 48)).save(tmp_path / "y.npz")
    back = ng.load_profiles(tmp_path / "y.npz", feeder)
    np.testing.assert_array_equal(np.asarray(back.load_scale), np.asarray(year.load_scale[:48]))
    np.testing.assert_array_equal(np.asarray(back.der_p), np.asarray(year.der_p[:48]))
    np.testing.assert_allclose(
        np.asarray(year.der_p), expected[:, None] * pmpp[None, :], rtol=1e-12
    )
    with pytest.raises(ValueError, match="no yearly or daily load shape"):
        ng.profiles_from_opendss(ng.ieee13())


def test_opendss_yearly_day_matches_the_scaled_closed_loop(ieee123_year):
    """A held-out summer day of IEEE 123's own year in OpenDSS's `yearly` mode with the
    exported controls, taps frozen, against `ng.closed_loop("ac", ..., load_scale=...)`:
    every port to 1e-7 p.u. at every step."""
    feeder, year = ieee123_year
    _, test = year.split_weeks()
    held = np.asarray(test.step)
    day = held[held // 24 == 7 * 27 + 3]  # a day of held-out week 27 (July)
    assert len(day) == 24
    rule = _varied_rule(feeder, seed=5)
    ours = ng.closed_loop(
        "ac", feeder, rule, year.p[day], year.q[day], load_scale=year.load_scale[day]
    )
    theirs = ng.opendss_year_loop(feeder, rule, day)
    assert np.all(np.asarray(theirs.result._value) == 0)
    assert np.abs(np.asarray(ours.v) - np.asarray(theirs.v)).max() <= 1e-7
    assert 1e3 * np.abs(np.asarray(ours.q_g) - np.asarray(theirs.q_g)).max() <= 1e-4
    q = np.asarray(ours.q_g) / np.asarray(rule.q_bar)
    assert q.max() > 0.1 and q.min() < -0.1  # the day's vars both ways


def test_load_scale_is_refused_where_it_means_nothing(ieee13):
    rule = ng.ieee1547_default(ieee13)
    p = np.zeros(ieee13.n_port)
    with pytest.raises(ValueError, match="shape"):
        ng.closed_loop("ac", ieee13, rule, p, p, load_scale=np.ones(3))
    radial = ng.ieee33()
    with pytest.raises(ValueError, match="own load"):
        ng.closed_loop(
            "ac",
            radial,
            ng.ieee1547_default(radial),
            np.zeros(32),
            np.zeros(32),
            load_scale=np.ones(1),
        )
    lin = ng.linear_model(ieee13)
    with pytest.raises(ValueError, match="model='ac'"):
        ng.closed_loop(lin, ieee13, rule, p, p, load_scale=np.ones(ieee13.n_load))


def _shape_text(values) -> str:
    return "[" + " ".join(repr(float(x)) for x in values) + "]"


@pytest.fixture(scope="module")
def pv13(tmp_path_factory):
    """IEEE 13 whose DER sites are its own PVSystems, over two days: a single-phase one
    cutting in at 10 % on a yearly irradiance shape, a three-phase one on a daily shape
    with a temperature derating (`P-TCurve` on a `Tdaily` shape), a `%Pmpp` limit and
    clipped at its kVA, and a line-to-line one on the two-phase bus 646 (default 20 %
    cut-in)."""
    rng = np.random.default_rng(0)
    hour = np.arange(48) % 24
    sun = np.clip(np.sin((hour - 6) / 12 * np.pi), 0, None)
    master = tmp_path_factory.mktemp("pv13") / "pv13.dss"
    master.write_text(
        f'redirect "{ng.circuit_path("ieee13")}"\n'
        f"New Loadshape.ld npts=48 interval=1 mult={_shape_text(0.6 + 0.5 * rng.random(48))}\n"
        f"New Loadshape.irr npts=48 interval=1 mult={_shape_text(1.1 * sun * (0.7 + 0.3 * rng.random(48)))}\n"
        f"New Loadshape.irr2 npts=24 interval=1 mult={_shape_text(sun[:24])}\n"
        f"New Tshape.tmp npts=24 interval=1 temp={_shape_text(10 + 30 * rng.random(24))}\n"
        "New XYCurve.pt npts=4 xarray=[0 25 75 100] yarray=[1.2 1.0 0.8 0.6]\n"
        "Batchedit Load..* yearly=ld\n"
        "New PVSystem.pv1 phases=1 bus1=675.1 kV=2.4 kVA=300 Pmpp=280 irradiance=0.9 yearly=irr "
        "%cutin=10 %cutout=10\n"
        "New PVSystem.pv3 phases=3 bus1=671 kV=4.16 kVA=600 Pmpp=650 irradiance=1 daily=irr2 "
        "Tdaily=tmp P-TCurve=pt %Pmpp=95\n"
        "New PVSystem.pvd phases=1 bus1=646.2.3 conn=delta kV=4.16 kVA=100 Pmpp=90 irradiance=1 "
        "yearly=irr\n"
    )
    return master


def test_own_pvsystems_give_the_year_their_own_output(pv13):
    """Sites on the circuit's own PVSystems: `profiles_from_opendss` reads each one's
    irradiance shape, temperature derating, limits and cut-in, against the output
    OpenDSS's own PVSystems give in `yearly` mode (to 1e-8 kW), and leaves it at their
    ports."""
    feeder = ng.from_opendss(pv13)
    assert feeder.der_elements == ("pvsystem.pv1", *["pvsystem.pv3"] * 3, "pvsystem.pvd")
    # the settings table names the circuit's elements, each site's share of its kVA, and
    # the PVSystem each exported InvControl drives (pv3's phases get one of their own)
    table = ng.settings_table(ng.ieee1547_default(feeder), feeder)
    assert table["device"] == list(feeder.der_elements)
    np.testing.assert_allclose(table["rating_kVA"], [300, 200, 200, 200, 100], rtol=1e-15)
    assert table["controlled_element"][0] == "pvsystem.pv1"
    assert table["controlled_element"][1] == "pvsystem.ng_" + feeder.der_names[1].replace(".", "_")
    np.testing.assert_allclose(table["nominal_kV"], [2.4, 2.4, 2.4, 2.4, 4.16], rtol=1e-3)
    year = ng.profiles_from_opendss(feeder, pv13)
    der_p = np.asarray(year.der_p) * 1e3  # kW per site
    ours = np.stack([der_p[:, 0], der_p[:, 1:4].sum(axis=1), der_p[:, 4]], axis=1)
    theirs = ngi.opendss_engine.opendss_control(
        pv13,
        ["batchedit pvsystem..* enabled=yes", "set mode=yearly number=1"],
        read=["pvsystem.pv1", "pvsystem.pv3", "pvsystem.pvd"],
        steps=[[f"set hour={k} sec=0"] for k in range(len(year))],
    ).kw
    assert np.abs(ours - theirs).max() <= 1e-8
    assert np.any(np.isclose(theirs[:, 1], 600.0))  # pv3 clipped at its kVA
    assert np.any((theirs[:, 2] == 0) & (theirs[:, 0] > 0))  # pvd below its cut-in in the sun
    change = np.asarray(year.p).sum(axis=1) + der_p.sum(axis=1) / 1e3  # the loads' part
    scale = np.asarray(year.load_scale)[:, 0]
    s0 = np.asarray(feeder.load_s).real.sum() / 1e6
    np.testing.assert_allclose(change, (scale - 1) * s0, rtol=1e-10, atol=1e-12)


def test_own_pvsystems_in_opendss_yearly_loop(pv13):
    """The exported script replaces each own PVSystem by one per site with its PV model:
    OpenDSS's `yearly` solution with the controls over both days, night and cut-in
    included, against the library's closed loop: every port to 1e-7 p.u."""
    feeder = ng.from_opendss(pv13)
    year = ng.profiles_from_opendss(feeder, pv13)
    rule = _varied_rule(feeder, seed=5)
    steps = np.arange(len(year))
    ours = ng.closed_loop("ac", feeder, rule, year.p, year.q, load_scale=year.load_scale)
    theirs = ng.opendss_year_loop(feeder, rule, steps, path=pv13)
    assert np.all(np.asarray(theirs.result._value) == 0)
    assert np.abs(np.asarray(ours.v) - np.asarray(theirs.v)).max() <= 1e-7
    assert 1e3 * np.abs(np.asarray(ours.q_g) - np.asarray(theirs.q_g)).max() <= 1e-4
    script = ng.invcontrol_script(rule, feeder, circuit=pv13)
    assert script.count("Edit pvsystem.") == 3 and script.count("New InvControl.") == 5
    assert "DERList=[PVSystem.pv1]" in script and "DERList=[PVSystem.pvd]" in script  # in place
    assert "Edit pvsystem.pv3 enabled=no" in script  # three-phase: one PVSystem per site
    with pytest.raises(ValueError, match="circuit"):
        ng.invcontrol_script(rule, feeder)  # not packaged: the circuit is needed
    with pytest.raises(ValueError, match="^`circuit`: no OpenDSS circuit file"):
        ng.invcontrol_script(rule, feeder, circuit=pv13.with_name("missing.dss"))
    with pytest.raises(ValueError, match="steps"):
        ng.opendss_year_loop(feeder, rule, [-1], path=pv13)


@pytest.mark.parametrize(
    ("element", "match"),
    [
        ("New Generator.g1 phases=1 bus1=675.1 kV=2.4 kW=100", "Generators"),
        (
            "New XYCurve.eff npts=2 xarray=[0 1] yarray=[0.95 0.97]\n"
            "New PVSystem.p phases=1 bus1=675.1 kV=2.4 kVA=100 Pmpp=90 EffCurve=eff",
            "efficiency",
        ),
        (
            "New PVSystem.p phases=1 bus1=675.1 kV=2.4 kVA=100 Pmpp=90 %cutin=10 %cutout=5",
            "hysteresis",
        ),
    ],
)
def test_own_der_elements_the_year_cannot_read_are_refused(element, match, tmp_path):
    master = tmp_path / "c.dss"
    master.write_text(
        f'redirect "{ng.circuit_path("ieee13")}"\n'
        f"New Loadshape.flat npts=24 interval=1 mult={_shape_text([1.0] * 24)}\n"
        f"Batchedit Load..* daily=flat\n{element}\n"
    )
    feeder = ng.from_opendss(master)
    with pytest.raises(ValueError, match=match):
        ng.profiles_from_opendss(feeder, master)
    flat = ng.profiles_from_opendss(feeder, master, pv_shape="flat", pmpp_kw=50.0)
    assert float(flat.p[0, feeder.der_port[0]]) == pytest.approx(-0.05)  # pv_shape still works


def _scaled_net(*, switch: bool = False):
    """A 0.4 kV feeder of four buses whose static generators have scalings 0.5 and 2 and
    different ratings, with a scaled load; `switch` adds a bus fused to bus 2 by a closed
    bus-bus switch, with a third static generator there (two DER sites, one of them of
    two generators on two fused buses)."""
    import pandapower as pp

    net = pp.create_empty_network(sn_mva=1.0)
    b = [pp.create_bus(net, vn_kv=0.4) for _ in range(4)]
    pp.create_ext_grid(net, b[0], vm_pu=1.0)
    for f, t in ((0, 1), (1, 2), (2, 3)):
        pp.create_line_from_parameters(
            net,
            b[f],
            b[t],
            length_km=0.15,
            r_ohm_per_km=0.2,
            x_ohm_per_km=0.08,
            c_nf_per_km=0.0,
            max_i_ka=0.4,
        )
    pp.create_sgen(net, b[2], p_mw=0.03, sn_mva=0.04, scaling=0.5)
    pp.create_sgen(net, b[2], p_mw=0.01, sn_mva=0.015, scaling=2.0)
    pp.create_sgen(net, b[3], p_mw=0.025, sn_mva=0.03, scaling=1.0)
    pp.create_load(net, b[1], p_mw=0.02, q_mvar=0.006, scaling=0.7)
    # a placeholder rated zero that produces nothing, beside rated generators: no part of
    # the DER (sgen_feeder leaves it out, and so must the export)
    pp.create_sgen(net, b[2], p_mw=0.0, sn_mva=0.0, name="placeholder")
    if switch:
        extra = pp.create_bus(net, vn_kv=0.4)
        pp.create_switch(net, b[3], extra, et="b", closed=True)
        pp.create_sgen(net, extra, p_mw=0.01, sn_mva=0.02, scaling=0.5)
    return net


@pytest.mark.parametrize("switch", [False, True])
def test_to_pandapower_divides_the_sgen_scaling_out(switch):
    """pandapower injects an sgen's q times its `scaling`: with scalings 0.5 and 2, several
    generators per DER (on fused buses too) and a scaled load, pandapower's own loop on the
    exported controllers settles on the library's closed loop to 1e-7 p.u. (fails with
    the curve in per unit of sum(sn_mva), the scalings ignored)."""
    import pandapower as pp

    net = _scaled_net(switch=switch)
    feeder = ng.sgen_feeder(net, name="scaled")
    assert feeder.n_der == 2
    rule = ng.VoltVarRule(
        jnp.asarray([1.0, 1.0]),
        jnp.asarray([0.0, 0.0]),
        jnp.asarray([0.05, 0.05]),
        jnp.asarray(np.asarray(feeder.q_hat)),
    )
    rule = ng.project_rule(rule, feeder)
    ours = ng.closed_loop("ac", feeder, rule, feeder.p_nom, feeder.q_nom)
    frac = np.asarray(ours.q_g) / np.asarray(rule.q_bar)
    assert np.all(frac < -0.05) and np.all(frac > -0.999)  # both on the curve's ramp
    ng.to_pandapower(net, feeder, rule, absolute_tolerance=True, var_ratio=0.44)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, run_control=True, tolerance_mva=1e-12, max_iter=500)
    vm = net.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy()
    assert np.abs(vm - np.asarray(ours.v)).max() <= 1e-7
    bus_map = pandapower_bus_map(net, feeder)
    at = net.sgen.bus.map(lambda b: bus_map.get(int(b), -1))
    q_tool = [net.res_sgen.q_mvar[at == int(i)].sum() for i in np.asarray(feeder.der_buses)]
    assert np.abs(np.asarray(q_tool) - np.asarray(ours.q_g)).max() <= 1e-9


def test_to_pandapower_refuses_a_network_it_was_not_built_from():
    """Lines twice as long, ratings ten times larger (with `var_ratio`) and a second call
    on the same net are refused, naming the cause; the net is left unchanged."""
    net = _scaled_net()
    feeder = ng.sgen_feeder(net, name="scaled")
    rule = ng.ieee1547_default(feeder)
    longer = _scaled_net()
    longer.line.length_km *= 2
    with pytest.raises(ValueError, match="`r` differs"):
        ng.to_pandapower(longer, feeder, rule)
    rated = _scaled_net()
    rated.sgen.sn_mva *= 10
    with pytest.raises(ValueError, match="var_ratio"):
        ng.to_pandapower(rated, feeder, rule, var_ratio=0.44)
    assert "controller" not in rated or len(rated.controller) == 0
    ng.to_pandapower(net, feeder, rule)
    n_ctrl, n_sgen = len(net.controller), len(net.sgen)
    with pytest.raises(ValueError, match="already have a DERController"):
        ng.to_pandapower(net, feeder, rule)
    assert (len(net.controller), len(net.sgen)) == (n_ctrl, n_sgen)
    zero = _scaled_net()
    zero.sgen.loc[[0, 1], "scaling"] = 0.0  # the DER at bus 2: all its rated generators
    with pytest.raises(ValueError, match="positive total"):
        ng.to_pandapower(zero, feeder, rule)


def _path_length(feeder, i):
    """The series impedance `sum |r + jx|` of every branch from the slack to bus `i`,
    walked up the parents (an independent reference for the settings' `distance`)."""
    parent, z = np.asarray(feeder.parent), np.abs(np.asarray(feeder.r) + 1j * np.asarray(feeder.x))
    total = 0.0
    while i >= 0:
        total, i = total + z[i], parent[i]
    return total


@pytest.mark.parametrize("name", ["ieee33", "cigre-lv"])
def test_settings_distance_counts_the_branch_from_the_source(name):
    """The `distance` column is the whole path's impedance, the slack's own branch (the
    substation transformer on CIGRE LV, one per sub-feeder) included: bus 1 of IEEE 33
    reads its branch, 0.0065 p.u., not 0 (fails without the first branch)."""
    feeder = ng.feeder_by_name(name)
    table = ng.settings_table(ng.ieee1547_default(feeder), feeder)
    ref = [_path_length(feeder, int(i)) for i in np.asarray(feeder.der_buses)]
    np.testing.assert_allclose(table["distance_pu_z"], ref, rtol=1e-14)
    assert min(table["distance_pu_z"]) > 0
    if name == "ieee33":
        assert table["distance_pu_z"][0] == pytest.approx(0.0065, abs=5e-5)
        assert set(table["nominal_kV"]) == {12.66}  # case33bw's vn_kv
        assert table["rating_kVA"] == [None] * feeder.n_der  # no device, no nameplate
        assert table["device"] == [f"der_{b}" for b in table["bus"]]


def test_export_refuses_a_rule_outside_its_bounds(tmp_path):
    """A rule with q_bar far above this feeder's q_hat (as one trained for another feeder
    of the same size has), and a rule whose stability margins are negative, are refused
    by name, and no file is written (fails where the export writes whatever it is given:
    Q1_pct in the thousands, margins below zero)."""
    feeder = ng.cigre_lv()
    good = ng.ieee1547_default(feeder)
    big = ng.VoltVarRule(good.v_ref, good.delta, good.sigma, 40 * feeder.q_hat)
    assert ng.check_rule(big, feeder)["q_bar"] == feeder.n_der
    with pytest.raises(ValueError, match="`rule` violates its bounds.*q_bar"):
        ng.export_settings(big, feeder, tmp_path / "out", label="nn")
    assert not (tmp_path / "out").exists()
    steep = ng.VoltVarRule(
        good.v_ref, jnp.zeros(feeder.n_der), jnp.full(feeder.n_der, 0.02), feeder.q_hat
    )
    assert ng.check_rule(steep, feeder, eps=0.0)["stability"] == feeder.n_der
    with pytest.raises(ValueError, match="stability at 13 of 13"):
        ng.export_settings(steep, feeder, tmp_path / "out", label="nn")
    assert not (tmp_path / "out").exists()
    ng.export_settings(good, feeder, tmp_path / "out", label="nn")  # a feasible rule goes


def test_opendss_inputs_that_would_run_wrong_are_refused(ieee123_year, tmp_path):
    """Steps past the year's end (OpenDSS wraps its shapes: step 8761 of 8760 would be step
    1's) and fractional steps (1.7 ran as 1); a label, feeder or element name that would
    put a command such as `clear` on a line of its own; a negative PV rating; an unknown
    `pv_shape` (the engine's raw DSSException): each a ValueError naming it, no file."""
    feeder, year = ieee123_year
    rule = ng.ieee1547_default(feeder)
    n = len(year)
    for steps, match in (
        ([n], "outside the circuit's year"),
        ([0, n + 5], "outside"),
        ([-1], "outside"),
        ([1.7], "whole indices"),
        ([], "non-empty"),
    ):
        with pytest.raises(ValueError, match=match):
            ng.opendss_year_loop(feeder, rule, steps)
    for label in ("x\nclear", "a b", "x;clear", ""):
        with pytest.raises(ValueError, match="`label`"):
            ng.invcontrol_script(rule, feeder, label=label)
        with pytest.raises(ValueError, match="`label`"):
            ng.export_settings(rule, feeder, tmp_path / "out", label=label)
    import dataclasses

    evil = dataclasses.replace(feeder, name="x\nclear")  # a feeder read from a file so named
    with pytest.raises(ValueError, match="line break"):
        ng.invcontrol_script(rule, evil)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="`pmpp_kw`"):
        ng.profiles_from_opendss(feeder, pmpp_kw=-50)
    with pytest.raises(ValueError, match="`pmpp_kw`"):
        ng.invcontrol_script(rule, feeder, pmpp_kw=[1.0, 2.0])
    with pytest.raises(ValueError, match="load shape 'nosuch'"):
        ng.profiles_from_opendss(feeder, pv_shape="nosuch")


def test_dss_names_are_quoted_where_not_plain():
    """An element name with a space goes into the script in double quotes; plain ones stay
    bare (the packaged feeders' scripts are unchanged)."""
    from neogrid_jax._field import _dss_name

    assert _dss_name("pvsystem.cust17", "x") == "pvsystem.cust17"
    assert _dss_name("pvsystem.my pv", "x") == '"pvsystem.my pv"'
    with pytest.raises(ValueError, match="line break"):
        _dss_name("pv\nclear", "The PVSystem name")


def _rule_error(a, b) -> float:
    return max(
        float(np.max(np.abs(np.asarray(getattr(a, k)) - np.asarray(getattr(b, k)))))
        for k in ("v_ref", "delta", "sigma", "q_bar")
    )


def test_settings_name_each_sgen_and_read_back(tmp_path):
    """One row per pandapower sgen, named by its index and name, with its share of the
    site's rating and vars (the placeholder sgen, rated zero, is no device); nominal kV,
    kVA and Q in % of kVA per row; both files read back into the rule to 1e-12 (fails
    where the rows are per site, where a share is dropped on reading, or where the CSV
    loses digits)."""
    net = _scaled_net(switch=True)
    net.sgen.loc[0, "name"] = "roof A"
    net.bus.loc[2, "name"] = "Elm St. 4"
    feeder = ng.sgen_feeder(net, name="scaled")
    rule = _varied_rule(feeder, seed=3)
    table = ng.settings_table(rule, feeder)
    assert table["device"] == ["sgen.0", "sgen.1", "sgen.2", "sgen.4"]
    assert table["device_name"][0] == "roof A" and table["der_index"] == [0, 0, 1, 1]
    np.testing.assert_allclose(table["rating_kVA"], [40.0, 15.0, 30.0, 20.0], rtol=1e-15)
    np.testing.assert_allclose(
        table["device_share"], [40 / 55, 15 / 55, 30 / 50, 20 / 50], rtol=1e-15
    )
    assert table["nominal_kV"] == [0.4] * 4
    assert table["bus"][:2] == [2, 2] and table["bus_name"][:2] == ["Elm St. 4"] * 2
    share, site = np.asarray(table["device_share"]), np.asarray(table["der_index"])
    q_bar = 1e3 * np.asarray(rule.q_bar)[site]
    np.testing.assert_allclose(table["Q1_kvar"], share * q_bar, rtol=1e-14)
    np.testing.assert_allclose(
        table["Q1_pct_kVA"], 100 * share * q_bar / np.asarray(table["rating_kVA"]), rtol=1e-14
    )
    np.testing.assert_allclose(
        table["q_hat_kvar"], share * 1e3 * np.asarray(feeder.q_hat)[site], rtol=1e-14
    )
    files = ng.export_settings(rule, feeder, tmp_path, label="nn")
    for kind in ("json", "csv"):
        back, header = ng.read_settings(files[kind], feeder)
        assert _rule_error(back, rule) <= 1e-12, kind
        assert header["fingerprint"] == feeder.fingerprint()
    data = json.loads(files["json"].read_text())
    data["inverters"][1]["delta_pu"] += 1e-3  # sgen.1 of DER 0 with a curve of its own
    (tmp_path / "split.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="devices of DER 0.*disagree"):
        ng.read_settings(tmp_path / "split.json")


def test_read_settings_refuses_other_feeders_and_files(ieee13, tmp_path):
    rule = _varied_rule(ieee13)
    files = ng.export_settings(rule, ieee13, tmp_path, label="nn")
    back, _ = ng.read_settings(files["csv"])  # no feeder: no check, same rule
    assert _rule_error(back, rule) <= 1e-12
    with pytest.raises(ValueError, match="`feeder`.*ieee13"):
        ng.read_settings(files["json"], ng.ieee33())
    files["meta"].unlink()
    with pytest.raises(ValueError, match="`path`.*meta.json"):
        ng.read_settings(files["csv"])
    (tmp_path / "other.json").write_text('{"format": "something else", "inverters": []}')
    with pytest.raises(ValueError, match="`path`.*version-2"):
        ng.read_settings(tmp_path / "other.json")
    data = json.loads(files["json"].read_text())
    bad = json.loads(files["json"].read_text())
    bad["inverters"][1]["v_ref_pu"] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="`path`.*not finite"):
        ng.read_settings(tmp_path / "nan.json")
    (tmp_path / "text.csv").write_text(files["csv"].read_text().replace(",0.0,", ",zero,", 1))
    (tmp_path / "text.meta.json").write_text(
        json.dumps({k: v for k, v in data.items() if k != "inverters"})
    )
    with pytest.raises(ValueError, match="`path`.*not a number"):
        ng.read_settings(tmp_path / "text.csv")
    data["inverters"] = [r for r in data["inverters"] if r["der_index"] != 2]
    (tmp_path / "gap.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="`path`.*does not list DERs"):
        ng.read_settings(tmp_path / "gap.json")


def test_a_saved_network_with_absolute_controllers_loads_back():
    """`pandapower.to_json` of a network with the exported `AbsoluteDERController`s loads
    back with them, and so does one saved before the class moved (its old module path,
    `neogrid_jax._vvc`; fails where that path is gone)."""
    import pandapower as pp

    net = _scaled_net()
    feeder = ng.sgen_feeder(net, name="scaled")
    ng.to_pandapower(net, feeder, ng.ieee1547_default(feeder), absolute_tolerance=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = pp.to_json(net)
        old = text.replace("neogrid_jax._grids.pandapower_control", "neogrid_jax._vvc")
        for saved in (text, old):
            back = pp.from_json_string(saved)
            assert [type(c).__name__ for c in back.controller.object] == [
                "AbsoluteDERController"
            ] * feeder.n_der
