"""Every SimBench code, opened as a user would: `ng.simbench(code)` (the grid and its year).

Each code either opens (its buses, DERs, the static generators left out as no DER site,
the time to load) or is refused with the library's own reason (meshed, several slacks,
...). Offline: simbench ships its CSV files. Prints a Markdown table.

    python benchmarks/simbench_codes.py [--all] [--workers 2] [words to select codes by]

By default the `-2-sw` codes (scenario 2, switches as shipped: the ones the job runs);
`--all` sweeps all of `simbench.collect_all_simbench_codes()`.
"""

import argparse
import logging
import multiprocessing
import time


def open_code(code: str) -> tuple[str, str, str, str, str, float]:
    """`(code, verdict, buses, DERs, left out, seconds)` of one code, in a fresh process
    state (each worker parses its own grids)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import neogrid_jax as ng
    from neogrid_jax._grids.simbench import simbench_idle_sgens

    logging.getLogger("neogrid_jax").setLevel(logging.ERROR)  # the table says it
    t0 = time.perf_counter()
    try:
        feeder, profiles = ng.simbench(code)
    except ValueError as e:
        reason = str(e).replace(f"SimBench grid {code!r} cannot be used: ", "")
        return code, f"refused: {reason.splitlines()[0]}", "", "", "", time.perf_counter() - t0
    idle = simbench_idle_sgens(code)
    left = ", ".join(f"sgen {g}" for g in idle) if idle else ""
    return (
        code,
        f"opens ({len(profiles)} steps)",
        str(feeder.n_bus),
        str(feeder.n_der),
        left,
        time.perf_counter() - t0,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--all", action="store_true", help="every code, not only the -2-sw ones")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("words", nargs="*", help="keep the codes holding one of these")
    args = ap.parse_args()
    import simbench as sb

    codes = [c for c in sb.collect_all_simbench_codes() if args.all or c.endswith("-2-sw")]
    codes = [c for c in codes if not args.words or any(w in c for w in args.words)]
    t0 = time.perf_counter()
    print(f"{len(codes)} SimBench codes, {args.workers} workers\n")
    print("| code | verdict | buses | DERs | left out (no DER site) | load (s) |")
    print("|---|---|---:|---:|---|---:|")
    opened = 0
    # fresh worker processes now and then: each keeps the grids it parsed
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=4) as pool:
        for code, verdict, n, d, left, s in pool.imap(open_code, codes):
            opened += verdict.startswith("opens")
            print(f"| {code} | {verdict} | {n} | {d} | {left} | {s:.1f} |", flush=True)
    print(f"\n{opened} of {len(codes)} open; {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
