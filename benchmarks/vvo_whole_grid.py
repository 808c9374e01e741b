"""VVO solves on a whole grid: the whole-grid settings against the small grids' path.

On a grid of more than 2,048 buses (`fast_path.LARGE_ROWS`) the least-squares LP goes to
HiGHS as its dual, and the NN's LPs run the primal simplex, its MILP replaced by the best
of the free units' region LPs where at most three units are free
([concepts](../docs/concepts.md)). This script solves the same random quarter-hours of
the grid's year both ways, one after the other in one process: with those settings
(forced, whatever the grid's size), and with `LARGE_ROWS` raised past the grid (the path
every grid took before, and the smaller grids take). It prints the
median and max solve time and the objective of each on the surrogate itself, evaluated at
the returned setpoints.

The models are the main job's saved ones (`--models` its output folder, with
`model_ls.npz` and `model_nn.npz`).

    python benchmarks/vvo_whole_grid.py --code 1-MVLV-rural-all-2-sw --models RUN
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402

LABELS = {"ls": "Linear Regression (LS)", "nn": "NEO-Grid (NN)"}


def _surrogate_objective(model, feeder, p, q, q_g) -> float:
    """sum |v - 1| of the surrogate at the setpoints (the number every path is judged by)."""
    qn = np.asarray(q, dtype=np.float64).copy()
    qn[np.asarray(feeder.der_buses)] -= q_g
    v = np.asarray(model(jnp.asarray(p), jnp.asarray(qn)))
    return float(np.sum(np.abs(v - 1)))


def _solve_all(model, feeder, p, q, whole_grid: bool):
    saved = internal.fast_path.LARGE_ROWS
    internal.fast_path.LARGE_ROWS = 0 if whole_grid else 10**9  # forced either way
    try:
        t0 = time.perf_counter()
        problem = ng.VVOProblem(model, feeder)
        build = time.perf_counter() - t0
        sols = [problem.solve(pi, qi) for pi, qi in zip(p, q)]
    finally:
        internal.fast_path.LARGE_ROWS = saved
    return sols, build


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument("--models", type=Path, required=True,
                    help="the main job's output folder with model_ls.npz and model_nn.npz")  # fmt: skip
    ap.add_argument("--scenarios", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", choices=sorted(LABELS), nargs="+", default=sorted(LABELS))
    args = ap.parse_args()

    feeder, year = ng.simbench(args.code)
    rows = np.sort(np.random.default_rng(args.seed).choice(len(year), args.scenarios,
                                                            replace=False))  # fmt: skip
    window = year.subset(rows)
    p, q = np.asarray(window.p), np.asarray(window.q)
    print(f"{args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, quarter-hours {rows.tolist()}")
    print("| model | path | median solve (s) | max solve (s) | build (s) | max objective "
          "difference to the other path | max binaries | fallbacks |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for key in args.only:
        model = ng.load_model(args.models / f"model_{key}.npz", feeder)
        out = {}
        for whole in (True, False):
            sols, build = _solve_all(model, feeder, p, q, whole)
            f = [_surrogate_objective(model, feeder, p[i], q[i], s.q_g) for i, s in enumerate(sols)]
            out[whole] = (sols, build, np.asarray(f))
        for whole in (True, False):
            sols, build, f = out[whole]
            other = out[not whole][2]
            times = [s.solve_time for s in sols]
            name = "whole-grid settings" if whole else "small grids' path"
            print(f"| {LABELS[key]} | {name} | {np.median(times):.2f} | {np.max(times):.2f} | "
                  f"{build:.2f} | {np.max(f - other):+.2e} | {max(s.n_binary for s in sols)} | "
                  f"{sum(s.fallback for s in sols)} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
