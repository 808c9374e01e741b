"""SimBench grids and pandapower time series, on the 14-bus LV grid (loads, PV, storage)."""

import copy
import sys
import warnings

import jax.numpy as jnp
import numpy as np
import pandapower as pp
import pandas as pd
import pytest

import neogrid_jax as ng
from neogrid_jax import internal
from neogrid_jax.internal import simbench_net

LV = "1-LV-rural1--2-sw"


@pytest.fixture(scope="module")
def lv():
    feeder, profiles = ng.simbench(LV)
    return feeder, profiles, simbench_net(LV)


@pytest.fixture(scope="module")
def absolute(lv):
    import simbench as sb

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sb.get_absolute_values(lv[2], profiles_instead_of_study_cases=True)


def _runpp_at(net, absolute, k):
    """pandapower's own power flow with every element set to its profile value at step k."""
    net = copy.deepcopy(net)
    for (element, column), frame in absolute.items():
        if len(frame.columns):
            net[element].loc[frame.columns, column] = frame.iloc[k].to_numpy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, init="auto")
    return net


def test_simbench_lv_grid_and_ders(lv):
    feeder, profiles, net = lv
    assert feeder.name == f"simbench:{LV}" and feeder.n_bus == 14
    assert len(profiles) == 35_136 and profiles.start == "2016-01-01T00:00"
    assert profiles.times()[-1] == np.datetime64("2016-12-31T23:45")
    # one inverter per bus with generators, q_hat = 0.44 x their sn_mva, limits +-q_hat
    cap = net.sgen[net.sgen.in_service].groupby("bus").sn_mva.sum()
    buses = [feeder.bus_names[i] for i in np.asarray(feeder.der_buses)]
    assert sorted(buses) == sorted(int(b) for b in cap.index)
    q_hat = np.asarray(feeder.q_hat)
    np.testing.assert_allclose(q_hat, 0.44 * cap.loc[buses].to_numpy(), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(feeder.q_max), q_hat)
    np.testing.assert_array_equal(np.asarray(feeder.q_min), -q_hat)
    assert len(net.storage) and len(net.sgen) and len(net.load)  # all three kinds aggregate


def test_aggregation_agrees_with_pandapower_runpp(lv, absolute):
    feeder, profiles, net = lv
    rng = np.random.default_rng(0)
    steps = rng.choice(len(profiles), 6, replace=False)
    sol = ng.power_flow(feeder, profiles.p[steps], profiles.q[steps])
    for row, k in enumerate(steps):
        ref = _runpp_at(net, absolute, int(k)).res_bus.vm_pu.loc[list(feeder.bus_names)]
        assert np.max(np.abs(ref.to_numpy() - np.asarray(sol.v[row]))) <= 1e-8


def test_aggregation_applies_scaling_and_in_service(lv, absolute):
    """pandapower's rules: `scaling`, `in_service`, storage charging counted as load."""
    feeder, _, net = lv
    net = copy.deepcopy(net)
    net.load.loc[net.load.index[:5], "scaling"] = 0.7
    net.sgen.loc[net.sgen.index[0], "in_service"] = False
    net.storage.loc[net.storage.index[:2], "scaling"] = 1.3
    net.load.loc[net.load.index[6], "in_service"] = False
    prof = ng.profiles_from_pandapower(net, absolute)
    assert prof.start == "2016-01-01T00:00"  # the frames' index holds no time: the default
    k = int(np.argmax(np.abs(np.asarray(absolute[("storage", "p_mw")]).sum(axis=1))))
    ref_net = _runpp_at(net, absolute, k)
    f = ng.from_pandapower(net)
    v = ng.power_flow(f, prof.p[k], prof.q[k]).v
    ref = ref_net.res_bus.vm_pu.loc[list(f.bus_names)].to_numpy()
    assert np.max(np.abs(ref - np.asarray(v))) <= 1e-8
    # the storage moves the voltages: leaving it out would be a visible error
    no_storage = {key: fr for key, fr in absolute.items() if key[0] != "storage"}
    net2 = copy.deepcopy(net)
    net2.storage = net2.storage.iloc[0:0]
    wrong = ng.profiles_from_pandapower(net2, no_storage)
    v_wrong = ng.power_flow(ng.from_pandapower(net2), wrong.p[k], wrong.q[k]).v
    assert np.max(np.abs(ref - np.asarray(v_wrong))) > 1e-4


def test_week_split_is_disjoint_and_covers_the_year(lv):
    _, profiles, _ = lv
    train, test = profiles.split_weeks()
    a, b = np.asarray(train.step), np.asarray(test.step)
    assert np.intersect1d(a, b).size == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([a, b])), np.arange(len(profiles)))
    assert set(np.unique(test.week()) % 4) == {3} and 3 not in set(np.unique(train.week()) % 4)
    months = test.times().astype("datetime64[M]")
    assert len(np.unique(months)) == 12  # every season is held out somewhere
    assert len(test) == 13 * 7 * 96
    s = train.sample(100, seed=1)
    assert len(np.unique(np.asarray(s.step))) == 100 and np.all(np.diff(np.asarray(s.step)) > 0)
    assert np.array_equal(np.asarray(s.step), np.asarray(train.sample(100, seed=1).step))
    with pytest.raises(ValueError, match="every"):
        profiles.split_weeks(every=1)
    with pytest.raises(ValueError, match="offset"):
        profiles.split_weeks(every=4, offset=4)
    with pytest.raises(ValueError, match="`n`"):
        train.sample(len(train) + 1, seed=0)


def test_profile_dataset_draws_vars_within_limits(lv):
    feeder, profiles, _ = lv
    rows = profiles.sample(50, seed=0)
    d = ng.profile_dataset(feeder, rows, seed=3)
    der = np.asarray(feeder.der_buses)
    q_g = np.asarray(rows.q)[:, der] - np.asarray(d.q)[:, der]
    assert np.all(q_g >= np.asarray(feeder.q_min) - 1e-15)
    assert np.all(q_g <= np.asarray(feeder.q_max) + 1e-15)
    assert np.ptp(q_g) > 0.5 * np.ptp(np.asarray(feeder.q_max) - np.asarray(feeder.q_min))
    others = np.setdiff1d(np.arange(feeder.n_bus), der)
    np.testing.assert_array_equal(np.asarray(d.q)[:, others], np.asarray(rows.q)[:, others])
    v = ng.power_flow(feeder, d.p, d.q).v
    np.testing.assert_array_equal(np.asarray(v), np.asarray(d.v))
    other = ng.ieee33()
    with pytest.raises(ValueError, match="aggregated for"):
        ng.profile_dataset(other, rows)


def test_profiles_save_load_and_digest(lv, tmp_path):
    feeder, profiles, _ = lv
    part = profiles.subset(slice(100, 300))
    part.save(tmp_path / "p.npz")
    back = ng.load_profiles(tmp_path / "p.npz", feeder)
    for a, b in ((part.p, back.p), (part.q, back.q), (part.step, back.step)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert back.start == part.start and np.array_equal(back.times(), part.times())
    # a valid .npz with altered arrays and the old metadata: the digest catches it
    import json

    with np.load(tmp_path / "p.npz") as z:
        meta = json.loads(str(z["__meta__"]))
        np.savez(
            tmp_path / "c.npz",
            __meta__=np.array(json.dumps(meta)),
            p=z["p"] + 1e-9,
            q=z["q"],
            step=z["step"],
        )
    with pytest.raises(ValueError, match="digest"):
        ng.load_profiles(tmp_path / "c.npz")
    with pytest.raises(ValueError, match="made for feeder"):
        ng.load_profiles(tmp_path / "p.npz", ng.ieee33())


def test_bad_element_profiles(lv, absolute):
    _, _, net = lv
    loads = absolute[("load", "p_mw")]
    with pytest.raises(ValueError, match="index mismatch"):
        ng.profiles_from_pandapower(net, {("load", "p_mw"): loads.rename(columns={0: 999})})
    short = dict(absolute)
    short[("sgen", "p_mw")] = absolute[("sgen", "p_mw")].iloc[:100]
    with pytest.raises(ValueError, match="different lengths"):
        ng.profiles_from_pandapower(net, short)
    nan = loads.copy()
    nan.iloc[7, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ng.profiles_from_pandapower(net, {"load.p_mw": nan})
    with pytest.raises(ValueError, match="Unknown profile key"):
        ng.profiles_from_pandapower(net, {("load", "vm_pu"): loads})
    with pytest.raises(ValueError, match="no profile"):
        ng.profiles_from_pandapower(net, {})
    with_gen = copy.deepcopy(net)
    pp.create_gen(with_gen, bus=int(net.load.bus.iloc[0]), p_mw=0.01)
    with pytest.raises(ValueError, match="not supported"):
        ng.profiles_from_pandapower(with_gen, {("gen", "p_mw"): loads.iloc[:, :1]})
    with pytest.raises(ValueError, match="not built from"):
        ng.profiles_from_pandapower(net, absolute, feeder=ng.ieee33())


def test_simbench_net_is_parsed_once_and_copied_per_call():
    """The CSV files are parsed once per process; each caller gets its own deep copy."""
    net, mine = simbench_net(LV), simbench_net(LV)
    mine.load["p_mw"] *= 2
    mine.profiles["load"].iloc[:, 1:] = 0.0
    theirs = simbench_net(LV)
    assert theirs is not mine and theirs.profiles["load"] is not mine.profiles["load"]
    pd.testing.assert_frame_equal(theirs.load, net.load)
    pd.testing.assert_frame_equal(theirs.profiles["load"], net.profiles["load"])


def test_bad_simbench_inputs(lv, monkeypatch):
    _, _, net = lv
    with pytest.raises(ValueError, match="Unknown SimBench code"):
        ng.simbench("1-LV-nowhere--2-sw")
    with pytest.raises(ValueError, match="var_ratio"):
        ng.simbench(LV, var_ratio=-1.0)
    with pytest.raises(ValueError, match="factored"):
        ng.simbench(LV, factored="yes")
    meshed = copy.deepcopy(net)
    a, b = (int(x) for x in net.load.bus.iloc[:2])
    pp.create_line_from_parameters(meshed, a, b, 0.1, 0.2, 0.1, 0.0, 0.3)
    monkeypatch.setattr(internal.simbench, "simbench_net", lambda code: meshed)
    with pytest.raises(ValueError, match="meshed"):
        ng.simbench(LV)
    no_gen = copy.deepcopy(net)
    no_gen.sgen["in_service"] = False
    monkeypatch.setattr(internal.simbench, "simbench_net", lambda code: no_gen)
    with pytest.raises(ValueError, match="no rated in-service static generators"):
        ng.simbench(LV)
    monkeypatch.setitem(sys.modules, "simbench", None)
    with pytest.raises(ImportError, match=r"neogrid-jax\[simbench\]"):
        internal.simbench._import_simbench()


def test_exact_closed_loop_agrees_with_pandapower_der_controller(lv):
    """After the two fixes: no flat start behind the 150-degree transformer, no storage
    counted twice."""
    feeder, profiles, net = lv
    rule = ng.ieee1547_default(feeder)
    v = np.asarray(profiles.p).max(axis=1)
    steps = [int(np.argmin(v)), int(np.argmax(np.asarray(profiles.q).sum(axis=1)))]  # PV peak, ...
    sol = ng.closed_loop(
        "ac", feeder, rule, profiles.p[jnp.asarray(steps)], profiles.q[jnp.asarray(steps)]
    )
    ref = ng.pandapower_loop(
        net, feeder, rule, np.asarray(profiles.p)[steps], np.asarray(profiles.q)[steps]
    ).v
    assert np.max(np.abs(ref - np.asarray(sol.v))) <= 1e-6
    assert float(np.max(sol.v)) > 1.03  # an over-voltage step, where the rule absorbs


def test_profile_start_comes_from_a_time_index(lv, absolute):
    _, _, net = lv
    frame = absolute[("load", "p_mw")].iloc[:96].copy()
    import pandas as pd

    frame.index = pd.date_range("2020-06-01 12:00", periods=96, freq="15min")
    prof = ng.profiles_from_pandapower(net, {"load.p_mw": frame})
    assert prof.start == "2020-06-01T12:00" and len(prof) == 96
    assert prof.times()[1] == np.datetime64("2020-06-01T12:15")
    assert (
        ng.profiles_from_pandapower(net, {"load.p_mw": frame}, start="2021-01-01T00:00").start
        == "2021-01-01T00:00"
    )


def test_bad_profiles_refused_with_the_element_named(lv, absolute):
    _, _, net = lv
    loads = absolute[("load", "p_mw")]
    with pytest.raises(ValueError, match="no rows"):
        ng.profiles_from_pandapower(net, {"load.p_mw": loads.iloc[:0]})
    # an element with a profile at the slack bus: its power would be dropped
    at_slack = copy.deepcopy(net)
    i = int(loads.columns[0])
    at_slack.load.loc[i, "bus"] = int(net.ext_grid.bus.iloc[0])
    with pytest.raises(ValueError, match=rf"net.load` \[{i}\] have profiles but sit at the slack"):
        ng.profiles_from_pandapower(at_slack, {"load.p_mw": loads})
    ng.profiles_from_pandapower(at_slack, {"load.p_mw": loads.drop(columns=[i])})  # no profile
    # an element with a profile at an out-of-service bus (a leaf, so the feeder stays whole)
    dark = copy.deepcopy(net)
    parents = set(net.line.from_bus) | set(net.trafo.hv_bus)
    leaf = next(int(b) for b in net.load.bus if int(b) not in parents)
    dark.bus.loc[leaf, "in_service"] = False
    dark.line = dark.line[(dark.line.to_bus != leaf) & (dark.line.from_bus != leaf)]
    with pytest.raises(ValueError, match="out-of-service buses"):
        ng.profiles_from_pandapower(dark, {"load.p_mw": loads})
    # NaN in an active element's static value or scaling
    for col in ("q_mvar", "scaling"):
        bad = copy.deepcopy(net)
        bad.load.loc[i, col] = np.nan
        with pytest.raises(ValueError, match=rf"net.load.{col}` is NaN or infinite for \[{i}\]"):
            ng.profiles_from_pandapower(bad, {"load.p_mw": loads})
    # Profiles themselves refuse NaN and inf
    prof = ng.profiles_from_pandapower(net, {"load.p_mw": loads})
    with pytest.raises(ValueError, match="NaN or inf"):
        ng.Profiles(
            prof.p.at[3, 1].set(jnp.nan),
            prof.q,
            prof.step,
            900,
            prof.start,
            prof.feeder_name,
            prof.feeder_hash,
        )


def test_held_out_selection_keeps_training_rows_in_training_weeks(lv, tmp_path):
    # The main job's SimBench scenario sets: surrogate and VVC training rows come from
    # training weeks only, every test set from held-out weeks; the hot day is the held-out
    # day with the highest uncontrolled voltage, and a step whose power flow fails is
    # refused rather than taken for it.
    rp = internal.reproduce
    feeder, year, _ = lv
    name = f"simbench:{LV}"
    settings = internal.settings_for(name, 0, True, "year")
    run = rp.Run(
        internal.Target(name, feeder, "", False, False, 0, year, "year"), settings, tmp_path, False
    )
    train, test = year.split_weeks(settings["hold_out_every"], settings["hold_out_offset"])
    sel = rp._select_simbench(run, train, test)
    week = year.week()
    for key in ("train1", "vvc_train"):
        assert np.all(week[sel[key]] % 4 != 3), key
        assert len(np.unique(sel[key])) == len(sel[key]) > 0
    for key in ("test1", "vvo", "vvc_test"):
        assert np.all(week[sel[key]] % 4 == 3), key
    vmax = np.max(np.asarray(ng.power_flow(feeder, test.p, test.q).v), axis=1)
    assert int(sel["hot_day"][0]) == int(test.day()[np.argmax(vmax)])
    broken = np.asarray(year.p).copy()
    step = int(np.asarray(test.step)[100])
    broken[step] *= 200.0  # far beyond voltage collapse
    bad_year = ng.Profiles(
        jnp.asarray(broken), year.q, year.step, 900, year.start, year.feeder_name, year.feeder_hash
    )
    train, test = bad_year.split_weeks()
    with pytest.raises(
        ng.SolveError, match=rf"held-out quarter-hours does not converge \(steps \[{step}\]"
    ):
        rp._select_simbench(run, train, test)


def _table(absolute, rows=200):
    return {k: f.iloc[:rows] for k, f in absolute.items() if len(f.columns)}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_profile_table_round_trip(lv, absolute, tmp_path, suffix):
    """A profile table (time column, `element.quantity.index` columns) gives the same
    profiles as the frames it was written from, to the bit."""
    feeder, profiles, net = lv
    path = ng.save_profile_table(
        _table(absolute), tmp_path / f"year{suffix}", start="2016-01-01T00:00", step_seconds=900
    )
    year = ng.profiles_from_pandapower(net, path, feeder=feeder)
    assert year.start == "2016-01-01T00:00" and year.step_seconds == 900 and len(year) == 200
    np.testing.assert_array_equal(np.asarray(year.p), np.asarray(profiles.p[:200]))
    np.testing.assert_array_equal(np.asarray(year.q), np.asarray(profiles.q[:200]))
    frames, start, step = ng.read_profile_table(path)
    assert step == 900 and start == "2016-01-01T00:00"
    assert set(frames[("sgen", "p_mw")].columns) == set(net.sgen.index)


def test_bad_profile_tables(lv, absolute, tmp_path):
    import pandas as pd

    feeder, _, net = lv
    path = ng.save_profile_table(_table(absolute, 20), tmp_path / "ok.csv")
    good = pd.read_csv(path)

    def refused(frame, match, name="bad.csv"):
        frame.to_csv(tmp_path / name, index=False)
        with pytest.raises(ValueError, match=match):
            ng.profiles_from_pandapower(net, tmp_path / name, feeder=feeder)

    refused(good.rename(columns={"load.p_mw.0": "load.p_mw.9999"}), "not indices of net.load")
    refused(good.rename(columns={"load.p_mw.0": "load_p_mw_0"}), "<element>.<quantity>.<index>")
    refused(good.drop(columns="time"), "no 'time' column")
    dup = good.copy()
    dup.loc[5, "time"] = dup.loc[4, "time"]
    refused(dup, "duplicate time stamp")
    gap = good.drop(index=7)
    refused(gap, "gap or jump at row 7")
    nan = good.copy()
    nan.loc[3, "load.q_mvar.1"] = np.nan
    refused(nan, "NaN")
    text = good.astype({"load.p_mw.2": object})
    text.loc[2, "load.p_mw.2"] = "n/a"
    refused(text, "NaN")
    inf = good.copy()
    inf.loc[4, "sgen.p_mw.0"] = np.inf
    refused(inf, "NaN or infinite")
    refused(good.assign(time="yesterday"), "ISO 8601")
    # two columns for one element (`load.p_mw.3` and `load.p_mw.03`): one would replace
    # the other without a word
    twice = good.assign(**{"load.p_mw.03": good["load.p_mw.3"] * 2})
    refused(twice, "two columns for load 3's p_mw")
    with pytest.raises(ValueError, match="no profile table"):
        ng.profiles_from_pandapower(net, tmp_path / "missing.csv", feeder=feeder)
    with pytest.raises(ValueError, match=".csv or .parquet"):
        ng.profiles_from_pandapower(net, tmp_path / "year.xlsx", feeder=feeder)


def test_pandapower_path_feeder_and_its_bad_inputs(lv, tmp_path):
    feeder, _, net = lv
    pp.to_json(net, str(tmp_path / "net.json"))
    grid = ng.grid_by_name(f"pandapower:{tmp_path / 'net.json'}")
    assert grid.profiles is None and grid.feeder.n_der == feeder.n_der
    np.testing.assert_array_equal(np.asarray(grid.feeder.q_hat), np.asarray(feeder.q_hat))
    with pytest.raises(ValueError, match="no pandapower network file"):
        ng.grid_by_name(f"pandapower:{tmp_path / 'nowhere.json'}")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a pandapower network"):
        ng.grid_by_name(f"pandapower:{tmp_path / 'junk.json'}")
    with pytest.raises(ValueError, match="`profiles` goes with"):
        ng.grid_by_name("ieee33", profiles=tmp_path / "year.csv")


def test_factored_year_is_the_dense_aggregation(lv, tmp_path):
    """`simbench(..., factored=True)`: each relative profile per step and its share at
    every bus, against the dense aggregation of `get_absolute_values` (to 1e-12 of the
    largest load); subsets and windows keep the factors and give the same rows."""
    feeder, dense, _ = lv
    _, year = ng.simbench(LV, factored=True)
    assert dense.factors is None and year.factors is not None
    k = year.factors.basis.shape[1]
    assert year.factors.p_weights.shape == (k, feeder.n_bus) and k < 40  # low rank
    scale = float(np.abs(np.asarray(dense.p)).max())
    for a, b in ((year.p, dense.p), (year.q, dense.q)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale)
    assert (len(year), year.n_bus, year.start) == (len(dense), dense.n_bus, dense.start)
    train, test = year.split_weeks()
    assert train.factors is not None and test.factors is not None
    window = year.window(96 * 100, 96 * 101)
    assert window.factors is not None and len(window) == 96
    np.testing.assert_allclose(
        np.asarray(window.p), np.asarray(dense.p[9600:9696]), rtol=0, atol=1e-12 * scale
    )
    year.subset(slice(0, 500)).save(tmp_path / "f.npz")
    back = ng.load_profiles(tmp_path / "f.npz", feeder)
    assert back.factors is not None
    np.testing.assert_array_equal(np.asarray(back.p), np.asarray(year.p[:500]))
    for start, stop in ((-1, 5), (10, 10), (0, len(year) + 1)):
        with pytest.raises(ValueError, match="window"):
            year.window(start, stop)
    # pandapower's rules in the factored form too: scaling, in_service, storage as load
    net = copy.deepcopy(lv[2])
    net.load.loc[net.load.index[:5], "scaling"] = 0.7
    net.sgen.loc[net.sgen.index[0], "in_service"] = False
    net.storage.loc[net.storage.index[:2], "scaling"] = 1.3
    net.load.loc[net.load.index[6], "in_service"] = False
    f = ng.from_pandapower(net)
    factors = internal.simbench.factored_year(
        net, f, internal.pandapower.pandapower_bus_map(net, f)
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import simbench as sb

        ref = ng.profiles_from_pandapower(net, sb.get_absolute_values(net, True), feeder=f)
    for a, b in (
        (factors.basis @ factors.p_weights, ref.p),
        (factors.basis @ factors.q_weights, ref.q),
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale)
    with pytest.raises(ValueError, match="factors"):
        ng.Profiles(None, None, year.step, 900, year.start, feeder.name, feeder.fingerprint())
    with pytest.raises(ValueError, match="agree"):
        ng.ProfileFactors(year.factors.basis, year.factors.p_weights[:, :3], year.factors.q_weights)


def test_save_profile_table_writes_only_what_it_reads_back(lv, absolute, tmp_path):
    """Sub-minute steps and a start with seconds keep their seconds (they were cut to
    duplicate or shifted stamps); a step of 0 or -900 s, a start that does not parse,
    or a frame naming one element twice is refused, and no file is written."""
    feeder, profiles, net = lv
    frames = _table(absolute, 6)
    for start, step in (
        ("2016-01-01T00:00:30", 900),
        ("2016-01-01T00:00", 30),
        ("2016-03-01T12:00:15", 45),
    ):
        path = ng.save_profile_table(frames, tmp_path / "s.csv", start=start, step_seconds=step)
        back, back_start, back_step = ng.read_profile_table(path)
        assert back_step == step and np.datetime64(back_start) == np.datetime64(start)
        year = ng.profiles_from_pandapower(net, path, feeder=feeder)
        times = np.datetime64(start, "s") + np.arange(6) * np.timedelta64(step, "s")
        np.testing.assert_array_equal(year.times(), times)
        np.testing.assert_array_equal(np.asarray(year.p), np.asarray(profiles.p[:6]))
    for kw, match in (
        ({"step_seconds": 0}, "step_seconds"),
        ({"step_seconds": -900}, "step_seconds"),
        ({"step_seconds": 1.5}, "step_seconds"),
        ({"start": "soon"}, "ISO 8601"),
    ):
        with pytest.raises(ValueError, match=match):
            ng.save_profile_table(frames, tmp_path / "bad.csv", **kw)
        assert not (tmp_path / "bad.csv").exists()
    load = frames[("load", "p_mw")]
    twice = {("load", "p_mw"): pd.concat([load, load.iloc[:, :1].set_axis(["0"], axis=1)], axis=1)}
    with pytest.raises(ValueError, match="column '0'"):
        ng.save_profile_table(twice, tmp_path / "bad.csv")
    assert not (tmp_path / "bad.csv").exists()


def test_zero_rated_idle_sgens_are_no_der_sites(caplog):
    """A static generator rated zero that produces nothing (a placeholder, as one whole
    SimBench MV+LV grid has) is left out with one logged line naming it, where it made the
    whole grid unusable; one rated zero, NaN or negative that produces is refused by
    name; `der_buses` / `q_hat` choose the sites and ratings where the data is poor."""
    import logging

    net = pp.create_empty_network()
    b = [pp.create_bus(net, vn_kv=0.4) for _ in range(4)]
    pp.create_ext_grid(net, b[0])
    for f, t in ((0, 1), (1, 2), (2, 3)):
        pp.create_line_from_parameters(
            net,
            b[f],
            b[t],
            length_km=0.1,
            r_ohm_per_km=0.2,
            x_ohm_per_km=0.08,
            c_nf_per_km=0.0,
            max_i_ka=0.4,
        )
    pp.create_load(net, b[3], p_mw=0.02, q_mvar=0.005)
    pp.create_sgen(net, b[2], p_mw=0.01, sn_mva=0.02)
    idle = pp.create_sgen(net, b[3], p_mw=0.0, sn_mva=0.0, name="placeholder")
    with caplog.at_level(logging.WARNING, logger="neogrid_jax"):
        feeder = ng.sgen_feeder(net, name="idle")
    assert feeder.n_der == 1 and feeder.bus_names[int(feeder.der_buses[0])] == b[2]
    lines = [r.getMessage() for r in caplog.records if "left out" in r.getMessage()]
    assert len(lines) == 1 and f"[{idle}]" in lines[0]
    assert internal.der_limits.idle_sgens(net) == [idle]
    for sn, p in ((0.0, 0.01), (np.nan, 0.01), (-0.02, 0.01)):
        bad = copy.deepcopy(net)
        bad.sgen.loc[idle, ["sn_mva", "p_mw"]] = (sn, p)
        with pytest.raises(ValueError, match=rf"sgen \[{idle}\]"):
            ng.sgen_feeder(bad, name="bad")
    # the sites and ratings chosen by hand: a site without generators needs its q_hat
    chosen = ng.sgen_feeder(net, name="chosen", der_buses=[b[2], b[3]], q_hat=[0.01, 0.004])
    np.testing.assert_array_equal(np.asarray(chosen.q_hat), [0.01, 0.004])
    assert [chosen.bus_names[int(i)] for i in np.asarray(chosen.der_buses)] == [b[2], b[3]]
    with pytest.raises(ValueError, match="give `q_hat`"):
        ng.sgen_feeder(net, name="chosen", der_buses=[b[2], b[3]])
    with pytest.raises(ValueError, match="`q_hat`"):
        ng.sgen_feeder(net, name="chosen", der_buses=[b[2]], q_hat=-1.0)
    with pytest.raises(ValueError, match=r"`q_hat` must be one value or one per DER site \(2\)"):
        ng.sgen_feeder(net, name="chosen", der_buses=[b[2], b[3]], q_hat=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="`der_buses`"):
        ng.sgen_feeder(net, name="chosen", der_buses=[9999], q_hat=1.0)


def test_an_empty_storage_frame_changes_nothing(lv, absolute):
    """simbench's scenario-0 grids have no storage, and `get_absolute_values` gives a
    (0, 0) storage frame: it carries nothing, so the year is the one without it, to the bit
    (it refused all 32 scenario-0 radial grids: "has no rows"). A frame with elements but
    no rows is still refused."""
    feeder, profiles, net = lv
    frames = {k: f.iloc[:50] for k, f in absolute.items() if len(f.columns) and k[0] != "storage"}
    empty = {**frames, ("storage", "p_mw"): pd.DataFrame()}  # the storage keeps its statics
    a = ng.profiles_from_pandapower(net, frames, feeder=feeder)
    b = ng.profiles_from_pandapower(net, empty, feeder=feeder)
    np.testing.assert_array_equal(np.asarray(a.p), np.asarray(b.p))
    np.testing.assert_array_equal(np.asarray(a.q), np.asarray(b.q))
    rowless = {**frames, ("load", "q_mvar"): frames[("load", "q_mvar")].iloc[:0]}
    with pytest.raises(ValueError, match="no rows"):
        ng.profiles_from_pandapower(net, rowless, feeder=feeder)
