"""The main job: regenerate the paper's three tables (and plots) from scratch, with a cache.

Stages: data -> surrogates (Table 1) -> vvo (Table 2) -> vvc (Table 3) -> report, each
cached by [`neogrid_jax._job.cache.StageCache`][]. Three recipes share the stages after
`data`: the paper's setting (IEEE 33 and the other named radial feeders, with synthetic
+-10 % loads), multiphase feeders (per-port load variation and PV on the unbalanced
power flow), and SimBench grids (a year of real profiles split into training and
held-out weeks).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from .._data import Dataset, load_dataset, profile_dataset, scenario_dataset
from .._errors import SolveError
from .._grids.base import AbstractFeeder
from .._grids.der_limits import der_load_scale
from .._io import atomic_savez, atomic_write_text, read_npz
from .._metrics import Table, surrogate_table
from .._powerflow.base import exact_power_flow
from .._powerflow.linear import linear_model
from .._profiles import Profiles
from .._rules import check_rule, ieee1547_default, spectral_radius
from .._serialise import load_model, save_model
from .._surrogates import fit_least_squares, fit_mlp
from .._tree_mlp import fit_tree_mlp
from .._vvc import active_constraints, evaluate_vvc, train_vvc
from .._vvo.batch import evaluate_vvo
from . import reporting
from .cache import StageCache, _devices, _versions, cache_key
from .spec import (
    _FILE_KEYS,
    AC_REFERENCE,
    LS,
    MSE_COLUMN,
    NN,
    NN_DENSE,
    RELU_LABELS,
    RULE_KEYS,
    SURROGATES,
    Target,
    file_key,
    prepare_output,
    resolve_target,
    settings_for,
)


@dataclasses.dataclass(frozen=True)
class Run:
    """The context every stage reads: target, settings, output folder, progress bars."""

    target: Target
    settings: dict
    out: Path
    progress: bool | None

    @property
    def feeder(self) -> AbstractFeeder:
        return self.target.feeder

    @property
    def seed(self) -> int:
        return self.settings["seed"]


@dataclasses.dataclass(frozen=True)
class StageData:
    """What the data stage hands on: surrogate data, and the VVO and VVC scenarios.

    `vvc_test_steps` (SimBench) are the held-out rows' time steps; `profile_vvo` and
    `profile_vvc` index the scenario whose voltage profile is plotted.
    """

    train1: Dataset | None  # None once the surrogates are fitted
    test1: Dataset
    vvo: tuple[np.ndarray, np.ndarray]
    vvc_train: tuple[np.ndarray, np.ndarray]
    vvc_test: tuple[np.ndarray, np.ndarray] | Profiles  # Profiles: a factored year's rows
    note: str
    profile_vvo: int = 0
    profile_vvc: int = 0
    vvc_test_steps: np.ndarray | None = None


# ---- stage: data ---------------------------------------------------------------------------


def _data_paper(run: Run) -> tuple[dict, StageData]:
    # The feeder kind's own recipe (`scenario_dataset`): the paper's for a radial feeder,
    # per-port load variation and PV for a multiphase one; exact voltages either way.
    s, feeder = run.settings, run.feeder
    recipe = dict(
        load_spread=s.get("load_spread"),
        pv_ratio=s.get("pv_ratio"),
        q_scale=der_load_scale(feeder) if run.target.scaled_perturbation else None,
    )
    d1 = scenario_dataset(feeder, s["n_dataset1"], seed=run.seed, surrogate=True, recipe=recipe)
    d2 = scenario_dataset(
        feeder, s["n_dataset2"], seed=run.seed + 1, surrogate=False, recipe=recipe
    )
    d1.save(run.out / "dataset1.npz")
    d2.save(run.out / "dataset2.npz")
    rec = dict(
        summary=f"dataset 1: {len(d1)} scenarios, dataset 2: {len(d2)} scenarios",
        files=["dataset1.npz", "dataset2.npz"],
    )
    return rec, _paper_scenarios(run, d1, d2)


def _paper_scenarios(run: Run, d1: Dataset, d2: Dataset) -> StageData:
    train1, test1 = d1.split(int(round(0.8 * len(d1))))
    train2, test2 = d2.split(80)
    if run.settings["quick"]:
        test2 = test2.subset(slice(0, run.settings["vvo_scenarios"]))
    pq = (np.asarray(test2.p), np.asarray(test2.q))
    note = f"{len(test2)} test scenarios of dataset 2 (samples 80..{79 + len(test2)})"
    return StageData(train1, test1, pq, (np.asarray(train2.p), np.asarray(train2.q)), pq, note)


def _load_paper(run: Run, record: dict) -> StageData:
    feeder = run.feeder
    return _paper_scenarios(
        run,
        load_dataset(run.out / "dataset1.npz", feeder),
        load_dataset(run.out / "dataset2.npz", feeder),
    )


def _uncontrolled_vmax(feeder, rows: Profiles, what: str) -> np.ndarray:
    """The highest uncontrolled bus voltage of every row; a `SolveError` naming the steps
    whose power flow fails (a NaN must never be taken for the hottest step)."""
    extra = {} if rows.load_scale is None else {"load_scale": rows.load_scale}
    sol = exact_power_flow(feeder, rows.p, rows.q, **extra)
    ok = np.asarray(sol.converged)
    if not ok.all():
        bad = np.asarray(rows.step)[~ok]
        raise SolveError(
            f"The uncontrolled power flow of {bad.size} {what} {rows.step_name} does not converge "
            f"(steps {bad[:5].tolist()}{' ...' if bad.size > 5 else ''}); every held-out "
            "step is evaluated, so the year cannot be used as it is."
        )
    return np.max(np.asarray(sol.v), axis=1)


def _select_simbench(run: Run, train: Profiles, test: Profiles) -> dict[str, np.ndarray]:
    """Row indices (into the year) of every scenario set the later stages use."""
    s, feeder = run.settings, run.feeder
    rng = np.random.default_rng(run.seed + 3)
    pick = lambda prof, n: np.sort(
        rng.choice(
            np.asarray(prof.step),
            min(n, len(prof)),  # noqa: E731
            replace=False,
        )
    )
    vmax = _uncontrolled_vmax(feeder, test, "held-out")
    days = test.day()
    hot_day = days[int(np.argmax(vmax))]
    in_day = days == hot_day
    hot = np.asarray(test.step)[in_day]
    hot = hot[np.argsort(-vmax[in_day])][: s["vvo_hot_steps"]] if s["quick"] else hot
    others = test.subset(~in_day)
    return dict(
        train1=pick(train, s["n_train_steps"]),
        test1=pick(test, s["n_test_steps"]),
        vvo=np.concatenate([np.sort(hot), pick(others, s["vvo_random_steps"])]),
        vvc_train=pick(train, s["vvc_train_steps"]),
        vvc_test=np.asarray(test.step),
        hot_day=np.array([hot_day]),
    )


def _simbench_scenarios(run: Run, sel: dict, train1: Dataset, test1: Dataset) -> StageData:
    year = run.target.profiles

    def pq(idx):  # (p, q), and each element's load multiplier where the year has them
        rows = year.subset(idx)  # a factored year builds only these rows
        out = (np.asarray(rows.p), np.asarray(rows.q))
        return out if rows.load_scale is None else (*out, np.asarray(rows.load_scale))

    hot = int(np.argmax(_uncontrolled_vmax(run.feeder, year.subset(sel["vvo"]), "VVO")))
    n_hot = len(sel["vvo"]) - run.settings["vvo_random_steps"]
    note = (
        f"{len(sel['vvo'])} held-out {year.step_name}: {n_hot} of day {int(sel['hot_day'][0])} "
        f"(the held-out day with the highest uncontrolled voltage) and "
        f"{run.settings['vvo_random_steps']} random others"
    )
    # The held-out year stays factored where the year is (one whole grid's is 766 MB dense);
    # Table 3 builds it a window at a time.
    test = year.subset(sel["vvc_test"]) if year.factors is not None else pq(sel["vvc_test"])
    return StageData(
        train1,
        test1,
        pq(sel["vvo"]),
        pq(sel["vvc_train"]),
        test,
        note,
        hot,
        int(np.searchsorted(sel["vvc_test"], sel["vvo"][hot])),
        sel["vvc_test"],
    )


def _data_simbench(run: Run) -> tuple[dict, StageData]:
    s, feeder, year = run.settings, run.feeder, run.target.profiles
    train, test = year.split_weeks(s["hold_out_every"], s["hold_out_offset"])
    sel = _select_simbench(run, train, test)
    d1 = profile_dataset(feeder, year.subset(sel["train1"]), seed=run.seed)
    t1 = profile_dataset(feeder, year.subset(sel["test1"]), seed=run.seed + 1)
    d1.save(run.out / "dataset1.npz")
    t1.save(run.out / "test1.npz")
    atomic_savez(run.out / "selection.npz", {"kind": "neogrid-selection"}, **sel)
    unit = year.step_name
    summary = (
        f"{len(train)} training / {len(test)} held-out {unit}; surrogate data "
        f"{len(d1)} + {len(t1)} with random DER vars; VVO {len(sel['vvo'])}, VVC "
        f"training {len(sel['vvc_train'])}, VVC test {len(sel['vvc_test'])} {unit}"
    )
    rec = dict(summary=summary, files=["dataset1.npz", "test1.npz", "selection.npz"])
    return rec, _simbench_scenarios(run, sel, d1, t1)


def _load_simbench(run: Run, record: dict) -> StageData:
    _, sel = read_npz(run.out / "selection.npz", "selection")
    return _simbench_scenarios(
        run,
        sel,
        load_dataset(run.out / "dataset1.npz", run.feeder),
        load_dataset(run.out / "test1.npz", run.feeder),
    )


# ---- stage: surrogates (Table 1) ---------------------------------------------------------


def _surrogates(run: Run, sc: StageData) -> tuple[dict, dict]:
    s = run.settings
    models = {run.target.linear_label: linear_model(run.feeder), LS: fit_least_squares(sc.train1)}
    hist, tree_hist = [], []
    models[NN_DENSE] = fit_mlp(
        sc.train1,
        hidden=s["mlp_hidden"],
        key=jax.random.PRNGKey(run.seed),
        steps=s["mlp_steps"],
        batch_size=s["mlp_batch"],
        learning_rate=s["mlp_lr"],
        progress=run.progress,
        callback=lambda step, loss: hist.append(loss),
    )
    # The topology-aware network contains the least-squares fit as its linear part.
    models[NN] = fit_tree_mlp(
        sc.train1,
        run.feeder,
        key=jax.random.PRNGKey(run.seed),
        linear=models[LS],
        block_size=s["tree_block"],
        hidden=s["tree_hidden"],
        steps=s["tree_steps"],
        batch_size=s["tree_batch"],
        learning_rate=s["tree_lr"],
        progress=run.progress,
        callback=lambda step, loss: tree_hist.append(loss),
    )
    for label, m in models.items():
        save_model(run.out / f"model_{file_key(label)}.npz", m)
    table = surrogate_table(models, sc.test1)
    mse = table.column("voltage MSE (p.u.^2)")
    tree = models[NN]
    rec = dict(
        table=table.as_dict(),
        nn_history=[float(h) for h in hist],
        tree_history=[float(h) for h in tree_hist],
        tree=dict(
            blocks=tree.n_blocks,
            hidden=tree.hidden,
            units=tree.n_units,
            largest_block=int(max(b.size for b in tree.partition())),
            parameters=tree.n_parameters(),
            dense_parameters=int(
                sum(
                    w.size + b.size
                    for w, b in zip(models[NN_DENSE].weights, models[NN_DENSE].biases)
                )
            ),
        ),
        files=[f"model_{k}.npz" for k in _FILE_KEYS.values()],
        summary="test MSE " + ", ".join(f"{k} {v:.2e}" for k, v in mse.items()),
    )
    return rec, models


def _load_surrogates(run: Run, record: dict) -> dict:
    labels = (run.target.linear_label, *SURROGATES[1:])
    return {
        label: load_model(run.out / f"model_{file_key(label)}.npz", run.feeder) for label in labels
    }


# ---- stage: VVO (Table 2) ----------------------------------------------------------------


def _vvo(run: Run, sc: StageData, models: dict) -> tuple[dict, dict]:
    simbench_run = run.target.profiles is not None
    lin = run.target.linear_label
    p, q, *scale = sc.vvo
    table, details = evaluate_vvo(
        run.feeder,
        {lin: models[lin], LS: models[LS], NN_DENSE: models[NN_DENSE], NN: models[NN]},
        p,
        q,
        workers=run.settings["vvo_workers"],
        limits=simbench_run,
        progress=run.progress,
        load_scale=scale[0] if scale else None,
        require_agreement=False,
    )
    arrays = {}
    for i, dd in enumerate(details.values()):
        arrays[f"q_g_{i}"], arrays[f"v_{i}"] = np.asarray(dd["q_g"]), np.asarray(dd["v"])
    atomic_savez(run.out / "vvo.npz", {"labels": list(details)}, **arrays)
    mean = table.column("mean |v-1| (%)")
    rec = dict(
        table=table.as_dict(),
        scenarios=sc.note,
        files=["vvo.npz"],
        gap_to_reference_pct={k: mean[k] - mean[AC_REFERENCE] for k in mean},
        binaries={
            k: dict(
                interval=float(np.mean(details[k]["n_binary_interval"])),
                solved=float(np.mean(details[k]["n_binary"])),
                median_seconds=float(np.median(details[k]["solve_time"])),
            )
            for k in RELU_LABELS
        },
        fallbacks={k: d["fallbacks"] for k, d in details.items()},
        reference=dict(
            not_reproducible=details[AC_REFERENCE]["not_reproducible"],
            max_start_gap=details[AC_REFERENCE]["max_start_gap"],
        ),
        summary="mean |v-1| " + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()),
    )
    return rec, {label: details[label]["v"] for label in details}


def _load_vvo(run: Run, record: dict) -> dict:
    meta, arrays = read_npz(run.out / "vvo.npz", "VVO results")
    return {label: arrays[f"v_{i}"] for i, label in enumerate(meta["labels"])}


# ---- stage: VVC (Table 3) ----------------------------------------------------------------


def _vvc_rules(run: Run, sc: StageData, models: dict) -> tuple[dict, dict, dict]:
    s = run.settings
    lin = run.target.linear_label
    rule_models = {
        NN: models[NN],
        NN_DENSE: models[NN_DENSE],
        LS: models[LS],
        lin: models[lin],
        AC_REFERENCE: "ac",
    }
    rules, histories, seconds = {}, {}, {}
    for label, m in rule_models.items():
        rules[label], hist = train_vvc(
            m,
            run.feeder,
            sc.vvc_train,
            epochs=s["vvc_epochs"],
            batch_size=s["vvc_batch"],
            learning_rate=s["vvc_lr"],
            eps=s["vvc_eps"],
            key=jax.random.PRNGKey(run.seed + 2),
            progress=run.progress,
        )
        histories[label], seconds[label] = hist["loss"], hist["seconds"]
        save_model(run.out / f"rule_{file_key(label)}.npz", rules[label])
    rules[run.target.default_rule] = ieee1547_default(run.feeder, s["vvc_eps"])
    return rules, histories, seconds


def _vvc(run: Run, sc: StageData, models: dict) -> tuple[dict, dict]:
    eps, simbench_run = run.settings["vvc_eps"], run.target.profiles is not None
    rules, histories, seconds = _vvc_rules(run, sc, models)
    stats = {
        label: dict(
            spectral_radius=float(spectral_radius(r, run.feeder)),
            violations=check_rule(r, run.feeder, eps),
            active=active_constraints(r, run.feeder, eps),
        )
        for label, r in rules.items()
    }
    for label, st in stats.items():
        if any(st["violations"].values()):
            raise RuntimeError(f"Rule {label!r} violates its constraints: {st['violations']}")
    window = VVC_WINDOW if isinstance(sc.vvc_test, Profiles) else None  # a factored year
    table, kept = evaluate_vvc(
        run.feeder,
        rules,
        sc.vvc_test,
        eps=eps,
        limits=simbench_run,
        reduce=lambda v: _vvc_summary(v, sc.profile_vvc),
        window=window,
    )
    if simbench_run:  # the training loss beside the reported metric
        table = dataclasses.replace(
            table,
            columns=(*table.columns, MSE_COLUMN),
            formats=(*table.formats, ".3e"),
            rows=tuple((k, (*vals, kept[k]["mse"])) for k, vals in table.rows),
        )
    bands = {f"{b}_{i}": s[b] for b in _BANDS for i, s in enumerate(kept.values())}
    atomic_savez(run.out / "vvc.npz", {"labels": list(kept)}, **bands)
    mean = table.column("mean |v-1| (%)")
    rec = dict(
        table=table.as_dict(),
        histories=histories,
        train_seconds=seconds,
        rules=stats,
        gap_to_ac_trained_pct={k: mean[k] - mean[AC_REFERENCE] for k in mean},
        files=[f"rule_{k}.npz" for k in RULE_KEYS.values()] + ["vvc.npz"],
        summary="trained in "
        + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items())
        + "; mean |v-1| "
        + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()),
    )
    return rec, (rules, _bands(kept.keys(), bands))


_BANDS = ("vmax", "vmin", "profile")
# Table 3's scenarios solved at a time on a factored year (a whole grid's): 2,048 rows of
# 5,478 buses are 180 MB of loads, against 766 MB for its 8,736 held-out quarter-hours.
VVC_WINDOW = 2048


def _vvc_summary(v: np.ndarray, profile: int) -> dict:
    """What the job keeps of one Table 3 row's equilibrium voltages `(B, N)`: each
    scenario's highest and lowest voltage, the plotted scenario's profile and the mean
    squared deviation (the whole array is 383 MB a row on the rural MV+LV grid)."""
    # the profile is copied: a view of one row would keep the whole array alive
    return dict(
        vmax=v.max(axis=1),
        vmin=v.min(axis=1),
        profile=v[profile].copy(),
        mse=float(np.mean((v - 1) ** 2)),
    )


def _bands(labels, arrays) -> dict:
    return {label: {k: arrays[f"{k}_{i}"] for k in _BANDS} for i, label in enumerate(labels)}


def _load_vvc(run: Run, record: dict) -> tuple[dict, dict]:
    labels = (NN, NN_DENSE, LS, run.target.linear_label, AC_REFERENCE)
    rules = {label: load_model(run.out / f"rule_{file_key(label)}.npz") for label in labels}
    rules[run.target.default_rule] = ieee1547_default(run.feeder, run.settings["vvc_eps"])
    meta, arrays = read_npz(run.out / "vvc.npz", "VVC results")
    return rules, _bands(meta["labels"], arrays)


# ---- the run -------------------------------------------------------------------------------


def run_reproduce(
    feeder_name: str = "ieee33",
    out: str | Path = "results",
    *,
    seed: int = 0,
    quick: bool = False,
    force: bool = False,
    progress: bool | None = None,
    log: Callable[[str], None] = print,
    profiles=None,
    source: str | None = None,
) -> dict:
    """Run the whole pipeline; returns the `results.json` content.

    **Arguments:**

    - `feeder_name`: a built-in feeder (`"ieee33"`, ...), `"simbench:CODE"`,
        `"pandapower:PATH"` or `"opendss:PATH"`.
    - `out`: the output directory (cache, `results.json`, `report.md`, PNG plots).
    - `seed`: the single integer every dataset and key derives from.
    - `quick`: smaller data and fewer epochs, the same code paths.
    - `force`: recompute every stage.
    - `progress`: progress bars (default: only on a terminal).
    - `log`: where the one line per stage (and the summary) goes.
    - `profiles`: a profile table (CSV or Parquet) for a `pandapower:PATH` network.
    - `source`: an OpenDSS circuit's recipe: `"year"` (its own load shapes; the
        default where it has them) or `"random"` (per-port random snapshots).

    **Raises:**

    `ValueError` for an unknown feeder; [`OutputError`][] if `out` is not writable.
    """
    t_start = time.perf_counter()
    target = resolve_target(feeder_name, profiles, source)
    out = prepare_output(out)
    settings = settings_for(feeder_name, seed, quick, target.recipe)
    run = Run(target, settings, out, progress)
    cache = StageCache(out, cache_key(target, settings), force, log)
    year = target.recipe == "year"
    _, sc = cache.run(
        "data",
        lambda: (_data_simbench if year else _data_paper)(run),
        lambda r: (_load_simbench if year else _load_paper)(run, r),
    )
    rec1, models = cache.run(
        "surrogates", lambda: _surrogates(run, sc), lambda r: _load_surrogates(run, r)
    )
    # The surrogates are fitted: their training data (394 MB on 1-MVLV-rural) is not held
    # through the VVO and VVC stages.
    sc = dataclasses.replace(sc, train1=None)
    rec2, vvo_v = cache.run("vvo", lambda: _vvo(run, sc, models), lambda r: _load_vvo(run, r))
    rec3, (rules, bands) = cache.run(
        "vvc", lambda: _vvc(run, sc, models), lambda r: _load_vvc(run, r)
    )
    t0 = time.perf_counter()
    reporting.plots(run, sc, models, vvo_v, rules, bands, rec1, rec3)
    field = reporting.settings(run, rules)
    results = reporting.results_json(run, rec1, rec2, rec3, cache, _versions(), _device(), field)
    results["timings"]["report"] = time.perf_counter() - t0
    results["wall_seconds"] = time.perf_counter() - t_start
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True))
    text = reporting.report(results)
    atomic_write_text(out / "report.md", text)
    log(
        f"[report] wrote {out / 'results.json'}, {out / 'report.md'} and the plots "
        f"({results['wall_seconds']:.1f} s in all)"
    )
    for key in ("table1", "table2", "table3"):
        log("\n" + Table.from_dict(results["tables"][key]).markdown())
    return results


def _device() -> dict:
    return dict(_devices(), host=platform.node(), cpu=platform.processor())
