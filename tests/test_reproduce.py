import json
import os
import time

import numpy as np
from PIL import Image

from neogrid_jax._cli import main

PNGS = ("voltage_profile.png", "vvc_rules.png", "nn_parity.png", "nn_training.png",
        "vvc_training.png")  # fmt: skip


def _numbers(results):
    return json.dumps(results["tables"], sort_keys=True)


def test_reproduce_quick_end_to_end(tmp_path, capsys):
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

    # a corrupted cache file is detected and its stage recomputed, not trusted
    path = out / "rule_nn.npz"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    third = json.loads((out / "results.json").read_text())
    assert third["cached"]["vvc"] is False and third["cached"]["surrogates"] is True
    assert "unusable" in capsys.readouterr().out
    assert _numbers(third) == _numbers(res)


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


def test_interrupted_stage_keeps_finished_ones(tmp_path, monkeypatch):
    import neogrid_jax._reproduce as rp

    out = tmp_path / "run"

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(rp, "evaluate_vvo", boom)
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 130
    assert (out / "stage_surrogates.json").exists() and not (out / "stage_vvo.json").exists()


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
