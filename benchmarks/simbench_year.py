"""A SimBench year through the exact AC closed loop, against pandapower's DERController loop.

Side by side in one run, on the same quarter-hours and the same volt-var rule (the IEEE
1547 Category B default, projected; or a trained rule from a `neogrid reproduce` run):

- the whole year (35,136 quarter-hours) through `ng.closed_loop("ac", ...)`: wall time
  after a compiling warm-up, and per quarter-hour;
- pandapower's own `DERController` / `QVCurve` loop (`ng.pandapower_loop`) on
  `--pandapower-steps` quarter-hours spread over the year: time per quarter-hour, and the
  largest voltage difference to the library's equilibria there;
- the ratio of the two per-quarter-hour times.

    python benchmarks/simbench_year.py [--code 1-MV-rural--2-sw] [--rule results/mv/rule_nn.npz]
                                       [--pandapower-steps 5] [--window-days 61]
                                       [--cpu-devices 2]

`--cpu-devices N` gives JAX N CPU devices (`jax_num_cpu_devices`, one per core), so that
the library's default mesh splits each window's scenarios over the cores.
"""

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._sharding import default_chunk  # noqa: E402
from neogrid_jax.internal import simbench_net  # noqa: E402


def year_through(fn, year, window):
    """`fn(p, q)` over the year, one window of rows at a time (a factored year builds only
    that window's dense rows): per-step `(vmax, buses above 1.03 p.u., steps, converged)`."""
    out = []
    for start in range(0, len(year), window):
        w = year.window(start, min(start + window, len(year)))
        sol = fn(w.p, w.q)
        v = np.asarray(jax.block_until_ready(sol.v))
        out.append(
            (
                v.max(axis=1),
                (v > 1.03).sum(axis=1),
                np.asarray(sol.steps),
                np.asarray(sol.converged),
            )
        )
    return [np.concatenate(x) for x in zip(*out)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--code", default="1-MV-rural--2-sw")
    ap.add_argument("--rule", default=None, help="a rule_*.npz (default: the IEEE 1547 rule)")
    ap.add_argument("--pandapower-steps", type=int, default=5)
    ap.add_argument(
        "--window-days",
        type=int,
        default=61,
        help="rows solved together (the year is 366 days; memory is bounded by it)",
    )
    ap.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="JAX CPU devices (default: one per core, ng.use_every_core); the "
        "default mesh uses them all",
    )
    args = ap.parse_args()
    if args.cpu_devices is None:  # before JAX's backend starts
        print(ng.use_every_core())
    else:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    feeder, year = ng.simbench(args.code)
    net = simbench_net(args.code)
    rule = ng.ieee1547_default(feeder) if args.rule is None else ng.load_model(args.rule)
    window = 96 * args.window_days

    def loop(p, q):
        return ng.closed_loop("ac", feeder, rule, p, q, throw=False)

    t0 = time.perf_counter()
    w0 = year.window(0, window)
    jax.block_until_ready(loop(w0.p, w0.q).v)  # compiles (one window size)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    vmax, hot, steps_used, ok = year_through(loop, year, window)
    warm = time.perf_counter() - t0
    steps = np.linspace(0, len(year) - 1, args.pandapower_steps).round().astype(int)
    # the hottest quarter-hour too, where the rule works hardest
    steps = np.unique(np.append(steps, int(np.argmax(vmax))))
    rows = year.subset(steps)
    ours = np.asarray(loop(rows.p, rows.q).v)
    t0 = time.perf_counter()
    ref = ng.pandapower_loop(net, feeder, rule, np.asarray(rows.p), np.asarray(rows.q)).v
    t_pp = (time.perf_counter() - t0) / len(steps)
    per_qh = warm / len(year)
    t0 = time.perf_counter()
    vmax0 = year_through(lambda p, q: ng.power_flow(feeder, p, q), year, window)[0]
    t_pf = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        f"SimBench {args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, {len(year)} "
        f"quarter-hours; rule {'IEEE 1547 default' if args.rule is None else args.rule}; "
        f"windows of {window} rows; {jax.device_count()} CPU device(s), chunks of "
        f"{default_chunk(None, feeder.n_bus, 256)} scenarios per device"
    )
    print(
        f"all equilibria converged: {bool(np.all(ok))}; mean steps "
        f"{float(np.mean(steps_used)):.1f}, max {int(np.max(steps_used))}"
    )
    print(
        f"the year through the exact AC closed loop: {warm:.2f} s ({first:.2f} s compiling "
        f"the first window), {per_qh * 1e3:.3f} ms per quarter-hour"
    )
    print(
        f"pandapower DERController loop on {len(steps)} of the same quarter-hours: "
        f"{t_pp:.2f} s per quarter-hour"
    )
    print(f"max |v - v_pandapower| there: {np.max(np.abs(ref - ours)):.1e} p.u.")
    print(f"ratio per quarter-hour: {t_pp / per_qh:,.0f}x")
    print(
        f"no control (the power flow alone, {t_pf:.1f} s for the year with its compile): max v "
        f"{float(vmax0.max()):.4f}; with the rule: max v {vmax.max():.4f}, share of bus-steps "
        f"> 1.03 p.u. {100 * hot.sum() / (len(year) * feeder.n_bus):.2f} %"
    )
    print(f"peak RSS {rss:.2f} GiB")


if __name__ == "__main__":
    main()
