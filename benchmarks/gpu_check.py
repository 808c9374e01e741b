"""One prepared GPU check: the same workloads on the CPU and (if present) the GPU, in one run.

For every JAX backend found (`cpu`, and `gpu` with `pip install ".[cuda]"`), with x64:

- exact power flow (IEEE 33, dense) throughput at 1e5 and 1e6 scenarios;
- one epoch of NN surrogate training (16,000 samples, batch 512, 64 hidden units);
- one DEQ training step (loss and adjoint gradient of the NN-surrogate closed loop) at
  B = 256 and B = 4,096 scenarios;
- the SimBench MV year (35,136 quarter-hours, 94 DERs) through the exact AC closed loop
  with the IEEE 1547 default rule (skipped without the `simbench` package);
- a whole grid, `1-MVLV-rural-all-2-sw` (5,478 buses, 956 DERs, its year factored): one
  week through the exact closed loop on every backend, and on a GPU the whole year in
  windows of 61 days (282 s on 2 CPU cores; the goal is 30 s). Skipped with `--quick`
  or `--no-mvlv`.

Each timing is the best of `--repeats` runs after a compiling warm-up. Writes JSON with
the devices, versions and figures (`--out`, default `results/gpu_check.json`) and prints
a Markdown table. About 2 minutes on 2 CPU cores without a GPU, plus about 2 minutes for
the MV+LV week (most of it compiling).

    python benchmarks/gpu_check.py [--out results/gpu_check.json] [--repeats 3] [--quick]
                                   [--no-mvlv]
"""

import argparse
import json
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax.internal import atomic_write_text  # noqa: E402


def best_time(fn, repeats):
    jax.block_until_ready(fn())  # compile and warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def backends():
    found = {}
    for name in ("cpu", "gpu"):
        try:
            found[name] = jax.devices(name)[0]
        except RuntimeError:
            pass
    return found


MVLV = "1-MVLV-rural-all-2-sw"
MVLV_WINDOW = 96 * 61  # rows solved together: the year in six windows


def mvlv(device, grid, whole_year):
    """The MV+LV grid's first week, and (`whole_year`) its year in windows, through the
    exact closed loop on `device` (seconds, after a compiling warm-up of each size)."""
    feeder, year = grid
    rule = ng.ieee1547_default(feeder)

    def solve(rows):
        pp, qq = (jax.device_put(jnp.asarray(x), device) for x in (rows.p, rows.q))
        return ng.closed_loop("ac", feeder, rule, pp, qq, throw=False, chunk_size=4096).v

    out = {"mvlv_week_closed_loop_s": best_time(lambda: solve(year.window(0, 672)), 1)}
    if whole_year:
        jax.block_until_ready(solve(year.window(0, MVLV_WINDOW)))  # compile the window size
        t0 = time.perf_counter()
        for start in range(0, len(year), MVLV_WINDOW):
            jax.block_until_ready(solve(year.window(start, min(start + MVLV_WINDOW, len(year)))))
        out["mvlv_year_closed_loop_s"] = time.perf_counter() - t0
    return out


def workloads(quick):
    feeder = ng.ieee33()
    rng = np.random.default_rng(0)
    big = 10_000 if quick else 1_000_000
    p_nom, q_nom = np.asarray(feeder.p_nom), np.asarray(feeder.q_nom)
    p = p_nom * (1 + rng.uniform(-0.1, 0.1, (big, feeder.n_bus)))
    q = q_nom * (1 + rng.uniform(-0.1, 0.1, (big, feeder.n_bus)))
    data = ng.make_dataset(feeder, 4_000 if quick else 20_000, seed=0)
    train, _ = data.split(0.8)
    nn = ng.fit_mlp(train, key=jax.random.PRNGKey(0), steps=200, progress=False)
    d2 = ng.make_dataset(feeder, 4096, seed=1, q_perturbation=None)
    year = None
    try:
        year = ng.simbench("1-MV-rural--2-sw")
    except ImportError:
        print("(simbench not installed: the SimBench year is skipped)")
    return feeder, (p, q), train, nn, d2, year


def measure(device, wl, repeats, quick):
    feeder, (p, q), train, nn, d2, year = wl
    out = {}
    put = lambda *xs: [jax.device_put(jnp.asarray(x), device) for x in xs]  # noqa: E731
    for n in (10_000, 100_000) if quick else (100_000, 1_000_000):
        pp, qq = put(p[:n], q[:n])
        t = best_time(
            lambda pp=pp, qq=qq: ng.power_flow(feeder, pp, qq, chunk_size=4096).v, repeats
        )
        out[f"power_flow_{n}_per_s"] = n / t
    steps = len(train) // 512
    t = best_time(
        lambda: ng.fit_mlp(
            train, key=jax.random.PRNGKey(1), steps=steps, batch_size=512, progress=False
        ).weights[0],
        repeats,
    )
    out["nn_epoch_s"] = t
    rule = ng.ieee1547_default(feeder)
    grad = jax.jit(jax.value_and_grad(lambda r, pp, qq: ng.vvc_loss(nn, feeder, r, pp, qq)))
    for b in (256, 4096):
        pp, qq = put(np.asarray(d2.p)[:b], np.asarray(d2.q)[:b])
        out[f"deq_step_B{b}_s"] = best_time(lambda pp=pp, qq=qq: grad(rule, pp, qq), repeats)
    if year is not None:
        mv, prof = year
        pp, qq = put(prof.p, prof.q)
        r = ng.ieee1547_default(mv)
        out["mv_year_closed_loop_s"] = best_time(
            lambda: ng.closed_loop("ac", mv, r, pp, qq, throw=False, chunk_size=4096).v,
            1 if quick else min(repeats, 2),
        )
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/gpu_check.json")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--no-mvlv", action="store_true", help="skip the MV+LV grid")
    args = ap.parse_args()
    t0 = time.perf_counter()
    wl = workloads(args.quick)
    grid = None
    if not (args.quick or args.no_mvlv or wl[-1] is None):
        grid = ng.simbench(MVLV)
    found = backends()
    figures = {}
    for name, device in found.items():
        with jax.default_device(device):
            figures[name] = measure(device, wl, args.repeats, args.quick)
            if grid is not None:
                figures[name] |= mvlv(device, grid, whole_year=name != "cpu")
        print(f"[{name}] {device.device_kind}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    result = dict(
        devices={k: dict(platform=d.platform, kind=d.device_kind) for k, d in found.items()},
        figures=figures,
        quick=args.quick,
        host=platform.node(),
        cpu=platform.processor(),
        versions=dict(jax=jax.__version__, neogrid_jax=ng.__version__),
        seconds=time.perf_counter() - t0,
    )
    atomic_write_text(Path(args.out), json.dumps(result, indent=2, sort_keys=True))
    keys = sorted({k for f in figures.values() for k in f})
    print("| figure | " + " | ".join(figures) + " |")
    print("|---|" + "---:|" * len(figures))
    for k in keys:
        print(
            f"| {k} | "
            + " | ".join(f"{figures[b].get(k, float('nan')):.4g}" for b in figures)
            + " |"
        )
    if "gpu" in figures:
        for k in keys:
            c, g = figures["cpu"].get(k), figures["gpu"].get(k)
            if c and g:
                ratio = g / c if k.endswith("per_s") else c / g
                print(f"GPU speed-up {k}: {ratio:.1f}x")
    print(f"wrote {args.out} ({result['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
