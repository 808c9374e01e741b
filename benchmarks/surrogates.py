"""Paper Table 1: test-set voltage MSE of LinDistFlow, least squares and the ReLU network.

Dataset 1 (CONVENTIONS.md section 3): 20,000 scenarios of case33bw with exact AC voltages,
16,000 train / 4,000 test. Prints each model's test MSE, max abs error and fit time, and
the Markdown table beside the paper's numbers.

    python benchmarks/surrogates.py [--seed 0] [--steps 20000]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts

import neogrid_jax as ng  # noqa: E402

PAPER = {"LinDistFlow": 1.95e-4, "Linear Regression (LS)": 3.16e-5, "NEO-Grid (NN, dense)": 1.81e-6}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=20_000)
    args = ap.parse_args()
    feeder = ng.ieee33()
    t = time.perf_counter()
    data = ng.make_dataset(feeder, 20_000, seed=args.seed)
    t_data = time.perf_counter() - t
    train, test = data.split(16_000)
    fits = {}
    t = time.perf_counter()
    fits["LinDistFlow"] = ng.LinDistFlow(feeder)
    times = {"LinDistFlow": time.perf_counter() - t}
    t = time.perf_counter()
    fits["Linear Regression (LS)"] = ng.fit_least_squares(train)
    times["Linear Regression (LS)"] = time.perf_counter() - t
    t = time.perf_counter()
    fits["NEO-Grid (NN, dense)"] = ng.fit_mlp(
        train,
        hidden=64,
        key=jax.random.PRNGKey(args.seed),
        steps=args.steps,
        batch_size=512,
        learning_rate=1e-3,
    )
    times["NEO-Grid (NN, dense)"] = time.perf_counter() - t
    table = ng.surrogate_table(fits, test)
    print(
        f"dataset 1: 20,000 scenarios in {t_data:.1f} s (exact AC power flow); device {jax.devices()[0]}"
    )
    print("| model | test MSE (p.u.^2) | paper MSE | max abs error (p.u.) | fit time (s) |")
    print("|---|---:|---:|---:|---:|")
    for label, (mse, mx) in table.rows:
        print(f"| {label} | {mse:.3e} | {PAPER[label]:.2e} | {mx:.2e} | {times[label]:.2f} |")


if __name__ == "__main__":
    main()
