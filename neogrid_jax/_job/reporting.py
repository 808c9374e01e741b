"""The main job's outputs: plots, `results.json` and `report.md` (see `reproduce`)."""

from __future__ import annotations

import json

import numpy as np

from .._field import distance_unit, export_settings, settings_table
from .._metrics import Table
from .._tree_mlp import feeder_tree
from .._vvo.exact import REFERENCE_RTOL
from .plots import (
    plot_curves,
    plot_duration_curves,
    plot_parity,
    plot_partition,
    plot_profile,
    plot_rules,
    plot_settings,
    plot_week,
)
from .spec import (
    AC_REFERENCE,
    MSE_COLUMN,
    NN,
    NN_DENSE,
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLE3,
    file_key,
)

MEAN = "mean |v-1| (%)"


def plots(run, sc, models, vvo_v, rules, bands, rec1, rec3) -> list[str]:
    """Write every figure of the run; returns their file names."""
    t, out, feeder = run.target, run.out, run.feeder
    k = sc.profile_vvo
    profiles = {"No correction": vvo_v["No correction"][k]}
    profiles.update({f"VVO {lab}": v[k] for lab, v in vvo_v.items() if lab != "No correction"})
    profiles.update(
        {f"VVC {lab}": b["profile"] for lab, b in bands.items() if lab != "No correction"}
    )
    which = (
        "test scenario 80"
        if t.profiles is None
        else f"the hottest VVO {t.profiles.step_name.rstrip('s')}"
    )
    if t.multiphase:  # wording, and fewer lines: a panel per phase holds them all
        keep = {
            k: v
            for k, v in profiles.items()
            if k in ("No correction", f"VVO {NN}", f"VVC {NN}", f"VVC {AC_REFERENCE}")
        }
        title = f"{feeder.name}: exact unbalanced voltages, {which}, before and after control"
    else:
        keep = profiles
        numbering = "paper" if t.bus_offset else "pandapower"
        title = f"{feeder.name}: exact AC voltages, {which} ({numbering} bus numbering)"
    plot_profile(feeder, keep, out / "voltage_profile.png", title=title, bus_offset=t.bus_offset)
    plot_rules(
        {t.default_rule: rules[t.default_rule], NN: rules[NN], AC_REFERENCE: rules[AC_REFERENCE]},
        out / "vvc_rules.png",
        reference=t.default_rule,
    )
    plot_parity(
        sc.test1.v,
        models[NN](sc.test1.p, sc.test1.q),
        out / "nn_parity.png",
        title=f"{NN} vs exact AC voltages",
    )
    plot_curves(
        {
            f"{NN_DENSE} (min-max scaled MSE)": rec1["nn_history"],
            f"{NN} (residual MSE in units of its scale^2)": rec1["tree_history"],
        },
        out / "nn_training.png",
        xlabel="thousand steps",
        ylabel="training loss",
        title="NN surrogates' training (mean loss per 1000 steps)",
    )
    plot_curves(
        {f"VVC {k}": v for k, v in rec3["histories"].items()},
        out / "vvc_training.png",
        ylabel="mean ||v* - 1||^2 (model's own equilibrium)",
        title="VVC rule training",
    )
    tree = models[NN]
    plot_partition(
        feeder_tree(feeder),
        tree.partition(),
        out / "tree_partition.png",
        title=f"{feeder.name}: the blocks of {NN} ({tree.hidden} units each)",
    )
    names = [
        "voltage_profile.png",
        "vvc_rules.png",
        "nn_parity.png",
        "nn_training.png",
        "vvc_training.png",
        "tree_partition.png",
    ]
    if t.profiles is not None:
        plot_duration_curves(
            {lab: b["vmax"] for lab, b in bands.items()},
            out / "voltage_duration.png",
            unit=t.profiles.step_name,
            title=f"{feeder.name}: max bus voltage per held-out "
            f"{t.profiles.step_name.rstrip('s')}, "
            "sorted (exact AC)",
        )
        steps = sc.vvc_test_steps
        week = t.profiles.subset(steps).week()
        rows = week == week[sc.profile_vvc]
        times = t.profiles.subset(steps[rows]).times()
        keep = ("No correction", t.default_rule, NN, AC_REFERENCE)
        plot_week(
            times,
            {lab: (bands[lab]["vmax"][rows], bands[lab]["vmin"][rows]) for lab in keep},
            out / "held_out_week.png",
            title=f"{feeder.name}: held-out week {int(week[sc.profile_vvc])}, max and min "
            "bus voltage (exact AC)",
        )
        names += ["voltage_duration.png", "held_out_week.png"]
    return names


SETTINGS_HEAD = 5  # rows of the NN rule's settings table in the report
HEAD_COLUMNS = (
    "device",
    "phases",
    "nominal_kV",
    "q_hat_kvar",
    "V1_pu",
    "V2_pu",
    "V3_pu",
    "V4_pu",
    "Q1_kvar",
    "Q4_kvar",
    "stability_margin",
)


def settings(run, rules) -> dict:
    """Write every rule's per-inverter settings into `settings/` (CSV, JSON and, for an
    OpenDSS feeder, an InvControl script) and the NN rule's curves as a figure; returns
    the files per rule and the first rows of the NN rule's table."""
    folder = run.out / "settings"
    files, head = {}, {}
    for label, rule in rules.items():
        key = "default" if label == run.target.default_rule else file_key(label)
        written = export_settings(rule, run.feeder, folder, label=key, circuit=run.target.circuit)
        files[label] = [f"settings/{p.name}" for p in written.values()]
        if label == NN:
            table = settings_table(rule, run.feeder)
            head = {k: v[:SETTINGS_HEAD] for k, v in table.items()}
            plot_settings(
                table,
                run.out / "settings_curves.png",
                distance_unit=distance_unit(run.feeder),
                title=f"{run.feeder.name}: {NN} rule, every inverter's curve",
            )
    return dict(files=files, head=head, n=run.feeder.n_der)


def _settings_lines(st: dict) -> list[str]:
    head = st["head"]
    rows = list(zip(*(head[k] for k in HEAD_COLUMNS)))
    fmt = lambda x: f"{x:.4g}" if isinstance(x, float) else "" if x is None else str(x)  # noqa: E731
    lines = [
        "## Inverter settings (IEEE 1547-2018 volt-var)",
        "",
        f"Every rule's settings for all {st['n']} inverters are in `settings/`: "
        + "; ".join(f"{k}: " + ", ".join(f"`{p}`" for p in v) for k, v in st["files"].items())
        + ". The first rows of the NN rule's (V in p.u. of the inverter's nominal voltage, "
        "Q in kvar, injection positive; the curve is flat beyond V1 and V4):",
        "",
        "| " + " | ".join(HEAD_COLUMNS) + " |",
        "|" + "---|" * len(HEAD_COLUMNS),
    ]
    lines += ["| " + " | ".join(fmt(x) for x in row) + " |" for row in rows]
    return [*lines, "", "![every inverter's curve](settings_curves.png)", ""]


def results_json(run, rec1, rec2, rec3, cache, versions, device, field=None) -> dict:
    """The content of `results.json`."""
    f, t = run.feeder, run.target
    feeder = dict(
        name=f.name,
        hash=f.fingerprint(),
        n_bus=f.n_bus,
        n_der=f.n_der,
        description=t.description,
        paper=t.paper,
        multiphase=t.multiphase,
        der_buses=[f.bus_names[i] for i in np.asarray(f.der_buses)],
        q_min=np.asarray(f.q_min).tolist(),
        q_max=np.asarray(f.q_max).tolist(),
        q_hat=np.asarray(f.q_hat).tolist(),
    )
    return dict(
        settings=run.settings,
        feeder=feeder,
        tables=dict(table1=rec1["table"], table2=rec2["table"], table3=rec3["table"]),
        vvo_scenarios=rec2["scenarios"],
        vvo_gap_to_reference_pct=rec2["gap_to_reference_pct"],
        vvo_binaries=rec2["binaries"],
        vvo_fallbacks=rec2["fallbacks"],
        vvo_reference=rec2.get("reference"),
        surrogates=dict(tree=rec1.get("tree")),
        vvc_gap_to_ac_trained_pct=rec3["gap_to_ac_trained_pct"],
        vvc_rules=rec3["rules"],
        vvc_train_seconds=rec3["train_seconds"],
        default_rule=t.default_rule,
        versions=versions,
        device=device,
        timings=dict(cache.timings),
        cached=dict(cache.cached),
        peak_rss_bytes=dict(cache.peak_rss),
        inverter_settings=field,
    )


def _paper_cells(paper: dict | None, fmt: str) -> tuple[str, dict] | None:
    if paper is None:
        return None
    return "paper", {
        k: ", ".join(format(float(x), fmt) for x in np.atleast_1d(v)) for k, v in paper.items()
    }


def _order(table: Table, column: str) -> tuple[list[str], str]:
    """The rows sorted by a column, and that order as text."""
    vals = table.column(column)
    labels = sorted(vals, key=vals.get)
    return labels, " < ".join(f"{k} ({vals[k]:.4g})" for k in labels)


def _feeder_line(f: dict) -> str:
    qh = np.asarray(f["q_hat"])
    qmin, qmax = np.asarray(f["q_min"]), np.asarray(f["q_max"])
    if np.ptp(qh) == 0 and np.ptp(qmin) == 0 and np.ptp(qmax) == 0:
        lim = f"{qmin[0]:g} / {qmax[0]:g} MVAr per DER, VVC capacity {qh[0]:g} MVAr"
    else:
        lim = (
            f"per DER, q_hat from {qh.min():.3g} to {qh.max():.3g} MVAr (total {qh.sum():.3g}), "
            f"q_min from {qmin.min():.3g} to {qmin.max():.3g}, q_max = q_hat"
        )
    buses = ", ".join(str(b) for b in f["der_buses"])
    where = "ports" if f.get("multiphase") else "pandapower buses"
    return f"{f['description']}. DERs at {where} {buses}; VVO limits {lim}."


def _tree_lines(tree: dict | None) -> list[str]:
    """What the topology-aware network is on this grid, beside the dense one."""
    if not tree:
        return []
    par = tree["parameters"]
    return [
        f"{NN}: the least-squares map plus {tree['blocks']} blocks of at most "
        f"{tree['largest_block']} buses, {tree['hidden']} ReLU units each ({tree['units']} "
        f"units, {par['correction']:,} correction parameters on top of the linear part's "
        f"{par['linear']:,}); {NN_DENSE}: {tree['dense_parameters']:,} parameters.",
        "",
    ]


def _binaries_lines(results: dict) -> list[str]:
    """Each ReLU network's MILP: free binaries, and fallbacks to the plain MILP."""
    return [
        f"{label} MILP: {b['interval']:.1f} binaries free under interval bounds, "
        f"{b['solved']:.1f} after bound tightening (mean per scenario); fallbacks to the plain "
        f"MILP: {results['vvo_fallbacks'].get(label, 0)}."
        for label, b in results["vvo_binaries"].items()
    ]


def _reference_line(ref: dict | None) -> list[str]:
    """The exact-AC reference's reproducibility, when the record has it."""
    if ref is None:
        return []
    return [
        f"Exact-AC reference: {ref['not_reproducible']} scenarios where its two starts "
        f"disagree by more than {REFERENCE_RTOL:g} relative (the better start kept, a local "
        "optimum); "
        f"largest gap between the starts' objectives {ref['max_start_gap']:.2e}."
    ]


def report(results: dict) -> str:
    """`report.md`: the three tables, their notes, and the settings."""
    s, dev, f = results["settings"], results["device"], results["feeder"]
    paper = f.get("paper", False)
    t1, t2, t3 = (Table.from_dict(results["tables"][k]) for k in ("table1", "table2", "table3"))
    gaps2 = results["vvo_gap_to_reference_pct"]
    gaps3 = results["vvc_gap_to_ac_trained_pct"]
    simbench_run = MSE_COLUMN in t3.columns
    parts = [
        "# neogrid-jax: NEO-Grid reproduction report",
        "",
        f"Feeder `{f['name']}` ({f['n_bus']} {'ports' if f.get('multiphase') else 'buses'}, "
        f"{f['n_der']} DERs), seed {s['seed']}, "
        f"{'quick' if s['quick'] else 'full'} run; device {dev['platform']} ({dev['kind']}); "
        f"wall time {results['wall_seconds']:.0f} s.",
        "Every voltage in Tables 2 and 3 is an exact AC power-flow voltage"
        + (" (the unbalanced multiphase power flow)." if f.get("multiphase") else "."),
        "",
        _feeder_line(f),
        "",
        "## Table 1: surrogate test-set voltage MSE (p.u.^2)",
        "",
        t1.markdown(_paper_cells(PAPER_TABLE1 if paper else None, ".2e")),
        "",
        *_tree_lines(results.get("surrogates", {}).get("tree")),
        f"## Table 2: VVO ({results['vvo_scenarios']})",
        "",
        t2.markdown(_paper_cells(PAPER_TABLE2 if paper else None, ".2f")),
        "",
        "Gap of each row's mean deviation to the exact-AC optimum (percentage points): "
        + ", ".join(f"{k} {v:+.3f}" for k, v in gaps2.items())
        + ".",
        *_binaries_lines(results),
        *_reference_line(results.get("vvo_reference")),
        "",
        f"## Table 3: VVC ({s['vvc_epochs']} epochs)",
        "",
        t3.markdown(_paper_cells(PAPER_TABLE3 if paper else None, ".2f")),
        "",
        "Gap of each row's mean deviation to the AC-trained rule (percentage points): "
        + ", ".join(f"{k} {v:+.3f}" for k, v in gaps3.items())
        + ".",
        "Spectral radius of diag(alpha) X_DD per rule: "
        + ", ".join(f"{k} {v['spectral_radius']:.3f}" for k, v in results["vvc_rules"].items())
        + ".",
        "DERs on each kind of bound (v_ref / delta / sigma / q_bar / stability): "
        + "; ".join(
            f"{k} " + " / ".join(str(n) for n in v["active"].values())
            for k, v in results["vvc_rules"].items()
        )
        + ".",
    ]
    if simbench_run:
        (mean_rows, by_mean), (mse_rows, by_mse) = _order(t3, MEAN), _order(t3, MSE_COLUMN)
        parts += ["", f"Order by the reported mean |v-1|: {by_mean}."]
        if mean_rows != mse_rows:
            parts += [f"The training loss orders the rows differently: {by_mse}."]
    if results.get("inverter_settings"):
        parts += ["", *_settings_lines(results["inverter_settings"])]
    parts += ["", "## Settings", "", "```json", json.dumps(s, indent=2), "```"]
    return "\n".join(parts) + "\n"
