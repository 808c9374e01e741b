"""Loading whole SimBench grids (one MV grid with all its LV grids): time, peak memory,
and the factored year against pandapower's own power flow.

For each code, in a fresh process (so that its peak RSS is its own):

1. `ng.simbench(code)`: the seconds it takes (the package imported before the clock
   starts) and the process's peak RSS after it, with the size of the year's factors and
   of the dense year it does not build. Goals: <= 15 s and <= 2 GB.
2. The aggregation at `--steps` random quarter-hours: every element set to its profile
   value at that step by simbench's own `get_absolute_profiles_from_relative_profiles`
   (on that one row), `pandapower.runpp`, against `ng.power_flow` on the window of the
   factored year. Bar: 1e-8 p.u. at every bus.

    python benchmarks/simbench_load.py [--codes 1-MVLV-rural-all-2-sw,...] [--steps 3]
"""

import argparse
import copy
import json
import subprocess
import sys
import time
import warnings

CODES = (
    "1-MV-rural--2-sw",
    "1-MVLV-rural-all-2-sw",
    "1-MVLV-semiurb-all-2-sw",
    "1-MVLV-urban-all-2-sw",
)


def one(code: str, steps: int) -> dict:
    import resource

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import pandapower as pp
    import simbench as sb

    import neogrid_jax as ng
    import neogrid_jax.internal as ngi

    t0 = time.perf_counter()
    feeder, year = ng.simbench(code)
    seconds = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # GiB (Linux: KiB)
    f = year.factors
    out = dict(
        code=code,
        buses=feeder.n_bus,
        ders=feeder.n_der,
        steps=len(year),
        seconds=seconds,
        peak_rss_gib=rss,
        factored=f is not None,
        rank=None if f is None else int(f.basis.shape[1]),
        factors_mib=None
        if f is None
        else sum(np.asarray(a).nbytes for a in (f.basis, f.p_weights, f.q_weights)) / 2**20,
        dense_gib=2 * 8 * len(year) * feeder.n_bus / 2**30,
    )
    net = ngi.simbench_net(code)
    rows = np.sort(np.random.default_rng(0).choice(len(year), steps, replace=False))
    worst = 0.0
    for k in rows.tolist():
        case = copy.deepcopy(net)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for kind, col, table in (
                ("load", "p_mw", "load"),
                ("load", "q_mvar", "load"),
                ("sgen", "p_mw", None),
                ("storage", "p_mw", "storage"),
            ):
                if not len(case[kind]):
                    continue
                rel = (
                    net.profiles[table].iloc[[k]]
                    if table
                    else sb.merge_dataframes(
                        [
                            net.profiles["powerplants"].iloc[[k]],
                            net.profiles["renewables"].iloc[[k]],
                        ]
                    )
                )
                value = sb.get_absolute_profiles_from_relative_profiles(
                    case, kind, col, relative_profiles=rel
                )
                case[kind][col] = value.iloc[0].to_numpy()
            pp.runpp(case, algorithm="nr", tolerance_mva=1e-10, init="auto", max_iteration=50)
        window = year.window(k, k + 1)
        v = np.asarray(ng.power_flow(feeder, window.p[0], window.q[0]).v)
        ref = case.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy()
        worst = max(worst, float(np.abs(ref - v).max()))
    out |= dict(runpp_steps=rows.tolist(), runpp_max_dv=worst)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--codes", default=",".join(CODES))
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.steps)))
        return
    print(
        "| grid | buses | DERs | ng.simbench (s) | peak RSS (GiB) | year kept as | dense year "
        "(GiB, not built) | max abs dv vs runpp (p.u.), steps |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---:|")
    for code in [c for c in args.codes.split(",") if c]:
        run = subprocess.run(
            [sys.executable, __file__, "--one", code, "--steps", str(args.steps)],
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(run.stdout.strip().splitlines()[-1])
        kept = (
            f"factors, rank {r['rank']} ({r['factors_mib']:.0f} MiB)" if r["factored"] else "dense"
        )
        print(
            f"| {r['code']} | {r['buses']:,} | {r['ders']:,} | {r['seconds']:.1f} | "
            f"{r['peak_rss_gib']:.2f} | {kept} | {r['dense_gib']:.2f} | "
            f"{r['runpp_max_dv']:.1e}, {r['runpp_steps']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
