import json
import os
import time

import numpy as np
from PIL import Image

from neogrid_jax._cli import main

PNGS = ("voltage_profile.png", "vvc_rules.png", "nn_parity.png", "nn_training.png",
        "vvc_training.png")  # fmt: skip


def _numbers(results):
    """The tables without their wall-clock columns (solve times)."""
    tables = json.loads(json.dumps(results["tables"]))
    for table in tables.values():
        for row in table["rows"]:
            for col in [c for c in row if "solve (s)" in c]:
                del row[col]
    return json.dumps(tables, sort_keys=True)


def test_reproduce_quick_end_to_end(tmp_path, capsys, monkeypatch):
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
    assert min(mse, key=mse.get) == "NEO-Grid (NN)"
    for table in (t2, t3):
        mean = {k: v["mean |v-1| (%)"] for k, v in table.items()}
        assert max(mean, key=mean.get) == "No correction"
    for name in PNGS:
        with Image.open(out / name) as im:
            im.verify()
    assert "Table 3" in (out / "report.md").read_text()

    # a second run reuses the cache: much faster, identical numbers
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    second = time.perf_counter() - t0
    again = json.loads((out / "results.json").read_text())
    assert all(again["cached"].values())
    assert _numbers(again) == _numbers(res)
    assert second < 0.5 * first

    # a valid .npz with altered arrays and the old metadata is caught by the stage's file
    # digest, so the stage is recomputed, not trusted; here the run is interrupted in the
    # next stage, and the rerun resumes there
    import neogrid_jax._reproduce as rp

    path = out / "vvo.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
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
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    third = json.loads((out / "results.json").read_text())
    assert third["cached"] == {"data": True, "surrogates": True, "vvo": True, "vvc": False}
    assert _numbers(third) == _numbers(res)


def test_stage_cache_trusts_only_intact_records_and_files(tmp_path):
    from neogrid_jax._io import atomic_savez, read_npz
    from neogrid_jax._reproduce import StageCache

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
    assert "unknown feeder" in capsys.readouterr().err
    if os.geteuid() == 0:
        blocker = tmp_path / "file"
        blocker.write_text("x")
        target = blocker / "sub"  # a path below a regular file can never be created
    else:  # pragma: no cover
        target = tmp_path / "ro"
        target.mkdir(mode=0o500)
    assert main(["reproduce", "--quick", "--out", str(target)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_reproduce_quick_cigre_mv(tmp_path):
    out = tmp_path / "mv"
    assert main(["reproduce", "--feeder", "cigre-mv", "--quick", "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["feeder"]["name"] == "cigre-mv" and res["feeder"]["n_der"] == 11
    assert res["feeder"]["der_buses"] == [3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14]
    tables = {
        k: {r["model"]: r for r in res["tables"][k]["rows"]} for k in ("table1", "table2", "table3")
    }
    mse = {k: v["voltage MSE (p.u.^2)"] for k, v in tables["table1"].items()}
    assert mse["NEO-Grid (NN)"] < mse["Linear Regression (LS)"] < mse["LinDistFlow"]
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


def test_reproduce_quick_simbench_lv(tmp_path, capfd):
    out = tmp_path / "lv"
    assert main(["reproduce", "--feeder", "simbench:1-LV-rural1--2-sw", "--quick", "--out",
                 str(out)]) == 0  # fmt: skip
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
