"""The topology-aware surrogate's cost against feeder size: fit time, parameters, accuracy
against least squares, and the VVO MILP's solve time and free binaries.

The feeders are `benchmarks/scaling.py`'s synthetic ones (copies of IEEE 33 hung from each
other, a DER on every bus): 1, 3, 32 and 96 copies give 32, 96, 1024 and 3072 buses. Per
size, `make_dataset` draws 3,000 scenarios (2,400 to fit, 600 to test), and:

- least squares (`fit_least_squares`);
- the trained blocks (`fit_tree_mlp`: blocks of 32 buses, `--hidden` units each, least
  squares as the linear part, `--steps` Adam steps of batch 512);
- the fixed hinges (`fit_tree_hinges`: one block of 16 units per bus, the fitted
  LinDistFlow tree form as the linear part, `--iterations` conjugate-gradient iterations).

For each network: fit time, its correction's parameters, test MSE against least squares',
and `VVOProblem.solve` on 3 scenarios (median solve time, median free binaries, the
statuses; `--milp-time-limit` seconds each; a solve that fails its verification, for
example at the time limit, is printed as its error). The growth exponent of each cost is
the least-squares slope of log(cost) on log(N) (the MILP's over the sizes solved).

    python benchmarks/tree_scaling.py [--sizes 1 3 32 96] [--steps 1000] [--hidden 64] \
        [--iterations 60] [--milp-time-limit 60] [--milp-max-bus 3072] [--out results]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402
from scaling import bench_milp, fit_exponent, synthetic_feeder  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax.internal import atomic_write_text  # noqa: E402


def _mse(model, data) -> float:
    return float(np.mean((np.asarray(model(data.p, data.q)) - np.asarray(data.v)) ** 2))


def _fit(name, train, f, ls, args):
    t0 = time.perf_counter()
    if name == "blocks":
        model = ng.fit_tree_mlp(
            train,
            f,
            key=jax.random.PRNGKey(0),
            linear=ls,
            hidden=args.hidden,
            steps=args.steps,
            learning_rate=3e-3,
            progress=False,
        )
    else:
        model = ng.fit_tree_hinges(train, f, iterations=args.iterations, progress=False)
    return model, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[1, 3, 32, 96], help="numbers of IEEE 33 copies"
    )
    ap.add_argument("--steps", type=int, default=1000, help="fit_tree_mlp's Adam steps")
    ap.add_argument("--hidden", type=int, default=64, help="fit_tree_mlp's units per block")
    ap.add_argument("--iterations", type=int, default=60, help="fit_tree_hinges' iterations")
    ap.add_argument("--milp-time-limit", type=float, default=60.0)
    ap.add_argument(
        "--milp-max-bus",
        type=int,
        default=3072,
        help="solve the MILPs only on feeders up to this many buses",
    )
    ap.add_argument("--out", default="results")
    args = ap.parse_args()
    rows = []
    for copies in args.sizes:
        f = synthetic_feeder(copies)
        n = f.n_bus
        train, test = ng.make_dataset(f, 3000, seed=2, q_scale=ng.der_load_scale(f)).split(2400)
        t0 = time.perf_counter()
        ls = ng.fit_least_squares(train)
        t_ls = time.perf_counter() - t0
        base = _mse(ls, test)
        row = dict(
            n_bus=n,
            n_der=f.n_der,
            ls=dict(fit_seconds=t_ls, mse=base, parameters=int(ls.W.size + ls.b.size)),
        )
        for name in ("blocks", "hinges"):
            model, sec = _fit(name, train, f, ls, args)
            r = dict(
                fit_seconds=sec,
                parameters=model.n_parameters()["correction"],
                units=model.n_units,
                mse=_mse(model, test),
            )
            r["mse_over_ls"] = r["mse"] / base
            if n <= args.milp_max_bus:
                p, q = np.asarray(test.p[:3]), np.asarray(test.q[:3])
                try:
                    r["milp"] = bench_milp(f, model, p, q, args.milp_time_limit)
                except ng.VVOError as e:  # reported as it came out, e.g. a time limit
                    r["milp_error"] = str(e)
            row[name] = r
            milp = r.get("milp", {})
            print(
                f"N={n:5d} {name:6s}: fit {sec:7.1f} s, {r['parameters']:8,d} parameters, "
                f"test MSE {r['mse']:.3e} ({r['mse_over_ls']:.3f} x LS {base:.3e}); MILP "
                f"{milp.get('seconds', float('nan')):.2f} s, "
                f"{milp.get('binaries', float('nan')):.0f} free binaries, "
                f"{milp.get('status', r.get('milp_error', '-'))}",
                flush=True,
            )
        rows.append(row)
    ns = [r["n_bus"] for r in rows]
    print(
        "\n| N | LS test MSE | model | test / LS | fit (s) | parameters | MILP (s) | free binaries |"
    )
    print("|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        for name in ("blocks", "hinges"):
            m, milp = r[name], r[name].get("milp", {})
            print(
                f"| {r['n_bus']} | {r['ls']['mse']:.2e} | {name} | {m['mse_over_ls']:.3f} | "
                f"{m['fit_seconds']:.1f} | {m['parameters']:,} | "
                f"{milp.get('seconds', float('nan')):.2f} | {milp.get('binaries', float('nan')):.0f} |"
            )
    exponents = {}
    if len(rows) > 1:
        print("\ngrowth exponents k (cost ~ N^k):")
        for name in ("blocks", "hinges"):
            for key in ("fit_seconds", "parameters"):
                exponents[f"{name} {key}"] = fit_exponent(ns, [r[name][key] for r in rows])
            solved = [
                r for r in rows if "milp" in r[name] and r[name]["milp"]["status"] == "optimal"
            ]
            if len(solved) > 1:
                for key in ("seconds", "binaries"):
                    vals = [max(r[name]["milp"][key], 1e-6) for r in solved]
                    exponents[f"{name} MILP {key}"] = fit_exponent(
                        [r["n_bus"] for r in solved], vals
                    )
        exponents["least squares fit_seconds"] = fit_exponent(
            ns, [r["ls"]["fit_seconds"] for r in rows]
        )
        exponents["least squares parameters"] = fit_exponent(
            ns, [r["ls"]["parameters"] for r in rows]
        )
        for k, v in exponents.items():
            print(f"  {k}: {v:.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out / "tree_scaling.json", json.dumps(dict(rows=rows, exponents=exponents), indent=1)
    )
    print(f"\nwrote {out / 'tree_scaling.json'}")


if __name__ == "__main__":
    main()
