"""The topology-aware surrogate against least squares (and the dense network) on one grid.

Makes the main job's surrogate data (its data stage, `--quick` or full settings) unless
the output folder already holds it, then fits least squares, optionally the dense
network (`--dense`), and the topology-aware network with the given settings, and prints
each one's test MSE, training MSE, fit time and parameter count.

    python benchmarks/tree_surrogate.py --feeder simbench:1-MVLV-rural-all-2-sw --quick \
        --out results/tree_whole [--block-size 32] [--hidden 8] [--steps 1500] \
        [--batch 128] [--lr 3e-3] [--dense]
"""

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._job import reproduce as R  # noqa: E402
from neogrid_jax._job.spec import resolve_target, settings_for  # noqa: E402


def _mse(model, data) -> float:
    return float(np.mean((np.asarray(model(data.p, data.q)) - np.asarray(data.v)) ** 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee33")
    ap.add_argument("--out", default="results/tree_surrogate")
    ap.add_argument("--quick", action="store_true", help="the job's --quick data sizes")
    ap.add_argument("--block-size", type=int, default=32)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--dense", action="store_true", help="also fit the dense network")
    ap.add_argument("--fit", choices=("adam", "hinges"), default="adam")
    ap.add_argument("--knots", type=int, default=4, help="--fit hinges: kinks per direction")
    ap.add_argument("--iterations", type=int, default=60, help="--fit hinges: CG iterations")
    args = ap.parse_args()
    target = resolve_target(args.feeder)
    settings = settings_for(args.feeder, 0, args.quick, target.recipe)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = R.Run(target, settings, out, None)
    year = target.recipe == "year"
    t0 = time.perf_counter()
    if (out / "dataset1.npz").exists():
        sc = (R._load_simbench if year else R._load_paper)(run, {})
        print(f"data: reused {out}")
    else:
        rec, sc = (R._data_simbench if year else R._data_paper)(run)
        print(f"data: {rec['summary']} ({time.perf_counter() - t0:.0f} s)")
    train, test = sc.train1, sc.test1
    feeder = target.feeder
    t0 = time.perf_counter()
    ls = ng.fit_least_squares(train)
    rows = [("least squares", ls, time.perf_counter() - t0, int(ls.W.size + ls.b.size))]
    if args.dense:
        t0 = time.perf_counter()
        nn = ng.fit_mlp(
            train,
            hidden=settings["mlp_hidden"],
            key=jax.random.PRNGKey(0),
            steps=settings["mlp_steps"],
            batch_size=settings["mlp_batch"],
            learning_rate=settings["mlp_lr"],
        )
        size = int(sum(w.size + b.size for w, b in zip(nn.weights, nn.biases)))
        rows.append(("dense network", nn, time.perf_counter() - t0, size))
    t0 = time.perf_counter()
    if args.fit == "adam":
        tree = ng.fit_tree_mlp(
            train,
            feeder,
            key=jax.random.PRNGKey(0),
            linear=ls,
            block_size=args.block_size,
            hidden=args.hidden,
            steps=args.steps,
            batch_size=args.batch,
            learning_rate=args.lr,
        )
        how = (
            f"{tree.n_blocks} blocks, {tree.hidden} units each, {args.steps} steps of "
            f"batch {args.batch}"
        )
    else:
        tree = ng.fit_tree_hinges(train, feeder, knots=args.knots, iterations=args.iterations)
        how = (
            f"one block per bus, {tree.hidden} hinge units each, {args.iterations} "
            "conjugate-gradient iterations"
        )
        rows.append(("fitted LinDistFlow tree form", tree.linear, float("nan"), 3 * feeder.n_bus))
    rows.append(("tree network", tree, time.perf_counter() - t0, tree.n_parameters()["correction"]))
    print(
        f"{feeder.name}: {feeder.n_bus} buses, {len(train)} training / {len(test)} test rows; "
        f"tree: {how}"
    )
    print("\n| model | test MSE | training MSE | test / LS | fit (s) | parameters |")
    print("|---|---:|---:|---:|---:|---:|")
    base = _mse(ls, test)
    for label, m, sec, size in rows:
        extra = ""
        if label == "tree network":
            extra = " (correction; + " + (
                "least squares)" if args.fit == "adam" else "the tree form)"
            )
        print(
            f"| {label} | {_mse(m, test):.3e} | {_mse(m, train):.3e} | "
            f"{_mse(m, test) / base:.3f} | {sec:.1f} | {size:,}{extra} |".replace(
                "| nan |", "| (in the tree network's) |"
            )
        )


if __name__ == "__main__":
    main()
