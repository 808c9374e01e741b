"""The main job: regenerate the paper's three tables (and plots) from scratch, with a cache.

Stages: data -> surrogates (Table 1) -> vvo (Table 2) -> vvc (Table 3) -> report. Each
stage writes its artefacts atomically, then a `stage_<name>.json` record with the hash of
its settings (chained with the upstream stages) and the digests of its files. A rerun
reuses a stage only if its record exists, its settings hash matches and every artefact
loads and matches its digest; otherwise the stage and everything after it are recomputed.
An interrupted run therefore resumes after the last finished stage.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from ._data import load_dataset, make_dataset
from ._feeder import FEEDERS, der_load_scale, feeder_by_name
from ._io import atomic_savez, atomic_write_text, read_npz
from ._metrics import surrogate_table
from ._rules import check_rule, ieee1547_default, spectral_radius
from ._serialise import load_model, save_model
from ._surrogates import LinDistFlow, fit_least_squares, fit_mlp
from ._vvc import closed_loop, evaluate_vvc, train_vvc
from ._vvo import evaluate_vvo

PAPER_TABLE1 = {"LinDistFlow": 1.95e-4, "Linear Regression (LS)": 3.16e-5, "NEO-Grid (NN)": 1.81e-6}
PAPER_TABLE2 = {
    "NEO-Grid (NN)": (0.94, 28.13, 5.47, 0.00),
    "Linear Regression (LS)": (0.97, 31.25, 10.78, 0.00),
    "LinDistFlow": (1.04, 30.47, 11.72, 0.00),
    "No correction": (5.32, 84.38, 71.88, 65.31),
}
PAPER_TABLE3 = {
    "NEO-Grid (NN)": (3.63, 38.59, 0.00),
    "LinDistFlow": (4.66, 53.12, 28.12),
    "Linear Regression (LS)": (4.55, 50.00, 26.56),
    "Initial weights": (4.76, 53.12, 18.75),
    "No correction": (5.32, 65.31, 43.59),
}
SURROGATES = ("LinDistFlow", "Linear Regression (LS)", "NEO-Grid (NN)")
_FILE_KEYS = {"LinDistFlow": "lin", "Linear Regression (LS)": "ls", "NEO-Grid (NN)": "nn"}
AC_REFERENCE = "Exact AC (reference)"
# Trained rules and their file keys (`rule_<key>.npz`): one per surrogate plus the exact AC.
RULE_KEYS = {**_FILE_KEYS, AC_REFERENCE: "ac"}


def settings_for(feeder_name: str, seed: int, quick: bool) -> dict:
    """All settings of a run (what the cache is keyed on)."""
    return dict(
        cache_format=2,
        feeder=feeder_name,
        seed=int(seed),
        quick=bool(quick),
        n_dataset1=3000 if quick else 20_000,
        n_dataset2=100,
        mlp_hidden=64,
        mlp_steps=3000 if quick else 20_000,
        mlp_batch=512,
        mlp_lr=1e-3,
        vvo_scenarios=4 if quick else 20,
        vvc_epochs=20 if quick else 500,
        vvc_batch=16,
        vvc_lr=1e-3,
        vvc_eps=0.1,
    )


class StageCache:
    """Stage records in the output directory."""

    def __init__(self, out: Path, settings: dict, force: bool):
        self.out = out
        self.force = force
        self.chain = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
        self.invalidated = False

    def _record(self, name):
        return self.out / f"stage_{name}.json"

    def key(self, name: str) -> str:
        self.chain = hashlib.sha256((self.chain + name).encode()).hexdigest()
        return self.chain

    def lookup(self, name: str, key: str, loader: Callable[[dict], object]):
        """Return (record, loaded) if the stage can be reused, else None."""
        if self.force or self.invalidated:
            return None
        path = self._record(name)
        if not path.exists():
            return None
        try:
            record = json.loads(path.read_text())
            if record.get("key") != key:
                return None
            return record, loader(record)
        except (ValueError, KeyError, OSError, json.JSONDecodeError) as e:
            print(f"  cache for stage {name!r} is unusable ({e}); recomputing it")
            return None

    def store(self, name: str, key: str, record: dict) -> None:
        record = dict(record, key=key, stage=name)
        atomic_write_text(self._record(name), json.dumps(record, indent=2, sort_keys=True))


def _versions() -> dict:
    out = {}
    for pkg in ("neogrid-jax", "jax", "jaxlib", "equinox", "optax", "optimistix", "numpy",
                "pandapower", "cvxpy", "highspy"):  # fmt: skip
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    out["python"] = platform.python_version()
    return out


def _device() -> dict:
    d = jax.devices()[0]
    return dict(platform=d.platform, kind=getattr(d, "device_kind", str(d)),
                count=jax.device_count(), host=platform.node(), cpu=platform.processor())  # fmt: skip


def _rule_stats(rules, feeder, eps):
    return {
        label: dict(
            spectral_radius=float(spectral_radius(r, feeder)), violations=check_rule(r, feeder, eps)
        )  # fmt: skip
        for label, r in rules.items()
    }


def run_reproduce(feeder_name: str = "ieee33", out: str | Path = "results", *, seed: int = 0,
                  quick: bool = False, force: bool = False, progress: bool = True) -> dict:  # fmt: skip
    """Run the whole pipeline; returns the `results.json` content.

    **Arguments:**

    - `feeder_name`: a known feeder (`"ieee33"`).
    - `out`: the output directory (cache, `results.json`, `report.md`, PNG plots).
    - `seed`: the single integer every dataset and key derives from.
    - `quick`: smaller data and fewer epochs, the same code paths.
    - `force`: recompute every stage.
    - `progress`: progress bars.
    """
    feeder = feeder_by_name(feeder_name)  # ValueError naming the known feeders
    spec = FEEDERS[feeder_name]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write_test"
    probe.write_text("ok")
    probe.unlink()
    t_start = time.perf_counter()
    settings = settings_for(feeder_name, seed, quick)
    cache = StageCache(out, dict(settings, feeder_hash=feeder.fingerprint()), force)
    timings, cached = {}, {}

    def stage(name, compute, loader):
        key = cache.key(name)
        t0 = time.perf_counter()
        hit = cache.lookup(name, key, loader)
        if hit is not None:
            record, value = hit
            cached[name] = True
            timings[name] = record.get("seconds", float("nan"))
            print(f"[{name}] reused from cache ({record['summary']})")
            return record, value
        cache.invalidated = True
        record, value = compute()
        record["seconds"] = time.perf_counter() - t0
        cache.store(name, key, record)
        timings[name] = record["seconds"]
        cached[name] = False
        print(f"[{name}] {record['summary']} ({record['seconds']:.1f} s)")
        return record, value

    # ---- data ---------------------------------------------------------------------------
    def data_compute():
        q_scale = der_load_scale(feeder) if spec.scaled_perturbation else None
        d1 = make_dataset(feeder, settings["n_dataset1"], seed=seed, q_scale=q_scale)
        d2 = make_dataset(feeder, settings["n_dataset2"], seed=seed + 1, q_perturbation=None)
        d1.save(out / "dataset1.npz")
        d2.save(out / "dataset2.npz")
        rec = dict(summary=f"dataset 1: {len(d1)} scenarios, dataset 2: {len(d2)} scenarios")
        return rec, (d1, d2)

    def data_load(_):
        return load_dataset(out / "dataset1.npz", feeder), load_dataset(
            out / "dataset2.npz", feeder
        )

    _, (d1, d2) = stage("data", data_compute, data_load)
    n_train = int(round(0.8 * len(d1)))
    train1, test1 = d1.split(n_train)
    train2, test2 = d2.split(80)
    test2 = test2.subset(slice(0, settings["vvo_scenarios"])) if quick else test2

    # ---- surrogates (Table 1) ------------------------------------------------------------
    def surrogates_compute():
        models = {
            "LinDistFlow": LinDistFlow(feeder),
            "Linear Regression (LS)": fit_least_squares(train1),
        }
        nn, hist = fit_mlp(train1, hidden=settings["mlp_hidden"], key=jax.random.PRNGKey(seed),
                           steps=settings["mlp_steps"], batch_size=settings["mlp_batch"],
                           learning_rate=settings["mlp_lr"], progress=progress,
                           return_history=True)  # fmt: skip
        models["NEO-Grid (NN)"] = nn
        for label, m in models.items():
            save_model(out / f"model_{_FILE_KEYS[label]}.npz", m)
        table = surrogate_table(models, test1)
        mse = dict((label, vals[0]) for label, vals in table.rows)
        rec = dict(table=table.as_dict(), nn_history=[float(h) for h in hist],
                   summary="test MSE " + ", ".join(f"{k} {v:.2e}" for k, v in mse.items()))  # fmt: skip
        return rec, models

    def surrogates_load(_):
        return {
            label: load_model(out / f"model_{_FILE_KEYS[label]}.npz", feeder)
            for label in SURROGATES
        }

    rec1, models = stage("surrogates", surrogates_compute, surrogates_load)

    # ---- VVO (Table 2) --------------------------------------------------------------------
    def vvo_compute():
        table, details = evaluate_vvo(feeder, models, test2.p, test2.q, progress=progress)
        arrays = {}
        for i, dd in enumerate(details.values()):
            arrays[f"q_g_{i}"] = np.asarray(dd["q_g"])
            arrays[f"v_{i}"] = np.asarray(dd["v"])
        atomic_savez(out / "vvo.npz", {"labels": list(details)}, **arrays)
        gaps = {}
        ref = AC_REFERENCE
        mean = {label: vals[0] for label, vals in table.rows}
        for label in models:
            gaps[label] = mean[label] - mean[ref]
        rec = dict(table=table.as_dict(), gap_to_reference_pct=gaps,
                   binaries=[float(np.mean(details["NEO-Grid (NN)"]["n_binary"]))],
                   summary="mean |v-1| " + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()))  # fmt: skip
        return rec, {label: details[label]["v"] for label in details}

    def vvo_load(record):
        meta, arrays = read_npz(out / "vvo.npz", "VVO results")
        return {label: arrays[f"v_{i}"] for i, label in enumerate(meta["labels"])}

    rec2, vvo_v = stage("vvo", vvo_compute, vvo_load)

    # ---- VVC (Table 3) --------------------------------------------------------------------
    rule_models = {"NEO-Grid (NN)": models["NEO-Grid (NN)"],
                   "Linear Regression (LS)": models["Linear Regression (LS)"],
                   "LinDistFlow": models["LinDistFlow"], AC_REFERENCE: "ac"}  # fmt: skip

    def vvc_compute():
        rules, histories, seconds = {}, {}, {}
        for label, m in rule_models.items():
            rule, hist = train_vvc(m, feeder, train2, epochs=settings["vvc_epochs"],
                                   batch_size=settings["vvc_batch"], learning_rate=settings["vvc_lr"],
                                   eps=settings["vvc_eps"], key=jax.random.PRNGKey(seed + 2),
                                   progress=progress)  # fmt: skip
            rules[label] = rule
            histories[label] = hist["loss"]
            seconds[label] = hist["seconds"]
            save_model(out / f"rule_{RULE_KEYS[label]}.npz", rule)
            print(
                f"  trained the {label} rule: {settings['vvc_epochs']} epochs in "
                f"{hist['seconds']:.1f} s, final loss {hist['loss'][-1]:.4e}"
            )
        rules["Initial weights"] = ieee1547_default(feeder, settings["vvc_eps"])
        stats = _rule_stats(rules, feeder, settings["vvc_eps"])
        for label, s in stats.items():
            if any(s["violations"].values()):
                raise RuntimeError(f"Rule {label!r} violates its constraints: {s['violations']}")
        table, _ = evaluate_vvc(feeder, rules, test2, eps=settings["vvc_eps"])
        mean = {label: vals[0] for label, vals in table.rows}
        rec = dict(table=table.as_dict(), histories=histories, train_seconds=seconds,
                   rules=stats, gap_nn_to_ac_pct=mean["NEO-Grid (NN)"] - mean[AC_REFERENCE],
                   summary="mean |v-1| " + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()))  # fmt: skip
        return rec, rules

    def vvc_load(_):
        rules = {label: load_model(out / f"rule_{k}.npz") for label, k in RULE_KEYS.items()}
        rules["Initial weights"] = ieee1547_default(feeder, settings["vvc_eps"])
        return rules

    rec3, rules = stage("vvc", vvc_compute, vvc_load)

    # ---- report ---------------------------------------------------------------------------
    t0 = time.perf_counter()
    _plots(out, feeder, spec, models, test1, test2, vvo_v, rules, rec1, rec3)
    results = dict(
        settings=settings, feeder=dict(name=feeder.name, hash=feeder.fingerprint(),
                                       n_bus=feeder.n_bus, n_der=feeder.n_der,
                                       description=spec.description, paper=spec.paper,
                                       der_buses=[feeder.bus_names[i] for i in
                                                  np.asarray(feeder.der_buses)],
                                       q_min=np.asarray(feeder.q_min).tolist(),
                                       q_max=np.asarray(feeder.q_max).tolist(),
                                       q_hat=np.asarray(feeder.q_hat).tolist()),  # fmt: skip
        tables=dict(table1=rec1["table"], table2=rec2["table"], table3=rec3["table"]),
        vvo_gap_to_reference_pct=rec2["gap_to_reference_pct"],
        vvc_gap_nn_to_ac_pct=rec3["gap_nn_to_ac_pct"], vvc_rules=rec3["rules"],
        vvc_train_seconds=rec3["train_seconds"], versions=_versions(), device=_device(),
        timings=dict(timings, report=time.perf_counter() - t0), cached=cached,
        wall_seconds=time.perf_counter() - t_start,
    )  # fmt: skip
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True))
    atomic_write_text(out / "report.md", _report(results))
    print(
        f"[report] wrote {out / 'results.json'}, {out / 'report.md'} and the plots "
        f"({results['wall_seconds']:.1f} s in all)"
    )
    return results


def _plots(out, feeder, spec, models, test1, test2, vvo_v, rules, rec1, rec3):
    from ._plots import plot_curves, plot_parity, plot_rules, plot_voltage_profile

    k = 0
    profiles = {"No correction": vvo_v["No correction"][k]}
    for label, v in vvo_v.items():
        if label != "No correction":
            profiles[f"VVO {label}"] = v[k]
    eq = {}
    for label, rule in rules.items():
        sol = closed_loop("ac", feeder, rule, test2.p[k], test2.q[k])
        eq[f"VVC {label}"] = np.asarray(sol.v)
    profiles.update(eq)
    numbering = "paper" if spec.bus_offset else "pandapower"
    plot_voltage_profile(profiles, out / "voltage_profile.png",
                         bus_labels=[b + spec.bus_offset for b in feeder.bus_names],
                         title=f"{feeder.name}: exact AC voltages, test scenario 80 "
                               f"({numbering} bus numbering)")  # fmt: skip
    plot_rules({"Initial weights": rules["Initial weights"], "NEO-Grid (NN)": rules["NEO-Grid (NN)"],
                "Exact AC (reference)": rules["Exact AC (reference)"]}, out / "vvc_rules.png",
               reference="Initial weights")  # fmt: skip
    nn = models["NEO-Grid (NN)"]
    plot_parity(test1.v, nn(test1.p, test1.q), out / "nn_parity.png")
    plot_curves({"NN surrogate (scaled MSE per 1000 steps)": rec1["nn_history"]},
                out / "nn_training.png", xlabel="thousand steps", ylabel="scaled MSE",
                title="NN surrogate training")  # fmt: skip
    plot_curves({f"VVC {k}": v for k, v in rec3["histories"].items()}, out / "vvc_training.png",
                ylabel="mean ||v* - 1||^2 (model's own equilibrium)", title="VVC rule training")  # fmt: skip


def _fmt_table(table: dict, paper: dict | None, fmts, paper_fmt=".2f") -> str:
    cols = table["columns"]
    head = "| model | " + " | ".join(c.replace("|", "\\|") for c in cols)
    head += " | paper |" if paper else " |"
    sep = "|---|" + "---:|" * len(cols) + ("---|" if paper else "")
    lines = [head, sep]
    for row in table["rows"]:
        label, vals = row["model"], row
        cells = " | ".join(format(vals[c], f) for c, f in zip(cols, fmts))
        pap = ""
        if paper is not None:
            key = "No correction" if label == "No correction" else label
            pv = paper.get(key)
            pap = " | " + (", ".join(format(float(x), paper_fmt) for x in np.atleast_1d(pv))
                           if pv is not None else "-")  # fmt: skip
        lines.append(f"| {label} | {cells}{pap} |")
    return "\n".join(lines)


def _feeder_lines(f: dict) -> str:
    if "der_buses" not in f:
        return ""
    qh = np.asarray(f["q_hat"])
    qmin, qmax = np.asarray(f["q_min"]), np.asarray(f["q_max"])
    lim = (f"{qmin[0]:g} / {qmax[0]:g} MVAr per DER, VVC capacity {qh[0]:g} MVAr"
           if np.ptp(qh) == 0 and np.ptp(qmin) == 0 and np.ptp(qmax) == 0
           else f"scaled to each DER bus's load: q_max = q_hat from {qh.min():.3g} to "
                f"{qh.max():.3g} MVAr (total {qh.sum():.3g}), q_min = -q_hat / 6")  # fmt: skip
    return (f"{f.get('description', f['name'])}. DERs at pandapower buses "
            f"{', '.join(str(b) for b in f['der_buses'])}; VVO limits {lim}.")  # fmt: skip


def _report(results: dict) -> str:
    s = results["settings"]
    t = results["tables"]
    dev = results["device"]
    paper = results["feeder"].get("paper", True)
    parts = [
        "# neogrid-jax: NEO-Grid reproduction report",
        "",
        f"Feeder `{results['feeder']['name']}` ({results['feeder']['n_bus']} buses, "
        f"{results['feeder']['n_der']} DERs), seed {s['seed']}, {'quick' if s['quick'] else 'full'} "
        f"run; device {dev['platform']} ({dev['kind']}); wall time {results['wall_seconds']:.0f} s.",
        "Every voltage in Tables 2 and 3 is an exact AC power-flow voltage.",
        "",
        _feeder_lines(results["feeder"]),
        "",
        "## Table 1: surrogate test-set voltage MSE (p.u.^2)",
        "",
        _fmt_table(t["table1"], PAPER_TABLE1 if paper else None, (".3e", ".2e"), paper_fmt=".2e"),
        "",
        f"## Table 2: VVO ({s['vvo_scenarios']} test scenarios"
        + ("; paper columns: mean, >1 %, >3 %, >5 %)" if paper else ")"),
        "",
        _fmt_table(
            t["table2"], PAPER_TABLE2 if paper else None, (".2f", ".2f", ".2f", ".2f", ".3f", ".3f")
        ),
        "",
        "Gap of each method's mean deviation to the exact-AC optimum (percentage points): "
        + ", ".join(f"{k} {v:+.3f}" for k, v in results["vvo_gap_to_reference_pct"].items()),
        "",
        f"## Table 3: VVC ({s['vvc_epochs']} epochs"
        + ("; paper columns: mean, >5 %, >7 %)" if paper else ")"),
        "",
        _fmt_table(t["table3"], PAPER_TABLE3 if paper else None, (".2f", ".2f", ".2f")),
        "",
        f"NN-trained rule minus AC-trained reference: {results['vvc_gap_nn_to_ac_pct']:+.3f} "
        "percentage points of mean deviation.",
        "Spectral radius of diag(alpha) X_DD per rule: "
        + ", ".join(f"{k} {v['spectral_radius']:.3f}" for k, v in results["vvc_rules"].items()),
        "",
        "## Settings",
        "",
        "```json",
        json.dumps(s, indent=2),
        "```",
        "",
        "Plots: `voltage_profile.png`, `vvc_rules.png`, `nn_parity.png`, `nn_training.png`, "
        "`vvc_training.png`.",
    ]
    return "\n".join(parts) + "\n"
