"""The ReLU-stability training penalty (`fit_mlp(stability=...)`): accuracy against MILP size
and solve time.

For each penalty weight the NN is trained as `neogrid reproduce` trains it (dataset 1,
16,000 training scenarios, 20,000 Adam steps, seed 0), with the penalty over the VVO box
of the feeder's DERs. Side by side in one run: the test-set voltage MSE and max error
(the 4,000 held-out scenarios of dataset 1), the hidden units left unstable over the VVO
box (free binaries under interval bounds) and after the fast path's bound tightening, and
the median VVO solve time of the plain MILP and of the default fast path over the 20 test
scenarios of dataset 2, with the mean VVO objective (the network's sum |v - 1|) and the
exact AC mean |v - 1| at the fast path's setpoints (what Table 2 reports).

    python benchmarks/vvo_stability.py [--feeder ieee33] [--weights 0,0.01,0.1,1]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--feeder", default="ieee33")
    ap.add_argument("--weights", default="0,0.01,0.1,1")
    ap.add_argument("--steps", type=int, default=20_000)
    args = ap.parse_args()
    feeder = ng.feeder_by_name(args.feeder)
    spec = internal.FEEDERS[args.feeder]
    scale = ng.der_load_scale(feeder) if spec.scaled_perturbation else None
    train, test = ng.make_dataset(feeder, 20_000, seed=0, q_scale=scale).split(16_000)
    vvo = ng.make_dataset(feeder, 100, seed=1, q_perturbation=None).subset(slice(80, 100))
    p, q = np.asarray(vvo.p), np.asarray(vvo.q)
    rows = []
    for weight in (float(w) for w in args.weights.split(",")):
        t0 = time.perf_counter()
        nn = ng.fit_mlp(
            train,
            key=jax.random.PRNGKey(0),
            steps=args.steps,
            batch_size=512,
            learning_rate=1e-3,
            progress=False,
            stability=weight,
            feeder=feeder,
        )
        train_s = time.perf_counter() - t0
        err = np.asarray(nn(test.p, test.q)) - np.asarray(test.v)
        fast = ng.vvo_problem(nn, feeder)
        plain = ng.vvo_problem(nn, feeder, incumbent=False, tighten_rounds=0)
        f = [fast.solve(p[k], q[k]) for k in range(p.shape[0])]
        g = [plain.solve(p[k], q[k]) for k in range(p.shape[0])]
        diff = max(abs(a.objective - b.objective) / b.objective for a, b in zip(f, g))
        qn = q.copy()
        qn[:, np.asarray(feeder.der_buses)] -= np.stack([s.q_g for s in f])
        ac = ng.exact_power_flow(feeder, jnp.asarray(p), jnp.asarray(qn))
        v_ac, ok = ac.v, ac.converged
        assert bool(jnp.all(ok)), "the AC power flow at the VVO setpoints did not converge"
        ac_dev = 100 * float(np.mean(np.abs(np.asarray(v_ac) - 1)))
        rows.append(
            (
                weight,
                np.mean(err**2),
                np.abs(err).max(),
                train_s,
                np.mean([s.n_binary_interval for s in f]),
                np.mean([s.n_binary for s in f]),
                np.mean([s.n_bound_lp for s in f]),
                np.median([s.solve_time for s in g]),
                np.median([s.solve_time for s in f]),
                np.mean([s.objective for s in f]),
                ac_dev,
                diff,
                sum(s.fallback for s in f),
            )
        )
    print(
        f"ReLU-stability penalty on {feeder.name}: {feeder.n_der} DERs, 64 hidden units, "
        f"{args.steps} steps; VVO over the 20 test scenarios; device cpu"
    )
    print(
        "| stability weight | test MSE (p.u.^2) | max error (p.u.) | training (s) | unstable "
        "units over the VVO box (mean) | free binaries after tightening (mean) | bound LPs "
        "(mean) | plain MILP median (s) | fast path median (s) | mean VVO objective | exact "
        "AC mean abs(v-1) at the answers (%) | max rel. objective diff fast vs plain | "
        "fallbacks |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for w, mse, mx, ts, nb, nbt, nlp, tp, tf, obj, ac, diff, fb in rows:
        print(
            f"| {w:g} | {mse:.3e} | {mx:.2e} | {ts:.1f} | {nb:.1f} | {nbt:.1f} | {nlp:.1f} | "
            f"{tp:.3f} | {tf:.3f} | {obj:.5f} | {ac:.3f} | {diff:.1e} | {fb} |"
        )


if __name__ == "__main__":
    main()
