"""One DEQ training step on a whole grid: per surrogate and on the exact AC closed loop.

The step `train_vvc` takes per mini-batch: the loss `mean ||v* - 1||^2` over the batch's
closed-loop equilibria (Anderson) and its gradient in the rule by the implicit adjoint,
with the IEEE 1547 default rule at every DER. Scenarios are random quarter-hours of the
grid's own year. The surrogates are the main job's saved models (`--models` is its output
folder, with `model_lin.npz`, `model_ls.npz`, `model_nn.npz`); without it, LinDistFlow
built from the feeder and the exact loop only. Times are medians of `--repeats` calls
after a warm-up (compilation is printed apart).

    python benchmarks/deq_step.py --code 1-MVLV-rural-all-2-sw --models results/mvlv
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import equinox as eqx
import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402

LABELS = {
    "lin": "LinDistFlow",
    "ls": "Linear Regression (LS)",
    "nn": "NEO-Grid (NN, dense)",
    "ac": "exact AC",
}


def _median_time(fn, *args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), first


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--code", default="1-MVLV-rural-all-2-sw")
    ap.add_argument(
        "--models",
        type=Path,
        default=None,
        help="the main job's output folder with model_{lin,ls,nn}.npz",
    )
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    feeder, year = ng.simbench(args.code)
    rows = np.sort(np.random.default_rng(args.seed).choice(len(year), args.batch, replace=False))
    window = year.subset(rows)
    p, q = jnp.asarray(window.p), jnp.asarray(window.q)
    rule = ng.ieee1547_default(feeder)
    models = {"lin": ng.LinDistFlow(feeder)}
    if args.models is not None:
        models = {
            k: ng.load_model(args.models / f"model_{k}.npz", feeder) for k in ("lin", "ls", "nn")
        }
    models["ac"] = "ac"
    print(
        f"{args.code}: {feeder.n_bus} buses, {feeder.n_der} DERs, batch {args.batch}, "
        f"{jax.default_backend()}"
    )
    print("| model | loss only (ms) | loss and gradient (ms) | compile (s) | loop steps |")
    print("|---|---:|---:|---:|---:|")
    for key, model in models.items():
        # the model and feeder are arguments, as in train_vvc's step (not captured constants)
        loss = eqx.filter_jit(ng.vvc_loss)

        def value_and_grad(m, f, r, p, q):
            return eqx.filter_value_and_grad(lambda rr: ng.vvc_loss(m, f, rr, p, q))(r)

        grad = eqx.filter_jit(value_and_grad)
        t_loss, _ = _median_time(loss, model, feeder, rule, p, q, repeats=args.repeats)
        t_grad, first = _median_time(grad, model, feeder, rule, p, q, repeats=args.repeats)
        steps = float(np.mean(np.asarray(ng.closed_loop(model, feeder, rule, p, q).steps)))
        print(
            f"| {LABELS[key]} | {1e3 * t_loss:.1f} | {1e3 * t_grad:.1f} | "
            f"{first - t_grad:.1f} | {steps:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
