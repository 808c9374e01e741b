"""DEQ (implicit adjoint) vs unrolled (backprop through T iterations) VVC training steps.

For T in {10, 25, 50, 100, 200} closed-loop iterations and batch sizes 16 and 256, one
training step (loss and gradient with respect to the volt-var rule) of:

- "deq": the closed-loop equilibrium by Anderson acceleration to tolerance 1e-10 (T does
  not enter: the row is repeated at each T for comparison), gradient by the adjoint;
- "unroll": T closed-loop iterations from a flat start, gradient by backpropagation.

Reports XLA's compiled memory analysis (temporary buffers of the jitted gradient), the
process RSS after the step, wall time per step after warm-up, the cosine between each
gradient and the DEQ gradient at tight tolerance, and the DEQ loss reached after a fixed
training budget (same epochs and learning rate). Writes JSON and a PNG.

    python benchmarks/deq_vs_unroll.py [--out results/deq_vs_unroll] [--epochs 20]
"""

import argparse
import json
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax.internal import (  # noqa: E402
    atomic_write_text,  # noqa: E402
    new_figure,
    save_figure,
)

TS = (10, 25, 50, 100, 200)
BATCHES = (16, 256)


def rss_mb():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def grad_fn(model, feeder, method, t, solver):
    def loss(rule, p, q):
        return ng.vvc_loss(
            model, feeder, rule, p, q, gradient=method, unroll_steps=t, solver=solver
        )

    return jax.jit(jax.value_and_grad(loss))


def flat(tree):
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(tree)])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/deq_vs_unroll")
    ap.add_argument("--epochs", type=int, default=20)
    args = ap.parse_args()
    out = Path(args.out)
    feeder = ng.ieee33()
    d1 = ng.make_dataset(feeder, 4000, seed=0)
    model = ng.fit_mlp(
        d1,
        key=jax.random.PRNGKey(0),
        steps=4000,
        batch_size=512,
        learning_rate=1e-3,
        progress=False,
    )
    d2 = ng.make_dataset(feeder, 256, seed=1, q_perturbation=None)
    rule = ng.ieee1547_default(feeder)
    tight = ng.Anderson(rtol=1e-12, atol=1e-13, max_steps=1000)
    rows = []
    for b in BATCHES:
        p, q = d2.p[:b], d2.q[:b]
        _, g_ref = grad_fn(model, feeder, "deq", 1, tight)(rule, p, q)
        g_ref = flat(g_ref)
        for t in TS:
            for method in ("deq", "unroll"):
                solver = ng.Anderson(history=3, rtol=1e-10, atol=1e-12, max_steps=300)
                f = grad_fn(model, feeder, method, t, solver)
                mem = f.lower(rule, p, q).compile().memory_analysis()
                temp = getattr(mem, "temp_size_in_bytes", float("nan"))
                loss, g = jax.block_until_ready(f(rule, p, q))
                times = []
                for _ in range(5):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(rule, p, q))
                    times.append(time.perf_counter() - t0)
                gv = flat(g)
                cos = float(gv @ g_ref / (jnp.linalg.norm(gv) * jnp.linalg.norm(g_ref)))
                rows.append(
                    dict(
                        batch=b,
                        T=t,
                        method=method,
                        temp_mb=temp / 2**20,
                        rss_mb=rss_mb(),
                        ms=1e3 * float(np.median(times)),
                        cosine=cos,
                        loss=float(loss),
                    )
                )
                r = rows[-1]
                print(
                    f"B={b:3d} T={t:3d} {method:6s}  temp {r['temp_mb']:9.2f} MB  "
                    f"RSS {r['rss_mb']:7.0f} MB  {r['ms']:8.2f} ms  cos {cos:.6f}",
                    flush=True,
                )
    # loss after a fixed training budget (batch 16, 80 scenarios)
    budget = []
    train = d2.subset(slice(0, 80))
    for method, t in [("deq", None), *[("unroll", t) for t in TS]]:
        t0 = time.perf_counter()
        trained, hist = ng.train_vvc(
            model,
            feeder,
            train,
            gradient=method,
            unroll_steps=t or 1,
            epochs=args.epochs,
            key=jax.random.PRNGKey(0),
            progress=False,
        )
        final = float(ng.vvc_loss(model, feeder, trained, train.p, train.q))
        budget.append(
            dict(
                method=method,
                T=t,
                epochs=args.epochs,
                deq_loss=final,
                seconds=time.perf_counter() - t0,
            )
        )
    print("\n| batch | T | method | XLA temp memory (MB) | RSS (MB) | ms / step | cosine to DEQ |")
    print("|---:|---:|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['batch']} | {r['T']} | {r['method']} | {r['temp_mb']:.2f} | {r['rss_mb']:.0f} | "
            f"{r['ms']:.2f} | {r['cosine']:.6f} |"
        )
    for b in BATCHES:
        sel = {(r["method"], r["T"]): r for r in rows if r["batch"] == b}
        d = [sel[("deq", t)]["temp_mb"] for t in TS]
        u = [sel[("unroll", t)]["temp_mb"] for t in TS]
        print(
            f"B={b}: DEQ memory max/min over T = {max(d) / min(d):.2f}; unroll T=200 / DEQ T=200 = "
            f"{u[-1] / d[-1]:.1f}x; unroll T=200/T=10 = {u[-1] / u[0]:.1f}x"
        )
    print(f"\nloss (DEQ equilibrium loss on the 80 training scenarios) after {args.epochs} epochs:")
    print("| method | T | final loss | seconds |")
    print("|---|---:|---:|---:|")
    for r in budget:
        print(f"| {r['method']} | {r['T'] or '-'} | {r['deq_loss']:.6e} | {r['seconds']:.1f} |")
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(
        device=str(jax.devices()[0]),
        backend=jax.default_backend(),
        steps=rows,
        budget=budget,
        jax=jax.__version__,
        equinox=eqx.__version__,
    )
    atomic_write_text(out / "deq_vs_unroll.json", json.dumps(meta, indent=2))
    fig, axes = new_figure(figsize=(10, 4), nrows=1, ncols=2)
    for b in BATCHES:
        for method, ls in (("deq", "-"), ("unroll", "--")):
            sel = [r for r in rows if r["batch"] == b and r["method"] == method]
            axes[0].plot(TS, [r["temp_mb"] for r in sel], ls, marker="o", label=f"{method}, B={b}")
            axes[1].plot(TS, [r["ms"] for r in sel], ls, marker="o", label=f"{method}, B={b}")
    axes[0].set_ylabel("XLA temporary memory (MB)")
    axes[1].set_ylabel("time per training step (ms)")
    for ax in axes:
        ax.set_xlabel("T (closed-loop iterations)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"DEQ vs unrolled VVC training step ({jax.devices()[0]})")
    save_figure(fig, out / "deq_vs_unroll.png")
    print(f"wrote {out / 'deq_vs_unroll.json'} and {out / 'deq_vs_unroll.png'}")


if __name__ == "__main__":
    main()
