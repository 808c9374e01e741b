"""VVO solves on a whole grid: the whole-grid settings against the small grids' path.

On a grid of more than 2,048 buses (`fast_path.LARGE_ROWS`) the least-squares LP goes to
HiGHS as its dual, and the NN's LPs run the primal simplex, its MILP replaced by the best
of the free units' region LPs where at most three units are free
([concepts](../docs/concepts.md)). This script solves the same random quarter-hours of
the grid's year (or, with `--table2`, the run's own Table 2 quarter-hours) each way in
turn, in one process: with those settings (forced, whatever the grid's size); with them
but each region LP built and solved on its own (`fast_path.REGIONS_FROM_RELAXATION` off,
as before the region LPs were taken from the relaxation); and with `LARGE_ROWS` raised
past the grid (the path every grid took before, and the smaller grids take). It prints the
median and max solve time and the objective of each on the surrogate itself, evaluated at
the returned setpoints.

The models are the main job's saved ones (`--models` its output folder, with
`model_ls.npz` and `model_nn.npz`).

    python benchmarks/vvo_whole_grid.py --code 1-MVLV-rural-all-2-sw --models RUN
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402

LABELS = {"ls": "Linear Regression (LS)", "nn": "NEO-Grid (NN, dense)"}


def _surrogate_objective(model, feeder, p, q, q_g) -> float:
    """sum |v - 1| of the surrogate at the setpoints (the number every path is judged by)."""
    qn = np.asarray(q, dtype=np.float64).copy()
    qn[np.asarray(feeder.der_buses)] -= q_g
    v = np.asarray(model(jnp.asarray(p), jnp.asarray(qn)))
    return float(np.sum(np.abs(v - 1)))


# path -> (fast_path.LARGE_ROWS, fast_path.REGIONS_FROM_RELAXATION), forced either way
PATHS = {
    "whole-grid settings": (0, True),
    "whole grid, each region LP built alone": (0, False),
    "small grids' path": (10**9, False),
}


@contextlib.contextmanager
def _path(path):
    """`fast_path`'s settings of `path` (see `PATHS`) for the duration of the block."""
    fp = internal.fast_path
    saved = fp.LARGE_ROWS, fp.REGIONS_FROM_RELAXATION
    fp.LARGE_ROWS, fp.REGIONS_FROM_RELAXATION = PATHS[path]
    try:
        yield
    finally:
        fp.LARGE_ROWS, fp.REGIONS_FROM_RELAXATION = saved


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument(
        "--models",
        type=Path,
        required=True,
        help="the main job's output folder with model_ls.npz and model_nn.npz",
    )
    ap.add_argument("--scenarios", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--table2",
        action="store_true",
        help="the run's own Table 2 quarter-hours (its selection.npz), not random ones",
    )
    ap.add_argument("--only", choices=sorted(LABELS), nargs="+", default=sorted(LABELS))
    ap.add_argument("--paths", nargs="+", choices=list(PATHS), default=list(PATHS))
    args = ap.parse_args()

    feeder, year = ng.simbench(args.code)
    if args.table2:
        rows = internal.read_npz(args.models / "selection.npz", "selection")[1]["vvo"]
    else:
        rng = np.random.default_rng(args.seed)
        rows = np.sort(rng.choice(len(year), args.scenarios, replace=False))
    window = year.subset(rows)
    p, q = np.asarray(window.p), np.asarray(window.q)
    print(f"{args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, quarter-hours {rows.tolist()}")
    print("Each quarter-hour is solved by every path in turn (the order rotating), in one process.")
    print(
        "| model | path | median solve (s) | max solve (s) | build (s) | max objective "
        "difference to the first path | max binaries | fallbacks |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for key in args.only:
        model = ng.load_model(args.models / f"model_{key}.npz", feeder)
        problems, builds = {}, {}
        for path in args.paths:
            with _path(path):
                t0 = time.perf_counter()
                problems[path] = ng.vvo_problem(model, feeder)
                builds[path] = time.perf_counter() - t0
        sols = {path: [None] * len(p) for path in args.paths}
        for i in range(len(p)):
            k = i % len(args.paths)
            for path in args.paths[k:] + args.paths[:k]:
                with _path(path):
                    sols[path][i] = problems[path].solve(p[i], q[i])
        f = {
            path: np.asarray(
                [
                    _surrogate_objective(model, feeder, p[i], q[i], s.q_g)
                    for i, s in enumerate(sols[path])
                ]
            )
            for path in args.paths
        }
        first = f[args.paths[0]]
        for path in args.paths:
            times = [s.solve_time for s in sols[path]]
            print(
                f"| {LABELS[key]} | {path} | {np.median(times):.2f} | {np.max(times):.2f} | "
                f"{builds[path]:.2f} | {np.max(f[path] - first):+.2e} | "
                f"{max(s.n_binary for s in sols[path])} | "
                f"{sum(s.fallback for s in sols[path])} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
