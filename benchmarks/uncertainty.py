"""Table 4: VVO under forecast error, every schedule judged on the realised loads (exact AC).

Makes the main job's data and surrogates (its `--quick` or full settings, cached in the
output folder), forecasts the held-out weeks (`ng.forecast`; on a feeder without a year,
the job's VVO scenarios with synthetic errors, `ng.synthetic_forecast`), and for the
chosen held-out steps solves the deterministic VVO on the point forecast, the
sample-average VVO over S error scenarios, the chance-constrained one at each epsilon and
the VVO in hindsight for every surrogate, plus the exact-AC sample-average schedule. It
prints Table 4, the in-sample and out-of-sample violation probability against epsilon,
and draws the calibration figure.

    python benchmarks/uncertainty.py --feeder simbench:1-MV-rural--2-sw --quick \
        --out results/uncertainty_mv [--hot 12] [--random 12] [--scenarios 20] \
        [--method regression] [--horizon 96] [--time-limit 10]
"""

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._job import reproduce as R  # noqa: E402
from neogrid_jax._job.cache import StageCache, cache_key  # noqa: E402
from neogrid_jax._job.spec import resolve_target, settings_for  # noqa: E402
from neogrid_jax._vvo import uncertain as U  # noqa: E402


def _models(run, sc, out: Path) -> dict:
    cache = StageCache(out, cache_key(run.target, run.settings), False, print)
    _, models = cache.run(
        "surrogates", lambda: R._surrogates(run, sc), lambda r: R._load_surrogates(run, r)
    )
    return models


def _rows(fc: ng.Forecast, feeder, hot: int, random: int, seed: int) -> np.ndarray:
    """The `hot` steps of highest uncontrolled realised voltage on the hottest held-out day,
    and `random` random other held-out steps (indices into the forecast's rows)."""
    sol = ng.exact_power_flow(feeder, fc.realised.p, fc.realised.q)
    vmax = np.asarray(sol.v).max(axis=1)
    day = fc.realised.day()
    hot_day = day[int(np.argmax(vmax))]
    in_day = np.nonzero(day == hot_day)[0]
    picked = in_day[np.argsort(-vmax[in_day])][:hot]
    others = np.setdiff1d(np.arange(len(fc)), in_day)
    rng = np.random.default_rng(seed)
    extra = rng.choice(others, min(random, others.size), replace=False)
    return np.sort(np.concatenate([picked, extra]))


def _calibration(details: dict, models: dict, epsilons, scenarios: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    eps = np.asarray(epsilons)
    for label in models:
        rows = [details[f"{U.chance_label(e)} ({label})"] for e in eps]
        oos = [100 * np.mean(np.any((d["v"] > U.V_MAX) | (d["v"] < U.V_MIN), axis=1)) for d in rows]
        ins = [100 * np.mean(np.asarray(d["violating"]) / scenarios) for d in rows]
        (line,) = ax.plot(100 * eps, oos, "o-", label=f"{label}: held-out, exact AC")
        ax.plot(100 * eps, ins, "x:", color=line.get_color(), label=f"{label}: in sample")
    ax.plot(100 * eps, 100 * eps, "k--", label="target (P = eps)")
    ax.set_xlabel("epsilon (%)")
    ax.set_ylabel("violation probability (%)")
    ax.set_title("Chance constraints: in sample and on held-out steps")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="simbench:1-MV-rural--2-sw")
    ap.add_argument("--out", default="results/uncertainty")
    ap.add_argument("--quick", action="store_true", help="the job's --quick surrogates")
    ap.add_argument("--hot", type=int, default=12, help="steps of the hottest held-out day")
    ap.add_argument("--random", type=int, default=12, help="random other held-out steps")
    ap.add_argument("--scenarios", type=int, default=20, help="error scenarios per step (S)")
    ap.add_argument("--epsilons", type=float, nargs="+", default=[0.01, 0.05, 0.1, 0.2])
    ap.add_argument("--method", choices=("seasonal-naive", "regression"), default="regression")
    ap.add_argument("--horizon", type=int, default=96, help="steps ahead (96: a day)")
    ap.add_argument("--sigma", type=float, default=0.1, help="synthetic errors (no year)")
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per ReLU solve")
    ap.add_argument("--no-exact", action="store_true", help="skip the exact-AC row")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    target = resolve_target(args.feeder)
    settings = settings_for(args.feeder, args.seed, args.quick, target.recipe)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = R.Run(target, settings, out, None)
    feeder = target.feeder
    year = target.recipe == "year"
    t0 = time.perf_counter()
    cache = StageCache(out, cache_key(target, settings), False, print)
    _, sc = cache.run(
        "data",
        lambda: (R._data_simbench if year else R._data_paper)(run),
        lambda r: (R._load_simbench if year else R._load_paper)(run, r),
    )
    models = _models(run, sc, out)
    print(f"data and surrogates: {time.perf_counter() - t0:.1f} s")
    t1 = time.perf_counter()
    if year:
        fc = ng.forecast(target.profiles, horizon=args.horizon, method=args.method)
        for method in ("seasonal-naive", "regression"):
            f = (
                fc
                if method == args.method
                else ng.forecast(target.profiles, horizon=args.horizon, method=method)
            )
            err = np.asarray(f.realised.p) - np.asarray(f.predicted.p)
            print(
                f"forecast {method}, {args.horizon} steps ahead: held-out RMSE of p "
                f"{np.sqrt(np.mean(err**2)):.4f} MW per bus, training-week RMSE "
                f"{np.sqrt(np.mean(f.error[:, : feeder.n_bus] ** 2)):.4f}"
            )
        rows = _rows(fc, feeder, args.hot, args.random, args.seed)
        what = (
            f"{rows.size} held-out {target.profiles.step_name} ({args.hot} of the hottest "
            f"held-out day, {args.random} random), {args.method} forecasts "
            f"{args.horizon} steps ahead"
        )
    else:
        # the 20 test scenarios of the job's dataset 2 (samples 80..99; --quick's Table 2
        # takes the first 4 of them)
        d2 = ng.load_dataset(out / "dataset2.npz", feeder).subset(slice(80, 100))
        fc = ng.synthetic_forecast(feeder, d2.p, d2.q, sigma=args.sigma, seed=args.seed)
        rows = np.arange(len(fc))
        what = (
            f"{rows.size} test scenarios of the job's dataset 2 as forecasts, synthetic errors "
            f"(sigma {args.sigma:g}, correlation 0.5)"
        )
    print(f"forecasts: {time.perf_counter() - t1:.1f} s; {what}")
    t2 = time.perf_counter()
    table, details = U.evaluate_uncertainty(
        feeder,
        models,
        fc,
        rows=rows,
        n_scenarios=args.scenarios,
        epsilons=args.epsilons,
        seed=args.seed,
        exact=not args.no_exact,
        time_limit=args.time_limit,
        progress=True,
    )
    print(f"Table 4: {time.perf_counter() - t2:.1f} s")
    print(
        f"\n{table.title} ({feeder.name}, {feeder.n_bus} buses, {feeder.n_der} DERs; {what}; "
        f"S = {args.scenarios})\n"
    )
    print(table.markdown())
    mean = table.column("mean |v-1| (%)")
    print("\nGap of each row's mean deviation to its surrogate's in-hindsight row (points):")
    for label in models:
        ref = mean[f"{U.HINDSIGHT} ({label})"]
        gaps = ", ".join(
            f"{k.split(' (')[0]} {v - ref:+.3f}"
            for k, v in mean.items()
            if k.endswith(f"({label})")
        )
        print(f"- {label}: {gaps}")
    print(
        "\nChance constraints, violation probability (%): in sample (scenarios, on the "
        "surrogate) / out of sample (realised, exact AC):"
    )
    for label in models:
        cells = []
        for e in args.epsilons:
            d = details[f"{U.chance_label(e)} ({label})"]
            ins = 100 * np.mean(np.asarray(d["violating"]) / args.scenarios)
            oos = 100 * np.mean(np.any((d["v"] > U.V_MAX) | (d["v"] < U.V_MIN), axis=1))
            cells.append(f"eps {100 * e:g}: {ins:.1f} / {oos:.1f} (relaxed {d['relaxed']})")
        print(f"- {label}: " + "; ".join(cells))
    print("\nReLU solves: status and gap of the sample-average MILPs:")
    for label in models:
        d = details[f"{U.STOCHASTIC} ({label})"]
        print(
            f"- {label}: "
            + ", ".join(f"{k} {v}" for k, v in sorted(d["status"].items()))
            + f"; median gap {np.nanmedian(d['gap']) if np.isfinite(d['gap']).any() else float('nan'):.3g}"
        )
    png = out / "uncertainty_calibration.png"
    _calibration(details, models, args.epsilons, args.scenarios, png)
    (out / "table4.json").write_text(
        json.dumps(dict(table=table.as_dict(), what=what, scenarios=args.scenarios), indent=2)
    )
    print(f"\nwrote {png} and {out / 'table4.json'} ({time.perf_counter() - t0:.1f} s in all)")


if __name__ == "__main__":
    main()
