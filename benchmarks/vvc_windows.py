"""What Table 3's windows cost in time on a whole grid.

The main job evaluates Table 3 on a factored year (a whole grid's) a window of
scenarios at a time (`evaluate_vvc(..., window=2048)`), so that memory holds one
window's loads and one row's voltages. This script times one row (the IEEE 1547 default
rule) and the no-correction row over the job's held-out quarter-hours both ways, in one
process and alternating: the dense rows all at once against the factored year in
windows. The first call of each way includes its compilation. It prints each call's time
and the largest differences between the two ways' tables and per-scenario max / min
voltages.

`RUN` is a main-job folder of the same grid (its `selection.npz` names the held-out
quarter-hours):

    python benchmarks/vvc_windows.py --code 1-MVLV-rural-all-2-sw --run RUN
    python benchmarks/vvc_windows.py --code 1-MVLV-rural-all-2-sw --run RUN --windowed-first
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)  # as `neogrid reproduce`
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._io import read_npz  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument("--run", required=True, help="a main-job folder of this grid")
    ap.add_argument("--window", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--windowed-first", action="store_true")
    args = ap.parse_args()

    feeder, year = ng.simbench(args.code)
    if year.factors is None:
        raise SystemExit(f"{args.code}'s year is not factored: the job does not use windows.")
    _, sel = read_npz(f"{args.run}/selection.npz", "selection")
    test = year.subset(sel["vvc_test"])
    rows = test.window(0, len(test))
    dense = (rows.p, rows.q) if rows.load_scale is None else (rows.p, rows.q, rows.load_scale)
    del rows
    rules = {"default": ng.ieee1547_default(feeder)}
    ways = [
        ("dense, all at once", dense, None),
        (f"factored, window {args.window}", test, args.window),
    ]
    if args.windowed_first:
        ways.reverse()
    print(f"{args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, {len(test)} scenarios")
    out = {}
    for rep in range(args.repeats):
        for name, scenarios, window in ways:
            t = time.perf_counter()
            out[name] = ng.evaluate_vvc(
                feeder,
                rules,
                scenarios,
                limits=True,
                window=window,
                reduce=lambda v: (v.max(axis=1), v.min(axis=1)),
            )
            print(f"{name:>24}, call {rep}: {time.perf_counter() - t:7.1f} s", flush=True)
    (a, ka), (b, kb) = out.values()
    dt = max(abs(x - y) for (_, r1), (_, r2) in zip(a.rows, b.rows) for x, y in zip(r1, r2))
    dv = max(float(np.max(np.abs(ka[k][i] - kb[k][i]))) for k in ka for i in range(2))
    print(f"largest difference: table {dt:.2e}, per-scenario max / min voltage {dv:.2e} p.u.")


if __name__ == "__main__":
    main()
