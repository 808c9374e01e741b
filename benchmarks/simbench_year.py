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
                                       [--pandapower-steps 5]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax.internal import simbench_net  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--code", default="1-MV-rural--2-sw")
    ap.add_argument("--rule", default=None, help="a rule_*.npz (default: the IEEE 1547 rule)")
    ap.add_argument("--pandapower-steps", type=int, default=5)
    args = ap.parse_args()
    feeder, year = ng.simbench(args.code)
    net = simbench_net(args.code)
    rule = ng.ieee1547_default(feeder) if args.rule is None else ng.load_model(args.rule)
    t0 = time.perf_counter()
    sol = ng.closed_loop("ac", feeder, rule, year.p, year.q, throw=False)
    jax.block_until_ready(sol.v)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = ng.closed_loop("ac", feeder, rule, year.p, year.q, throw=False)
    jax.block_until_ready(sol.v)
    warm = time.perf_counter() - t0
    v = np.asarray(sol.v)
    steps = np.linspace(0, len(year) - 1, args.pandapower_steps).round().astype(int)
    # the hottest quarter-hour too, where the rule works hardest
    steps = np.unique(np.append(steps, int(np.argmax(v.max(axis=1)))))
    t0 = time.perf_counter()
    ref = ng.pandapower_loop(net, feeder, rule, np.asarray(year.p)[steps],
                             np.asarray(year.q)[steps]).v  # fmt: skip
    t_pp = (time.perf_counter() - t0) / len(steps)
    per_qh = warm / len(year)
    print(f"SimBench {args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, {len(year)} "
          f"quarter-hours; rule {'IEEE 1547 default' if args.rule is None else args.rule}")  # fmt: skip
    print(f"all equilibria converged: {bool(np.all(sol.converged))}; mean steps "
          f"{float(np.mean(sol.steps)):.1f}, max {int(np.max(sol.steps))}")  # fmt: skip
    print(f"the year through the exact AC closed loop: {warm:.2f} s ({first:.2f} s with "
          f"compilation), {per_qh * 1e3:.3f} ms per quarter-hour")  # fmt: skip
    print(f"pandapower DERController loop on {len(steps)} of the same quarter-hours: "
          f"{t_pp:.2f} s per quarter-hour")  # fmt: skip
    print(f"max |v - v_pandapower| there: {np.max(np.abs(ref - v[steps])):.1e} p.u.")
    print(f"ratio per quarter-hour: {t_pp / per_qh:,.0f}x")
    print(f"no control: max v {float(np.max(np.asarray(ng.power_flow(feeder, year.p, year.q).v))):.4f}; "
          f"with the rule: max v {v.max():.4f}, share of bus-steps > 1.03 p.u. "
          f"{100 * np.mean(v > 1.03):.2f} %")  # fmt: skip


if __name__ == "__main__":
    main()
