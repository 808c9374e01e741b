"""The main job's Table 3 (VVC) on a whole grid, without its VVO stage.

On `1-MVLV-rural-all-2-sw` the main job's VVO stage (Table 2) takes about 1.5 h on 2
cores, so the whole job does not fit a working session. Table 3 does not depend on it:
the VVC stage needs the data and the surrogates only. This script runs the main job's
own stages in the main job's cache (`--out`): data and surrogates (reused from the cache
where they are intact, as `neogrid reproduce` would), then the VVC stage itself, with
the job's settings (`--quick` as the job's). It prints each stage's time and peak RSS,
Table 3, the gaps to the AC-trained rule and each rule's training time, and writes them
to `vvc_whole_grid.json` in `--out`. A later `neogrid reproduce --feeder simbench:CODE
--out DIR` reuses the data and surrogates stages; its VVC stage is recomputed (the job's
cache chains it after the VVO stage).

    python benchmarks/vvc_whole_grid.py --code 1-MVLV-rural-all-2-sw --out RUN
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # as `neogrid reproduce`
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
from neogrid_jax._io import atomic_write_text  # noqa: E402
from neogrid_jax._job import reproduce as job  # noqa: E402
from neogrid_jax._job.cache import StageCache, _reset_peak_rss, cache_key, peak_rss_bytes  # noqa: E402
from neogrid_jax._job.spec import prepare_output, resolve_target, settings_for  # noqa: E402
from neogrid_jax._metrics import Table  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument("--out", type=Path, required=True, help="the main job's output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()

    name = f"simbench:{args.code}"
    target = resolve_target(name, None, None)
    out = prepare_output(args.out)
    settings = settings_for(name, args.seed, args.quick, target.recipe)
    run = job.Run(target, settings, out, False if args.no_progress else None)
    cache = StageCache(out, cache_key(target, settings), False)
    _, sc = cache.run("data", lambda: job._data_simbench(run), lambda r: job._load_simbench(run, r))
    _, models = cache.run(
        "surrogates", lambda: job._surrogates(run, sc), lambda r: job._load_surrogates(run, r)
    )
    _reset_peak_rss()
    t0 = time.perf_counter()
    rec, _ = job._vvc(run, sc, models)
    seconds, peak = time.perf_counter() - t0, peak_rss_bytes()
    stages = {
        k: dict(
            seconds=cache.timings[k],
            cached=cache.cached[k],
            peak_rss_gib=None if cache.peak_rss.get(k) is None else cache.peak_rss[k] / 2**30,
        )
        for k in cache.timings
    }
    stages["vvc"] = dict(
        seconds=seconds, cached=False, peak_rss_gib=None if peak is None else peak / 2**30
    )
    print("| stage | time (s) | peak RSS (GiB) | from the cache |\n|---|---:|---:|---|")
    for k, st in stages.items():
        rss = "" if st["peak_rss_gib"] is None else f"{st['peak_rss_gib']:.2f}"
        print(f"| {k} | {st['seconds']:.1f} | {rss} | {'yes' if st['cached'] else 'no'} |")
    print("\n" + Table.from_dict(rec["table"]).markdown())
    print(
        "\nGap to the AC-trained rule (points): "
        + ", ".join(f"{k} {v:+.3f}" for k, v in rec["gap_to_ac_trained_pct"].items())
    )
    print("Training (s): " + ", ".join(f"{k} {v:.0f}" for k, v in rec["train_seconds"].items()))
    print(
        "Spectral radius: "
        + ", ".join(f"{k} {v['spectral_radius']:.3f}" for k, v in rec["rules"].items())
    )
    result = dict(
        code=args.code,
        quick=args.quick,
        seed=args.seed,
        stages=stages,
        table3=rec["table"],
        gap_to_ac_trained_pct=rec["gap_to_ac_trained_pct"],
        train_seconds=rec["train_seconds"],
        rules=rec["rules"],
    )
    atomic_write_text(out / "vvc_whole_grid.json", json.dumps(result, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
