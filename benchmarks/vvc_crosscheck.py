"""Cross-check every Table 3 closed-loop AC equilibrium against pandapower's DERController.

Loads the rules a `neogrid reproduce` run saved (`rule_*.npz` in its output directory),
solves each test scenario's closed loop with `neogrid_jax.closed_loop(model="ac")` and with
pandapower's own `DERController` / `QVCurve` loop, and prints the max |dv| per rule.

    python benchmarks/vvc_crosscheck.py [--out results]
"""

import argparse
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402
import pandapower.networks as pn  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax.internal import RULE_KEYS  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results")
    args = ap.parse_args()
    out = Path(args.out)
    feeder = ng.ieee33()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = pn.case33bw()
    d2 = ng.load_dataset(out / "dataset2.npz", feeder)
    test = d2.subset(slice(80, 100))
    rules = {label: ng.load_model(out / f"rule_{k}.npz") for label, k in RULE_KEYS.items()}
    rules["Initial weights"] = ng.ieee1547_default(feeder)
    print(
        "| rule | scenarios | all converged | max abs dv vs pandapower DERController (p.u.) | seconds |"
    )
    print("|---|---:|---|---:|---:|")
    worst = 0.0
    for label, rule in rules.items():
        t0 = time.perf_counter()
        sol = ng.closed_loop("ac", feeder, rule, test.p, test.q, throw=False)
        diffs = [
            np.max(
                np.abs(
                    ng.pandapower_loop(net, feeder, rule, test.p[k], test.q[k]).v
                    - np.asarray(sol.v[k])
                )
            )
            for k in range(len(test))
        ]
        worst = max(worst, max(diffs))
        print(
            f"| {label} | {len(test)} | {bool(np.all(sol.converged))} | {max(diffs):.1e} | "
            f"{time.perf_counter() - t0:.1f} |"
        )
    print(f"worst over all rules and scenarios: {worst:.1e} p.u.")


if __name__ == "__main__":
    main()
