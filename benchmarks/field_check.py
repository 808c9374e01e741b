"""The exported settings in the tools that run the user's studies, against the library.

1. OpenDSS snapshots: the rule's `invcontrol_<model>.dss` redirected after the circuit,
   OpenDSS's own control loop (`ControlMode=STATIC`, taps frozen), against
   `ng.closed_loop("ac")` on the same scenario, on IEEE 13, 37 and 123 at a grid of load
   and PV levels (night included), and on IEEE 13 with line-to-line sites on two-phase
   buses. Bars: 1e-8 p.u. on every node, 1e-5 kvar on every inverter. The same with OpenDSS's default InvControl settings (VARAVAL, its own
   tolerances and damping, no flat curve ends), for comparison.
1b. A circuit whose DER sites are its own PVSystems (IEEE 13 on IEEE 123's year): the PV
   read into the year against OpenDSS's own PVSystems, and OpenDSS's yearly loop with the
   exported script over held-out days against the library. Bar: 1e-7 p.u.
2. A year of IEEE 123 (its own shapes): the library's closed loop with the rule at every
   DER against OpenDSS's yearly solution with the exported InvControls, side by side,
   with the tuned settings and with OpenDSS's defaults. Goal: 100x OpenDSS at equal
   accuracy.
3. pandapower: `ng.to_pandapower` on the original SimBench net (its ConstControls kept),
   `run_timeseries(recycle=False)` over a held-out day, against the library's closed loop
   over the same steps, with pandapower's own `DERController` and with
   `absolute_tolerance=True` (the same controller, its convergence test absolute). Bar:
   1e-7 p.u. at every step.
4. The pandapower JSON round trip: `neogrid reproduce --quick` on a SimBench grid and on
   the same net saved with `to_json` plus its year as a CSV table give the same tables.

    python benchmarks/field_check.py [--rules DIR] [--codes 1-LV-rural1--2-sw,...]
        [--only opendss|pvsystems|year|pandapower|roundtrip] [--year-steps 8760]
        [--pv-days 7]

`--rules DIR` takes the trained rules of a `neogrid reproduce --feeder ieee13` (or 37,
123) run from `DIR/<feeder>/rule_*.npz` where present; otherwise each feeder uses the
IEEE 1547 default rule and a projected rule whose settings differ per inverter.
"""

import argparse
import re
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
import neogrid_jax.internal as ngi  # noqa: E402

LEVELS = [(load, pv) for load in (0.3, 0.7, 1.0, 1.4) for pv in (0.0, 0.5, 1.5, 2.5)]
# OpenDSS's defaults: the settings the export tunes, taken out again.
TUNED = re.compile(
    r" (RefReactivePower|voltage_curvex_ref|deltaQ_factor|VarChangeTolerance|"
    r"VoltageChangeTolerance|hysteresis_offset)=\S+"
)


def varied_rule(feeder, seed=0):
    rng = np.random.default_rng(seed)
    d = feeder.n_der
    rule = ng.VoltVarRule(
        jnp.asarray(rng.uniform(0.97, 1.03, d)),
        jnp.asarray(rng.uniform(0.0, 0.03, d)),
        jnp.asarray(rng.uniform(0.05, 0.12, d)),
        jnp.asarray(np.asarray(feeder.q_hat) * rng.uniform(0.5, 1.0, d)),
    )
    return ng.project_rule(rule, feeder)


def rules_for(feeder, name, rules_dir):
    rules = {"IEEE 1547 default": ng.ieee1547_default(feeder), "varied": varied_rule(feeder)}
    if rules_dir is not None:
        for key in ("nn", "ac"):
            path = Path(rules_dir) / name / f"rule_{key}.npz"
            if path.exists():
                rules[f"trained ({key})"] = ng.load_model(path)
    return rules


def defaults_script(feeder, rule):
    """The exported script with OpenDSS's own InvControl defaults (VARAVAL, its tolerances
    and damping, the curve without flat ends) in place of the tuned settings."""
    lines = []
    for line in ng.invcontrol_script(rule, feeder).splitlines():
        if line.startswith("New InvControl."):
            line = TUNED.sub("", line)
        if line.startswith("New XYCurve."):
            xs = line.split("Xarray=[")[1].rstrip("]").split()[1:-1]
            line = (
                line.split(" npts=")[0] + " npts=4 Yarray=[1 0 0 -1] Xarray=[" + " ".join(xs) + "]"
            )
        lines.append(line.replace("Set MaxControlIter=1000", "Set MaxControlIter=100"))
    return "\n".join(lines) + "\n"


def opendss_snapshots(rules_dir):
    print("## OpenDSS snapshots: InvControl in OpenDSS's own loop vs ng.closed_loop('ac')\n")
    print(
        f"{len(LEVELS)} scenarios per rule: load x {{0.3, 0.7, 1.0, 1.4}} of nominal, PV x "
        "{0, 0.5, 1.5, 2.5} of each site's load kVA (0 = night).\n"
    )
    print(
        "| feeder | rule | max abs dv (p.u.) | max abs dq (kvar) | OpenDSS control iterations "
        "(mean) | ours (s; the first row compiles) | OpenDSS (s) | defaults: max abs dq (kvar) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    worst_v = worst_q = 0.0
    feeders = {
        "ieee13": ng.ieee13(),
        "ieee13, line-to-line on two-phase buses": ng.ieee13(
            der=["646.2.3", "684.1.3", "671.1.2", "675.1"], q_hat=0.05
        ),
        "ieee37": ng.ieee37(),
        "ieee123": ng.ieee123(),
    }
    for name, feeder in feeders.items():
        p, q, der_p = ngi.level_scenarios(feeder, LEVELS)
        for label, rule in rules_for(feeder, name, rules_dir).items():
            t0 = time.perf_counter()
            ours = ng.closed_loop("ac", feeder, rule, p, q)
            jax.block_until_ready(ours.v)
            t1 = time.perf_counter()
            theirs = ng.opendss_loop(feeder, rule, p, q, der_p=der_p)
            t2 = time.perf_counter()
            dv = np.abs(np.asarray(ours.v) - np.asarray(theirs.v))
            dq = 1e3 * np.abs(np.asarray(ours.q_g) - np.asarray(theirs.q_g))
            dflt = ng.opendss_loop(
                feeder, rule, p, q, der_p=der_p, script=defaults_script(feeder, rule)
            )
            dflt = 1e3 * np.abs(np.asarray(dflt.q_g) - np.asarray(ours.q_g))
            worst_v, worst_q = max(worst_v, dv.max()), max(worst_q, dq.max())
            ok = bool(np.all(np.asarray(theirs.result._value) == 0))
            print(
                f"| {name} | {label} | {dv.max():.1e} | {dq.max():.1e} | "
                f"{np.mean(np.asarray(theirs.steps)):.0f}{'' if ok else ' (not all settled)'} | "
                f"{t1 - t0:.2f} | {t2 - t1:.2f} | {dflt.max():.2g} |"
            )
    print(f"\nworst: {worst_v:.1e} p.u. (bar 1e-8), {worst_q:.1e} kvar (bar 1e-5)\n")


def own_pvsystems(days):
    """IEEE 13 with DER sites on the circuit's own PVSystems, on IEEE 123's year (every load
    on PaperLoadShape.txt, every PVSystem's irradiance on PVShape.dss): a single-phase one
    (cut-in 10 %), a three-phase one derated by temperature (P-TCurve on a daily TShape,
    %Pmpp 95) and a line-to-line one on the two-phase bus 646. The PV read into the year
    against OpenDSS's own PVSystem output, then OpenDSS's yearly loop with the exported
    script (the single-phase PVSystems controlled in place, the three-phase one replaced
    by one PVSystem per site) against the library."""
    import tempfile

    folder = ng.circuit_path("ieee123").parent
    temp = 15 + 20 * np.clip(np.sin((np.arange(24) - 8) / 24 * 2 * np.pi), -0.3, None)
    with tempfile.TemporaryDirectory() as tmp:
        master = Path(tmp) / "pv13.dss"
        master.write_text(
            f'redirect "{ng.circuit_path("ieee13")}"\n'
            f'New Loadshape.paper npts=8760 interval=1 mult=(file="{folder / "PaperLoadShape.txt"}")\n'
            f'redirect "{folder / "PVShape.dss"}"\n'
            "New Tshape.temp npts=24 interval=1 temp=[" + " ".join(f"{t:.2f}" for t in temp) + "]\n"
            "New XYCurve.pt npts=4 xarray=[0 25 75 100] yarray=[1.2 1.0 0.8 0.6]\n"
            "Batchedit Load..* yearly=paper\n"
            "New PVSystem.pv1 phases=1 bus1=675.1 kV=2.4 kVA=300 Pmpp=280 irradiance=1 yearly=pvshape "
            "%cutin=10 %cutout=10\n"
            "New PVSystem.pv3 phases=3 bus1=671 kV=4.16 kVA=900 Pmpp=950 irradiance=1 daily=pvshape "
            "Tdaily=temp P-TCurve=pt %Pmpp=95\n"
            "New PVSystem.pvd phases=1 bus1=646.2.3 conn=delta kV=4.16 kVA=150 Pmpp=140 irradiance=1 "
            "yearly=pvshape\n"
        )
        feeder = ng.from_opendss(master)
        year = ng.profiles_from_opendss(feeder, master)
        _, test = year.split_weeks()
        idx = np.asarray(test.step)[: 24 * days]  # the first held-out days
        print(
            f"## Own PVSystems: IEEE 13 with {feeder.n_der} DER sites on 3 PVSystems, "
            f"{len(idx)} held-out hours of IEEE 123's year\n"
        )
        der_p = np.asarray(year.der_p)[idx] * 1e3
        ours_kw = np.stack([der_p[:, 0], der_p[:, 1:4].sum(axis=1), der_p[:, 4]], axis=1)
        theirs_kw = ngi.opendss_engine.opendss_control(
            master,
            ["batchedit pvsystem..* enabled=yes", "set mode=yearly number=1"],
            read=["pvsystem.pv1", "pvsystem.pv3", "pvsystem.pvd"],
            steps=[[f"set hour={int(k)} sec=0"] for k in idx],
        ).kw
        print("| check | max abs difference | note |\n|---|---:|---|")
        print(
            f"| PV read into the year vs OpenDSS's own PVSystems (kW) | "
            f"{np.abs(ours_kw - theirs_kw).max():.1e} | peak {theirs_kw.max(axis=0).round(1)} kW |"
        )
        for label, rule in (
            ("IEEE 1547 default", ng.ieee1547_default(feeder)),
            ("varied", varied_rule(feeder)),
        ):
            ours = ng.closed_loop(
                "ac", feeder, rule, year.p[idx], year.q[idx], load_scale=year.load_scale[idx]
            )
            theirs = ng.opendss_year_loop(feeder, rule, idx, path=master)
            dv = np.abs(np.asarray(ours.v) - np.asarray(theirs.v)).max()
            dq = 1e3 * np.abs(np.asarray(ours.q_g) - np.asarray(theirs.q_g)).max()
            ok = bool(np.all(np.asarray(theirs.result._value) == 0))
            print(
                f"| OpenDSS yearly loop, {label} rule: port voltages (p.u.) / vars (kvar) | "
                f"{dv:.1e} / {dq:.1e} | {'all settled' if ok else 'NOT ALL SETTLED'}, vmax "
                f"{np.asarray(ours.v).max():.4f} |"
            )
    print("\n(bar 1e-7 p.u., as for the OpenDSS day)\n")


def pandapower_day(codes):
    import simbench as sb
    from pandapower.timeseries import OutputWriter, run_timeseries

    print("## pandapower: DERControllers from ng.to_pandapower in run_timeseries, a held-out day\n")
    print(
        "pandapower's own `DERController` tests convergence with `np.allclose(target, q, "
        "atol=max_q_error)`, whose relative tolerance (1e-5) dominates; "
        "`absolute_tolerance=True` adds the same controller with an absolute test.\n"
    )
    print(
        "| grid | DERs | steps | max abs dv, pandapower's test (p.u.) | max abs dv, absolute "
        "test (p.u.) | vmax ours (p.u.) | pandapower (s per step, absolute) | ours (ms per "
        "step) | ratio |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for code in codes:
        feeder, profiles = ng.simbench(code)
        _, test = profiles.split_weeks()
        steps = np.asarray(test.step)
        days = steps // 96
        v0 = ng.exact_power_flow(feeder, profiles.p[steps], profiles.q[steps]).v
        hottest = days[int(np.argmax(np.asarray(v0).max(axis=1)))]
        day = steps[days == hottest]
        rule = varied_rule(feeder, seed=3)
        t0 = time.perf_counter()
        ours = ng.closed_loop("ac", feeder, rule, profiles.p[day], profiles.q[day])
        jax.block_until_ready(ours.v)
        t1 = time.perf_counter()
        ours = ng.closed_loop("ac", feeder, rule, profiles.p[day], profiles.q[day])
        jax.block_until_ready(ours.v)
        ours_s = time.perf_counter() - t1
        dvs, pp_s = [], 0.0
        for absolute in (False, True):
            net = ngi.simbench_net(code)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                absolute_values = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
                sb.apply_const_controllers(net, absolute_values)
            ng.to_pandapower(net, feeder, rule, absolute_tolerance=absolute, var_ratio=0.44)
            writer = OutputWriter(
                net,
                time_steps=[int(s) for s in day],
                output_path=None,
                log_variables=[("res_bus", "vm_pu")],
            )
            t2 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                run_timeseries(
                    net,
                    time_steps=[int(s) for s in day],
                    recycle=False,
                    verbose=False,
                    tolerance_mva=1e-10,
                    max_iter=300,
                )
            pp_s = time.perf_counter() - t2
            vm = writer.output["res_bus.vm_pu"].loc[:, list(feeder.bus_names)].to_numpy()
            dvs.append(np.abs(vm - np.asarray(ours.v)).max())
        print(
            f"| {code} (day {int(hottest)}) | {feeder.n_der} | {len(day)} | {dvs[0]:.1e} | "
            f"{dvs[1]:.1e} | {np.asarray(ours.v).max():.4f} | {pp_s / len(day):.3f} | "
            f"{1e3 * ours_s / len(day):.2f} | {pp_s / ours_s:,.0f}x |"
        )
    print(
        "\n(bar 1e-7 p.u.; ours timed on a second, compiled call; the first call took "
        f"{t1 - t0:.1f} s on the last grid; the ratio against the absolute test's run)"
    )


def ieee123_year(steps):
    """A year of IEEE 123 with the exported rules at every DER: the library's exact closed
    loop against OpenDSS's yearly solution with the exported InvControls (the tuned
    settings, then OpenDSS's defaults), side by side."""
    feeder = ng.ieee123()
    year = ng.profiles_from_opendss(feeder)
    idx = np.arange(len(year))[:steps]
    rule = varied_rule(feeder)
    print(
        f"## A year of IEEE 123 ({len(idx)} hourly steps, {feeder.n_der} DERs): the library's "
        "closed loop vs OpenDSS's yearly solution with the exported InvControls\n"
    )
    args = (year.p[idx], year.q[idx])
    t0 = time.perf_counter()
    ours = ng.closed_loop("ac", feeder, rule, *args, load_scale=year.load_scale[idx])
    jax.block_until_ready(ours.v)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = ng.closed_loop("ac", feeder, rule, *args, load_scale=year.load_scale[idx])
    jax.block_until_ready(ours.v)
    ours_s = time.perf_counter() - t0
    rows = [("library, exact closed loop (compiled)", ours_s, 0.0, 0.0, float(np.mean(ours.steps)))]
    for label, script in (
        ("OpenDSS, exported settings", None),
        ("OpenDSS, its default InvControl settings", defaults_script(feeder, rule)),
    ):
        t0 = time.perf_counter()
        theirs = ng.opendss_year_loop(feeder, rule, idx, script=script)
        sec = time.perf_counter() - t0
        dv = np.abs(np.asarray(theirs.v) - np.asarray(ours.v)).max()
        dq = 1e3 * np.abs(np.asarray(theirs.q_g) - np.asarray(ours.q_g)).max()
        bad = np.asarray(theirs.result._value) != 0
        per_step = np.abs(np.asarray(theirs.v) - np.asarray(ours.v)).max(axis=1)
        note = ""
        if bad.any():
            note = (
                f" ({int(bad.sum())} steps unsettled: {idx[bad][:5].tolist()}; max abs dv "
                f"over the settled ones {per_step[~bad].max():.1e})"
            )
        rows.append((label + note, sec, dv, dq, float(np.mean(np.asarray(theirs.steps)))))
    print(
        "| run | seconds | ms per step | max abs dv to the library (p.u.) | max abs dq (kvar) "
        "| loop iterations (mean) | library's speed-up |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, sec, dv, dq, it in rows:
        print(
            f"| {label} | {sec:.2f} | {1e3 * sec / len(idx):.3f} | {dv:.1e} | {dq:.1e} | "
            f"{it:.1f} | {sec / ours_s:.1f}x |"
        )
    print(f"\n(the library's first call, compiling, took {first:.1f} s)\n")


def json_round_trip(code):
    """`neogrid reproduce --quick` on `simbench:CODE` and on the same net saved with
    `pandapower.to_json` plus its year as a profile table, same seed: the tables compared."""
    import json
    import tempfile

    import pandapower as pp
    import simbench as sb

    print(f"## The pandapower JSON round trip ({code}, --quick, seed 0)\n")
    with tempfile.TemporaryDirectory() as tmp:
        net = ngi.simbench_net(code)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            absolute = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
        pp.to_json(net, f"{tmp}/net.json")
        ng.save_profile_table(
            absolute, f"{tmp}/year.csv", start="2016-01-01T00:00", step_seconds=900
        )
        runs = {}
        for label, args in (
            ("simbench", ["--feeder", f"simbench:{code}"]),
            (
                "json + csv",
                ["--feeder", f"pandapower:{tmp}/net.json", "--profiles", f"{tmp}/year.csv"],
            ),
        ):
            t0 = time.perf_counter()
            code_ = ngi.main(
                ["reproduce", *args, "--quick", "--out", f"{tmp}/{label[:4]}", "--no-progress"]
            )
            assert code_ == 0, label
            with open(f"{tmp}/{label[:4]}/results.json") as fh:
                runs[label] = (json.load(fh)["tables"], time.perf_counter() - t0)

    def numbers(tables):  # the tables without their wall-clock columns
        return [
            [{k: v for k, v in row.items() if "solve (s)" not in k} for row in t["rows"]]
            for t in tables.values()
        ]

    same = numbers(runs["simbench"][0]) == numbers(runs["json + csv"][0])
    print("| run | seconds | tables |\n|---|---:|---|")
    for label, (_, sec) in runs.items():
        print(f"| {label} | {sec:.0f} | {'identical' if same else 'DIFFERENT'} (but solve times) |")
    print()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rules", default=None, help="a folder of reproduce runs, per feeder")
    ap.add_argument("--codes", default="1-LV-rural1--2-sw,1-MV-rural--2-sw")
    ap.add_argument(
        "--only", choices=("opendss", "pvsystems", "year", "pandapower", "roundtrip"), default=None
    )
    ap.add_argument("--pv-days", type=int, default=7)
    ap.add_argument("--year-steps", type=int, default=8760)
    args = ap.parse_args()
    if args.only in (None, "opendss"):
        opendss_snapshots(args.rules)
    if args.only in (None, "pvsystems"):
        own_pvsystems(args.pv_days)
    if args.only in (None, "year"):
        ieee123_year(args.year_steps)
    if args.only in (None, "pandapower"):
        pandapower_day([c for c in args.codes.split(",") if c])
    if args.only in (None, "roundtrip"):
        json_round_trip("1-LV-rural1--2-sw")


if __name__ == "__main__":
    main()
