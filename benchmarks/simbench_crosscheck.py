"""Cross-check a trained volt-var rule on one held-out day of a SimBench grid with pandapower.

Loads the NN-trained rule of a `neogrid reproduce --feeder simbench:CODE` run (default: the
IEEE 1547 rule when no run is given), takes one held-out day (the hottest, as Table 2 does),
and solves its 96 quarter-hours three ways, side by side:

1. `ng.closed_loop("ac", ...)`, the library's exact closed loop (all 96 at once);
2. `ng.pandapower_loop`: pandapower's `DERController` with a `QVCurve`, one
   `runpp(run_control=True)` per quarter-hour;
3. `pandapower.timeseries.run_timeseries` with `ConstControl`s writing the per-bus net
   loads and the same `DERController`s, logging `res_bus.vm_pu`.

Prints the max |dv| of 2 and 3 against 1 (the bar is 1e-6 p.u. at every bus and step) and
the time per quarter-hour of each.

    python benchmarks/simbench_crosscheck.py [--code 1-LV-rural1--2-sw] [--out results/lv]
"""

import argparse
import json
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402
from neogrid_jax.internal import (  # noqa: E402
    pandapower_der_net as _pandapower_der_net,
    simbench_net,
)


def timeseries_loop(net, feeder, rule, p, q):
    import pandapower as pp
    import pandas as pd
    from pandapower.control import ConstControl
    from pandapower.timeseries import OutputWriter, run_timeseries
    from pandapower.timeseries.data_sources.frame_data import DFData

    net, loads, _ = _pandapower_der_net(net, feeder, rule, damping=1.5)
    source = DFData(
        pd.DataFrame(np.hstack([p, q]), columns=[f"p{i}" for i in loads] + [f"q{i}" for i in loads])
    )
    ConstControl(
        net,
        "load",
        "p_mw",
        loads,
        data_source=source,
        profile_name=[f"p{i}" for i in loads],
        order=0,
    )
    ConstControl(
        net,
        "load",
        "q_mvar",
        loads,
        data_source=source,
        profile_name=[f"q{i}" for i in loads],
        order=0,
    )
    writer = OutputWriter(net, time_steps=range(p.shape[0]), output_path=None)
    writer.log_variable("res_bus", "vm_pu")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_timeseries(
            net,
            time_steps=range(p.shape[0]),
            verbose=False,
            run=pp.runpp,
            algorithm="nr",
            tolerance_mva=1e-10,
            init="auto",
            max_iteration=50,
            max_iter=300,
            recycle=False,
        )
    vm = writer.output["res_bus.vm_pu"]
    return vm[list(feeder.bus_names)].to_numpy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--code", default="1-LV-rural1--2-sw")
    ap.add_argument("--out", default=None, help="a neogrid reproduce output folder")
    args = ap.parse_args()
    feeder, year = ng.simbench(args.code)
    net = simbench_net(args.code)
    if args.out is not None:
        out = Path(args.out)
        rule = ng.load_model(out / "rule_nn.npz")
        _, sel = internal.read_npz(out / "selection.npz", "selection")
        day = int(sel["hot_day"][0])
        label = f"NN-trained rule of {out}"
    else:
        rule = ng.ieee1547_default(feeder)
        _, test = year.split_weeks()
        vmax = np.asarray(ng.power_flow(feeder, test.p, test.q).v).max(axis=1)
        day = int(test.day()[int(np.argmax(vmax))])
        label = "IEEE 1547 default rule"
    rows = np.nonzero(year.day() == day)[0]
    p, q = np.asarray(year.p)[rows], np.asarray(year.q)[rows]
    sol = ng.closed_loop("ac", feeder, rule, p, q)  # compile
    t0 = time.perf_counter()
    sol = ng.closed_loop("ac", feeder, rule, p, q)
    v = np.asarray(jax.block_until_ready(sol.v))
    t_ng = (time.perf_counter() - t0) / len(rows)
    t0 = time.perf_counter()
    ref = ng.pandapower_loop(net, feeder, rule, p, q).v
    t_pp = (time.perf_counter() - t0) / len(rows)
    t0 = time.perf_counter()
    ts = timeseries_loop(net, feeder, rule, p, q)
    t_ts = (time.perf_counter() - t0) / len(rows)
    result = dict(
        code=args.code,
        rule=label,
        day=day,
        quarter_hours=len(rows),
        max_dv_der_controller=float(np.max(np.abs(ref - v))),
        max_dv_run_timeseries=float(np.max(np.abs(ts - v))),
        seconds_per_quarter_hour=dict(neogrid=t_ng, der_controller=t_pp, run_timeseries=t_ts),
        max_v=float(v.max()),
    )
    print(json.dumps(result, indent=2))
    print(
        f"| method | s per quarter-hour | max abs dv vs neogrid-jax (p.u.) |\n|---|---:|---:|\n"
        f"| ng.closed_loop('ac') | {t_ng:.2e} | - |\n"
        f"| pandapower DERController (runpp per step) | {t_pp:.3f} | "
        f"{result['max_dv_der_controller']:.1e} |\n"
        f"| pandapower run_timeseries | {t_ts:.3f} | {result['max_dv_run_timeseries']:.1e} |"
    )


if __name__ == "__main__":
    main()
