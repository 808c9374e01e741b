"""The exact closed loop on a whole grid: one batched solve per chunk against a `vmap` of
per-scenario solves, side by side in one run.

`ng.closed_loop("ac", ...)` solves each chunk of scenarios as rows of one fixed point
(`ng.fixed_point(..., batched=True)`): one loop counter, the Anderson history updated in
place. The peer is the same library solve one scenario at a time, vectorised over the
same chunks by `jax.lax.map(..., batch_size=chunk)` (how `closed_loop` ran before): the
same map, rule, solver and tolerance. Prints the best of `--rounds` alternated timings
(this VM's timings are noisy), the loop steps, and the largest voltage difference.

    python benchmarks/closed_loop_rows.py [--code 1-MVLV-rural-all-2-sw] [--steps 512]
                                          [--start 12000] [--rounds 6] [--xla-single-thread]
"""

import argparse
import os
import sys
import time

if "--xla-single-thread" in sys.argv:  # before JAX starts: XLA's CPU thread pool off
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen"
        "=false intra_op_parallelism_threads=1"
    ).strip()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._sharding import default_chunk  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument("--steps", type=int, default=512, help="quarter-hours solved")
    ap.add_argument("--start", type=int, default=12000, help="first quarter-hour")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--xla-single-thread", action="store_true")
    args = ap.parse_args()
    feeder, year = ng.simbench(args.code)
    w = year.window(args.start, args.start + args.steps)
    p, q = w.p, w.q
    rule = ng.ieee1547_default(feeder)
    chunk = default_chunk(None, feeder.n_bus, 256)

    def rows():
        return ng.closed_loop("ac", feeder, rule, p, q, throw=False)

    @eqx.filter_jit
    def per_scenario_solves(feeder, rule, p, q):
        return jax.lax.map(
            lambda pq: ng.closed_loop("ac", feeder, rule, pq[0], pq[1], throw=False),
            (p, q),
            batch_size=chunk,
        )

    def per_scenario():
        return per_scenario_solves(feeder, rule, p, q)

    runs = {"rows (closed_loop)": rows, "vmap of per-scenario solves": per_scenario}
    first, best, out = {}, {k: np.inf for k in runs}, {}
    for k, f in runs.items():
        t = time.perf_counter()
        out[k] = jax.block_until_ready(f())
        first[k] = time.perf_counter() - t
    for _ in range(args.rounds):
        for k, f in runs.items():
            t = time.perf_counter()
            jax.block_until_ready(f().v)
            best[k] = min(best[k], time.perf_counter() - t)
    print(
        f"SimBench {args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs; quarter-hours "
        f"{args.start}..{args.start + args.steps}; chunks of {chunk}; IEEE 1547 default "
        f"rule; XLA single-threaded: {args.xla_single_thread}"
    )
    for k in runs:
        s = np.asarray(out[k].steps)
        print(
            f"{k}: best {best[k]:.3f} s ({best[k] / args.steps * 1e3:.3f} ms per quarter-hour;"
            f" first call {first[k]:.1f} s), steps mean {s.mean():.2f} max {s.max()}, "
            f"converged {bool(np.all(np.asarray(out[k].converged)))}"
        )
    a, b = (out[k] for k in runs)
    print(
        f"speed-up {best['vmap of per-scenario solves'] / best['rows (closed_loop)']:.2f}x; "
        f"max |dv| {float(np.max(np.abs(np.asarray(a.v) - np.asarray(b.v)))):.1e} p.u.; "
        f"equal steps {bool(np.array_equal(np.asarray(a.steps), np.asarray(b.steps)))}"
    )


if __name__ == "__main__":
    main()
