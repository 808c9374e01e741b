import csv
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import neogrid_jax as ng
from neogrid_jax import internal
from neogrid_jax.internal import main

PNGS = (
    "voltage_profile.png",
    "vvc_rules.png",
    "nn_parity.png",
    "nn_training.png",
    "vvc_training.png",
    "settings_curves.png",
    "tree_partition.png",
)


def _numbers(results):
    """The tables without their wall-clock columns (solve times)."""
    tables = json.loads(json.dumps(results["tables"]))
    for table in tables.values():
        for row in table["rows"]:
            for col in [c for c in row if "solve (s)" in c]:
                del row[col]
    return json.dumps(tables, sort_keys=True)


# The end-to-end and CIGRE MV tests' settings on top of --quick's: fewer VVC epochs (20
# by default) and VVO scenarios (4), for the suite's time; the resumed, cached and clean
# runs all use them.
# The networks train for fewer steps too (measured on IEEE 33 at these settings: tree
# 7.9e-08, dense 8.1e-07, least squares 9.1e-07; on CIGRE MV 6.1e-07, 3.2e-06, 6.2e-06).
E2E_SETTINGS = {"vvc_epochs": 2, "vvo_scenarios": 2, "tree_steps": 300, "mlp_steps": 500}


def _with_settings(monkeypatch, extra):
    """The job's settings with `extra` on top, for the rest of the test."""
    real = internal.reproduce.settings_for
    monkeypatch.setattr(
        internal.reproduce, "settings_for", lambda *a, **k: {**real(*a, **k), **extra}
    )


# A `neogrid` process that SIGKILLs itself right after its n-th atomic file write (with
# the end-to-end test's settings).
KILLER = """
import json, os, signal, sys
from neogrid_jax import internal
io = internal.io
limit, writes, honest = int(sys.argv[1]), [0], io.atomic_write_bytes
real = internal.reproduce.settings_for
extra = json.loads(os.environ["NEOGRID_TEST_SETTINGS"])
internal.reproduce.settings_for = lambda *a, **k: {**real(*a, **k), **extra}
def write(path, data):
    out = honest(path, data)
    writes[0] += 1
    if writes[0] == limit:
        os.kill(os.getpid(), signal.SIGKILL)
    return out
io.atomic_write_bytes = write
sys.exit(internal.main(sys.argv[2:]))
"""


def _killed_runs(out, kills):
    """`reproduce --quick` into `out`, SIGKILLed after the given numbers of file writes,
    each run resuming the last; returns the last run's log. The runs share this test
    session's persistent compilation cache (the same executables, so the same numbers,
    compiled once, and reused by the in-process runs that follow)."""
    import signal
    import subprocess
    import sys

    args = ["reproduce", "--quick", "--out", str(out), "--no-progress"]
    # This process's CPU device count (the stage cache keys on it; the command would
    # otherwise take one device per core).
    env = dict(
        os.environ,
        JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        NEOGRID_TEST_SETTINGS=json.dumps(E2E_SETTINGS),
        JAX_NUM_CPU_DEVICES=str(jax.local_device_count()),
    )
    for k in kills:
        proc = subprocess.run(
            [sys.executable, "-c", KILLER, str(k), *args], capture_output=True, text=True, env=env
        )
        assert proc.returncode == -signal.SIGKILL, (k, proc.stderr[-2000:])
        assert not (out / "results.json").exists()
    return proc.stdout


def _stage_records(out, names=("data", "surrogates")):
    """Each stage's cache key and the digests of the files it wrote."""
    records = {name: json.loads((out / f"stage_{name}.json").read_text()) for name in names}
    return {name: (r["key"], r["files"]) for name, r in records.items()}


def test_reproduce_quick_end_to_end(tmp_path, capsys, monkeypatch):
    # Killed runs first (in a folder of their own): after dataset1.npz but before
    # dataset2.npz; then, recomputing the data stage (dataset 1, dataset 2, its record),
    # after two of the three surrogate models; then, reusing the data stage, right after
    # the surrogates stage's record (its four models and the record: five writes). The
    # resumed stages must have written the clean run's bytes, under the clean run's cache
    # keys: every later stage's key chains those, so the later stages are the clean run's.
    _with_settings(monkeypatch, E2E_SETTINGS)
    last = _killed_runs(tmp_path / "killed", kills=(1, 5, 5))
    assert "[data] reused from cache" in last, last
    assert not (tmp_path / "killed" / "stage_vvo.json").exists()  # stopped at the boundary
    out = tmp_path / "run"
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    first = time.perf_counter() - t0
    res = json.loads((out / "results.json").read_text())
    t1, t2, t3 = (
        {r["model"]: {c: v for c, v in r.items() if c != "model"} for r in res["tables"][k]["rows"]}
        for k in ("table1", "table2", "table3")
    )
    for table in (t1, t2, t3):
        for row in table.values():
            assert all(np.isfinite(v) for v in row.values())
    mse = {k: v["voltage MSE (p.u.^2)"] for k, v in t1.items()}
    assert min(mse, key=mse.get) == "NEO-Grid (NN, tree)"  # the topology-aware network
    assert mse["NEO-Grid (NN, tree)"] < mse["NEO-Grid (NN, dense)"]
    for table in (t2, t3):
        mean = {k: v["mean |v-1| (%)"] for k, v in table.items()}
        assert max(mean, key=mean.get) == "No correction"
    for name in PNGS:
        with Image.open(out / name) as im:
            im.verify()
    report = (out / "report.md").read_text()
    assert "Table 3" in report and "## Inverter settings" in report
    for key in (
        "tree",
        "nn",
        "ls",
        "lin",
        "ac",
        "default",
    ):  # every rule's settings, one row per DER
        rows = (out / "settings" / f"settings_{key}.csv").read_text().splitlines()
        assert len(rows) == 1 + res["feeder"]["n_der"]
    nn = ng.load_model(out / "rule_nn.npz")
    with open(out / "settings" / "settings_nn.csv") as fh:
        row0 = next(csv.DictReader(fh))
    assert float(row0["V1_pu"]) == float(nn.v_ref[0] - nn.sigma[0])
    assert _stage_records(tmp_path / "killed") == _stage_records(out)

    # a second run reuses the cache: much faster, identical numbers
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    second = time.perf_counter() - t0
    again = json.loads((out / "results.json").read_text())
    assert all(again["cached"].values())
    assert _numbers(again) == _numbers(res)
    assert second < 0.5 * first

    # a valid .npz with altered arrays and the old metadata is caught by the stage's file
    # digest, so the stage is recomputed, not trusted, to the same numbers (the run is
    # interrupted in the next stage: resuming is the killed runs' part above)
    rp = internal.reproduce

    path = out / "vvo.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    clean = arrays["v_0"].copy()
    arrays["v_0"] = arrays["v_0"] + 1e-9
    np.savez(path, **arrays)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    capsys.readouterr()
    with monkeypatch.context() as m:
        m.setattr(rp, "train_vvc", interrupt)
        assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 130
    assert "vvo.npz does not match its digest" in capsys.readouterr().out
    assert (out / "stage_vvo.json").exists() and not (out / "stage_vvc.json").exists()
    with np.load(path) as z:
        np.testing.assert_array_equal(z["v_0"], clean)

    # resumed to the end: the VVC stage and the report run on the data, models and VVO
    # results loaded from the cache, and give the clean run's tables
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    resumed = json.loads((out / "results.json").read_text())
    assert resumed["cached"] == {"data": True, "surrogates": True, "vvo": True, "vvc": False}
    assert _numbers(resumed) == _numbers(res)


def test_stage_cache_trusts_only_intact_records_and_files(tmp_path):
    from neogrid_jax.internal import StageCache, atomic_savez, read_npz

    lines = []
    calls = []

    def run_stages(settings):
        cache = StageCache(tmp_path, settings, False, lines.append)
        for name in ("a", "b"):

            def compute(name=name):
                calls.append(name)
                atomic_savez(tmp_path / f"{name}.npz", {"n": name}, x=np.arange(3.0))
                return dict(summary=f"stage {name}", files=[f"{name}.npz"]), name

            def load(record, name=name):
                return read_npz(tmp_path / f"{name}.npz", "stage")[0]["n"]

            cache.run(name, compute, load)
        return cache

    assert run_stages({"s": 1}).cached == {"a": False, "b": False}
    assert run_stages({"s": 1}).cached == {"a": True, "b": True} and calls == ["a", "b"]
    # an edited record is refused, and every later stage is recomputed with it
    rec = json.loads((tmp_path / "stage_a.json").read_text())
    rec["summary"] = "edited"
    (tmp_path / "stage_a.json").write_text(json.dumps(rec))
    assert run_stages({"s": 1}).cached == {"a": False, "b": False}
    assert any("edited or corrupted" in ln for ln in lines)
    # a valid file with other arrays is refused by its digest
    np.savez(tmp_path / "b.npz", __meta__=np.array(json.dumps({"n": "b"})), x=np.arange(3.0) + 1)
    assert run_stages({"s": 1}).cached == {"a": True, "b": False}
    assert any("b.npz does not match its digest" in ln for ln in lines)
    # other settings: a different key for every stage
    assert run_stages({"s": 2}).cached == {"a": False, "b": False}


def test_reproduce_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--feeder", "nowhere", "--out", str(tmp_path)]) == 2
    assert "unknown feeder" in capsys.readouterr().err.lower()
    if os.geteuid() == 0:
        blocker = tmp_path / "file"
        blocker.write_text("x")
        target = blocker / "sub"  # a path below a regular file can never be created
    else:  # pragma: no cover
        target = tmp_path / "ro"
        target.mkdir(mode=0o500)
    assert main(["reproduce", "--quick", "--out", str(target)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_reproduce_quick_cigre_mv(tmp_path, monkeypatch):
    _with_settings(monkeypatch, E2E_SETTINGS)
    out = tmp_path / "mv"
    assert (
        main(["reproduce", "--feeder", "cigre-mv", "--quick", "--out", str(out), "--no-progress"])
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert res["feeder"]["name"] == "cigre-mv" and res["feeder"]["n_der"] == 11
    assert res["feeder"]["der_buses"] == [3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14]
    tables = {
        k: {r["model"]: r for r in res["tables"][k]["rows"]} for k in ("table1", "table2", "table3")
    }
    mse = {k: v["voltage MSE (p.u.^2)"] for k, v in tables["table1"].items()}
    assert mse["NEO-Grid (NN, tree)"] < mse["Linear Regression (LS)"] < mse["LinDistFlow"]
    assert mse["NEO-Grid (NN, dense)"] < mse["Linear Regression (LS)"]
    for k in ("table2", "table3"):
        mean = {m: r["mean |v-1| (%)"] for m, r in tables[k].items()}
        assert max(mean, key=mean.get) == "No correction"
        assert all(np.isfinite(v) for v in mean.values())
    report = (out / "report.md").read_text()
    assert "paper" not in report.split("## Table 1")[1].split("## Settings")[0].lower()
    assert "DERs at pandapower buses 3, 4, 5" in report
    for name in PNGS:
        with Image.open(out / name) as im:
            im.verify()


def test_reproduce_quick_simbench_lv(tmp_path, capfd, monkeypatch):
    # The year stays factored, as an MV+LV grid's does, and no stage builds its dense
    # (T, N) arrays: only windows of it (training rows, held-out weeks, days).
    monkeypatch.setattr(internal.simbench, "DENSE_MAX_BYTES", 0)
    full = []
    for name in ("p", "q"):
        dense = getattr(ng.Profiles, name)

        def guarded(self, dense=dense):
            if self.factors is not None and len(self) == 35136:
                full.append(len(self))
            return dense.fget(self)

        monkeypatch.setattr(ng.Profiles, name, property(guarded))
    # Smaller than --quick's (the suite's time): the same stages, and Table 3 still on the
    # whole held-out year.
    _with_settings(
        monkeypatch,
        dict(
            n_train_steps=1000,
            mlp_steps=300,
            tree_steps=300,
            vvo_hot_steps=4,
            vvo_random_steps=4,
            vvc_epochs=2,
        ),
    )
    out = tmp_path / "lv"
    assert (
        main(["reproduce", "--feeder", "simbench:1-LV-rural1--2-sw", "--quick", "--out", str(out)])
        == 0
    )
    assert not full, "a stage built the dense year"
    monkeypatch.undo()
    assert internal.spec.resolve_target("simbench:1-LV-rural1--2-sw").profiles.factors is None
    log = capfd.readouterr()
    assert "Running HiGHS" not in log.out + log.err  # no solver banner, no progress redraws
    assert "\r" not in log.out + log.err and len((log.out + log.err).splitlines()) <= 60
    res = json.loads((out / "results.json").read_text())
    assert res["feeder"]["name"] == "simbench:1-LV-rural1--2-sw" and res["feeder"]["n_der"] == 8
    t2 = {r["model"]: r for r in res["tables"]["table2"]["rows"]}
    t3 = {r["model"]: r for r in res["tables"]["table3"]["rows"]}
    assert set(t3) >= {"IEEE 1547 default (initial weights)", "Exact AC (reference)"}
    for table in (t2, t3):
        for row in table.values():
            assert all(np.isfinite(v) for k, v in row.items() if k != "model")
        assert table["No correction"]["max v (p.u.)"] > 1.05  # real PV over-voltage
    # every held-out quarter-hour is evaluated in Table 3 (13 weeks)
    assert (
        res["settings"]["hold_out_every"] == 4
        and "8736 quarter-hours" in (out / "stage_data.json").read_text()
    )
    for name in PNGS + ("voltage_duration.png", "held_out_week.png"):
        with Image.open(out / name) as im:
            im.verify()
    report = (out / "report.md").read_text()
    assert (
        "Order by the reported mean |v-1|" in report
        and "paper" not in report.split("## Settings")[0]
    )

    # The same grid as a utility brings it: the network saved by pandapower.to_json and
    # its year as a profile table give the job the same feeder and year, to the bit (the
    # whole job on both, tables compared: `python benchmarks/field_check.py --only
    # roundtrip`). The table is Parquet: the year as CSV takes 8.8 s to write and read
    # against 2.4 s, and test_profiles.py checks CSV tables to the bit.
    import pandapower as pp
    import simbench as sb

    net = internal.simbench_net("1-LV-rural1--2-sw")
    absolute = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
    pp.to_json(net, str(tmp_path / "net.json"))
    ng.save_profile_table(
        absolute, tmp_path / "year.parquet", start="2016-01-01T00:00", step_seconds=900
    )
    mine = internal.spec.resolve_target(
        f"pandapower:{tmp_path / 'net.json'}", tmp_path / "year.parquet"
    )
    theirs = internal.spec.resolve_target("simbench:1-LV-rural1--2-sw")
    assert mine.recipe == theirs.recipe == "year"
    for a, b in zip(jax.tree.leaves(mine.feeder), jax.tree.leaves(theirs.feeder)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for field in ("bus_names", "order", "levels", "base_mva"):
        assert getattr(mine.feeder, field) == getattr(theirs.feeder, field)
    for field in ("p", "q", "step"):
        np.testing.assert_array_equal(
            np.asarray(getattr(mine.profiles, field)), np.asarray(getattr(theirs.profiles, field))
        )
    assert (mine.profiles.start, mine.profiles.step_seconds) == (
        theirs.profiles.start,
        theirs.profiles.step_seconds,
    )


def test_reproduce_multiphase_on_the_circuits_own_year(tmp_path, monkeypatch):
    """A circuit with its own load shape (IEEE 13 with a synthetic yearly shape, through
    `opendss:PATH`) runs on its year: held-out weeks, the loads scaled with their own
    OpenDSS models in every exact power flow of the three tables (settings smaller than
    --quick: the suite's time is the limit). The random-snapshot recipe of multiphase
    feeders is the paper recipe's code with `multiphase_dataset` (tests/test_data.py,
    test_multiphase_pipeline.py)."""
    hours = np.arange(840)  # five weeks: the fourth is held out
    shape = 0.6 + 0.3 * np.sin(2 * np.pi * hours / 24) + 0.1 * np.cos(2 * np.pi * hours / 840)
    np.savetxt(tmp_path / "shape.txt", shape, fmt="%.6f")
    pv = np.clip(np.sin(np.pi * (np.arange(24) - 6) / 12), 0, None)
    master = tmp_path / "year13.dss"
    master.write_text(
        f'redirect "{ng.circuit_path("ieee13")}"\n'
        f"New Loadshape.year npts=840 interval=1 mult=(file={tmp_path / 'shape.txt'})\n"
        "Batchedit Load..* yearly=year\n"
        f"New Loadshape.pvshape npts=24 interval=1 mult=[{' '.join(f'{x:.6f}' for x in pv)}]\n"
    )
    feeder = ng.from_opendss(master)
    year = ng.profiles_from_opendss(feeder, master)  # the PV on the circuit's `pvshape`
    assert len(year) == 840
    np.testing.assert_allclose(
        np.asarray(year.load_scale), np.repeat(shape[:, None], 15, 1), atol=5e-7
    )
    assert float(-np.asarray(year.p)[12, np.asarray(feeder.der_port)].sum()) > 0  # sun at noon
    small = dict(
        n_train_steps=400,
        n_test_steps=100,
        vvo_hot_steps=2,
        vvo_random_steps=1,
        vvc_train_steps=16,
        vvc_epochs=1,
        vvc_batch=8,
        mlp_steps=300,
        tree_steps=300,
        tree_hidden=16,
    )
    _with_settings(monkeypatch, small)
    out = tmp_path / "out"
    assert (
        main(
            [
                "reproduce",
                "--feeder",
                f"opendss:{master}",
                "--quick",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["hold_out_every"] == 4  # the year recipe
    # the whole job on a multiphase feeder: per-port datasets on the unbalanced power flow,
    # per-phase surrogates, the NN MILP and the LPs of Table 2, DEQ-trained rules
    f = res["feeder"]
    assert f["multiphase"] and f["n_bus"] == 41 and f["n_der"] == 17
    tables = {
        k: {r["model"]: r for r in res["tables"][k]["rows"]} for k in ("table1", "table2", "table3")
    }
    assert set(tables["table1"]) == {
        "Linear (fixed point)",
        "Linear Regression (LS)",
        "NEO-Grid (NN, dense)",
        "NEO-Grid (NN, tree)",
    }
    for label in ("NEO-Grid (NN, dense)", "NEO-Grid (NN, tree)"):
        assert res["vvo_fallbacks"][label] == 0
        assert res["vvo_binaries"][label]["interval"] >= res["vvo_binaries"][label]["solved"]
    for k in ("table2", "table3"):
        mean = {m: r["mean |v-1| (%)"] for m, r in tables[k].items()}
        assert max(mean, key=mean.get) == "No correction"
    assert all(v >= -1e-6 for v in res["vvo_gap_to_reference_pct"].values())
    report = (out / "report.md").read_text()
    assert "DERs at ports 634.1, 634.2, 634.3, 671.1" in report and "unbalanced" in report
    for name in PNGS + ("voltage_duration.png", "held_out_week.png"):
        with Image.open(out / name) as im:
            im.verify()
    assert (
        "the circuit's own year (840 hours): every load follows one load shape"
        in (out / "report.md").read_text()
    )
    # settings/: next to each rule's table its OpenDSS script, one curve and InvControl per
    # inverter, the curve's points those of the table's row
    tables_csv = sorted((out / "settings").glob("settings_*.csv"))
    assert len(tables_csv) >= 2
    for path in tables_csv:
        key = path.stem[len("settings_") :]
        script = (out / "settings" / f"invcontrol_{key}.dss").read_text()
        assert script.count("New InvControl.") == feeder.n_der
        assert script.count("New XYCurve.") == feeder.n_der
        with open(path) as fh:
            rows = list(csv.DictReader(fh))
        assert [r["site"] for r in rows] == list(feeder.der_names)
        for r in rows:
            name = "ng_" + r["site"].replace(".", "_")
            line = next(
                ln for ln in script.splitlines() if ln.startswith(f"New XYCurve.{name}_vv ")
            )
            xs = [float(x) for x in line.split("Xarray=[")[1].rstrip("]").split()]
            assert xs[1:5] == [float(r[f"V{k}_pu"]) for k in range(1, 5)], (key, name)
            assert f"New InvControl.{name} DERList=[PVSystem.{name}]" in script
    for key in ("table2", "table3"):
        rows = {r["model"]: r for r in res["tables"][key]["rows"]}
        assert all(np.isfinite(v) for r in rows.values() for k, v in r.items() if k != "model")
    # Table 3's "No correction" row is the exact power flow at the held-out hours, with the
    # loads scaled (not the constant-power equivalent at nominal voltage)
    _, test = year.split_weeks()
    held = ng.exact_power_flow(feeder, test.p, test.q, load_scale=test.load_scale)
    flat = ng.exact_power_flow(feeder, test.p, test.q)
    mean = lambda v: 100 * float(np.mean(np.abs(np.asarray(v) - 1)))  # noqa: E731
    none = {r["model"]: r for r in res["tables"]["table3"]["rows"]}["No correction"]
    assert abs(none["mean |v-1| (%)"] - mean(held.v)) < 1e-9
    assert abs(mean(flat.v) - mean(held.v)) > 1e-4  # the models matter at these scalings
    with pytest.raises(ValueError, match="no yearly or daily load shape"):
        ng.grid_by_name("ieee13", source="year")
    assert ng.grid_by_name(f"opendss:{master}", source="random").recipe == "multiphase"


def _fake_stages(monkeypatch, content):
    """Stand-in stages that write one small file each (their text from `content`) and record
    which stages ran, so that the cache keys can be exercised in seconds."""
    from neogrid_jax.internal import atomic_write_text

    reporting, rp = internal.reporting, internal.reproduce

    calls = []

    def stage(name, value=None):
        def compute(run, *args):
            calls.append(name)
            atomic_write_text(run.out / f"{name}.txt", content.get(name, name))
            return dict(summary=name, files=[f"{name}.txt"]), value

        def load(run, record):
            return value

        return compute, load

    scenarios = rp.StageData(None, None, None, None, None, "")  # the job drops train1
    for name, (compute, load) in {
        ("_data_paper", "_load_paper"): stage("data", scenarios),
        ("_data_simbench", "_load_simbench"): stage("data", scenarios),
        ("_surrogates", "_load_surrogates"): stage("surrogates"),
        ("_vvo", "_load_vvo"): stage("vvo"),
        ("_vvc", "_load_vvc"): stage("vvc", (None, None)),
    }.items():
        monkeypatch.setattr(rp, name[0], compute)
        monkeypatch.setattr(rp, name[1], load)
    table = ng.Table("t", ("x",), (("row", (1.0,)),), (".1f",)).as_dict()
    monkeypatch.setattr(reporting, "plots", lambda *a: [])
    monkeypatch.setattr(reporting, "settings", lambda *a: {})
    monkeypatch.setattr(reporting, "report", lambda results: "report")
    monkeypatch.setattr(
        reporting,
        "results_json",
        lambda run, r1, r2, r3, cache, v, d, field: dict(
            timings={}, cached=dict(cache.cached), tables={f"table{i}": table for i in (1, 2, 3)}
        ),
    )
    return calls


def test_every_cache_key_field_recomputes_on_change(tmp_path, monkeypatch):
    import dataclasses

    rp, cache = internal.reproduce, internal.cache

    content = {}
    calls = _fake_stages(monkeypatch, content)
    stages = ["data", "surrogates", "vvo", "vvc"]
    out = tmp_path / "run"

    def rerun(feeder="ieee33", **kw):
        calls.clear()
        rp.run_reproduce(feeder, out, log=lambda line: None, **kw)
        return list(calls)

    assert rerun() == stages and rerun() == []  # a second run reuses everything
    # settings: the seed and --quick; and the feeder itself
    assert rerun(seed=1) == stages and rerun(seed=1) == []
    assert rerun(seed=1, quick=True) == stages
    assert rerun(feeder="ieee33-paper8", seed=1, quick=True) == stages
    assert rerun(seed=1, quick=True) == stages  # back: the old records were replaced
    # the library's version and code, and a dependency's version
    real = cache._version
    monkeypatch.setattr(
        cache, "_version", lambda pkg: "9.9.9" if pkg == "neogrid-jax" else real(pkg)
    )
    assert rerun(seed=1, quick=True) == stages
    monkeypatch.setattr(cache, "_version", lambda pkg: "0.0.1" if pkg == "cvxpy" else real(pkg))
    assert rerun(seed=1, quick=True) == stages
    monkeypatch.setattr(cache, "_version", real)
    assert rerun(seed=1, quick=True) == stages
    monkeypatch.setattr(cache, "_code_digest", lambda: "other code")
    assert rerun(seed=1, quick=True) == stages
    # the devices: another count (e.g. JAX_NUM_CPU_DEVICES=2), then back
    real_devices = cache._devices
    assert real_devices()["count"] == jax.device_count() >= 1
    monkeypatch.setattr(cache, "_devices", lambda: {**real_devices(), "count": 2})
    assert rerun(seed=1, quick=True) == stages and rerun(seed=1, quick=True) == []
    monkeypatch.setattr(cache, "_devices", real_devices)
    assert rerun(seed=1, quick=True) == stages
    # the profiles: the same feeder with one value of its year changed
    feeder = ng.ieee33()
    year = ng.Profiles(
        jnp.tile(feeder.p_nom, (8, 1)),
        jnp.tile(feeder.q_nom, (8, 1)),
        jnp.arange(8),
        900,
        "2016-01-01T00:00",
        feeder.name,
        feeder.fingerprint(),
    )
    target = internal.Target("simbench:fake", feeder, "fake", False, False, 0, year, "year")
    monkeypatch.setattr(rp, "resolve_target", lambda name, profiles=None, scenarios=None: target)
    assert rerun("simbench:fake") == stages and rerun("simbench:fake") == []
    target = dataclasses.replace(target, profiles=year.subset(slice(None)))  # same bytes
    assert rerun("simbench:fake") == []
    other = ng.Profiles(
        year.p.at[3, 5].add(1e-9),
        year.q,
        year.step,
        900,
        year.start,
        year.feeder_name,
        year.feeder_hash,
    )
    target = dataclasses.replace(target, profiles=other)
    assert rerun("simbench:fake") == stages
    # ... and each other part of the year, one at a time against a year equal in all else:
    # its start, its step, its rows' steps, its load scalings and DER powers, and (a
    # factored year) its basis and weights
    kw = dict(feeder_name=year.feeder_name, feeder_hash=year.feeder_hash)
    scale, der_p = jnp.ones((8, 3)), jnp.zeros((8, feeder.n_der))
    factors = ng.ProfileFactors(jnp.ones((8, 1)), feeder.p_nom[None], feeder.q_nom[None])

    def dense(**over):
        args = dict(step=year.step, step_seconds=900, start=year.start) | over
        return ng.Profiles(
            year.p,
            year.q,
            args.pop("step"),
            args.pop("step_seconds"),
            args.pop("start"),
            **kw,
            **args,
        )

    def factored(f):
        return ng.Profiles(None, None, year.step, 900, year.start, factors=f, **kw)

    pairs = [
        (dense(), dense(start="2016-01-01T00:15")),
        (dense(), dense(step_seconds=1800)),
        (dense(), dense(step=year.step + 1)),
        (dense(load_scale=scale), dense(load_scale=scale.at[2, 1].add(1e-9))),
        (dense(der_p=der_p), dense(der_p=der_p.at[1, 0].add(1e-9))),
        (
            factored(factors),
            factored(
                ng.ProfileFactors(
                    factors.basis.at[4, 0].add(1e-9), factors.p_weights, factors.q_weights
                )
            ),
        ),
        (
            factored(factors),
            factored(
                ng.ProfileFactors(
                    factors.basis, factors.p_weights, factors.q_weights.at[0, 7].add(1e-9)
                )
            ),
        ),
    ]
    for k, (before, changed) in enumerate(pairs):
        target = dataclasses.replace(target, profiles=before)
        rerun("simbench:fake")
        assert rerun("simbench:fake") == [], k  # cached
        target = dataclasses.replace(target, profiles=changed)
        assert rerun("simbench:fake") == stages, k
    # a multiphase feeder's load fields (laws, connections, bases, CVR exponents)
    ieee13 = ng.ieee13()
    target = internal.Target("ieee13", ieee13, "ieee13", False, False, 0, None, "multiphase")
    assert rerun("ieee13") == stages and rerun("ieee13") == []
    for field, value in (
        ("load_vmin", ieee13.load_vmin * 0.99),
        ("load_b", ieee13.load_b[::-1]),
        ("load_vbase", ieee13.load_vbase * 1.01),
        ("load_cvr", ieee13.load_cvr + 0.1),
        ("load_element", ieee13.load_element[::-1]),
    ):
        target = internal.Target(
            "ieee13",
            dataclasses.replace(ieee13, **{field: value}),
            "ieee13",
            False,
            False,
            0,
            None,
            "multiphase",
        )
        assert rerun("ieee13") == stages, field


def test_cache_chains_file_digests_and_survives_bad_records(tmp_path, monkeypatch):
    # A kill after the data stage rewrote its files and record, but before the next
    # stage's record: the next run must not pair the old surrogates with the new data.
    rp = internal.reproduce

    content = {"data": "first data"}
    calls = _fake_stages(monkeypatch, content)
    out = tmp_path / "run"
    lines = []

    def rerun(**kw):
        calls.clear()
        rp.run_reproduce("ieee33", out, log=lines.append, **kw)
        return list(calls)

    assert rerun() == ["data", "surrogates", "vvo", "vvc"]
    content["data"] = "other data"
    real = internal.StageCache.run

    def killed_between(self, name, compute, load):
        if name == "surrogates":  # the data stage's new record is written by now
            raise KeyboardInterrupt
        return real(self, name, compute, load)

    monkeypatch.setattr(internal.StageCache, "run", killed_between)
    (out / "stage_data.json").unlink()  # the data stage reruns, and writes other bytes
    with pytest.raises(KeyboardInterrupt):
        rerun()
    monkeypatch.setattr(internal.StageCache, "run", real)
    assert (out / "stage_surrogates.json").exists()  # the old record is still there ...
    assert rerun() == ["surrogates", "vvo", "vvc"]  # ... but its key no longer matches
    # a record that is valid JSON but not an object counts as missing
    for text in ("null", "[]", '"text"', "3"):
        (out / "stage_vvo.json").write_text(text)
        lines.clear()
        assert rerun() == ["vvo", "vvc"]
        assert any("not a JSON object" in ln for ln in lines)
    # temporary files a killed run left behind are removed at the next start
    stale = [out / ".dataset1.npz.abc123.tmp", out / ".stage_vvc.json.x.tmp"]
    for p in stale:
        p.write_bytes(b"half a file")
    lines.clear()
    assert rerun() == []
    assert not any(p.exists() for p in stale)
    assert any("removed 2 temporary" in ln for ln in lines)
