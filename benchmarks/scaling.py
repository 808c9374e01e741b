"""Cost per scenario against feeder size: power flow, NN epoch, DEQ step, VVO MILP.

Synthetic radial feeders are built from copies of the IEEE 33-bus feeder: copy k > 0 hangs
from a random bus of an earlier copy (a random recursive tree of feeders, so the depth
grows like log N), every branch keeps its IEEE 33 impedance, and the loads are IEEE 33's
scaled so that the nominal LinDistFlow voltage drop peaks at 8 %. 1, 3, 32 and 96 copies
give 32, 96, 1024 and 3072 buses. A DER sits on every bus, with var limits scaled to its
load (`ng.load_scaled_limits`' rule).

Measured per size (2 CPU cores unless a GPU is present; timings are medians after a
warm-up, compile excluded):

- power flow: 1024 scenarios, `method="tree"` (O(N) sweeps over the tree) and `"auto"`;
  memory = XLA's compiled buffer sizes (arguments + outputs + temporaries) / batch;
- one NN training epoch: 31 Adam steps of batch 512 (16,000 scenarios) on the 64-unit
  ReLU surrogate (fitted by `fit_mlp` for 1000 steps on 2048 scenarios), the arithmetic of
  `fit_mlp`'s inner loop; memory = compiled loss-and-gradient buffers of one batch / batch;
- one DEQ training step: value and gradient of `vvc_loss` (NN surrogate, Anderson
  equilibria, implicit adjoint) on 16 scenarios, then `project_rule`; memory likewise;
- one VVO MILP: `VVOProblem.solve` with that NN (exact big-M bounds, HiGHS), median of
  3 scenarios; the constraint-matrix size stands in for memory.

The growth exponent of each cost is the least-squares slope of log(cost) on log(N).

With `--simbench CODE ...` the feeders are real SimBench grids instead (e.g. MV rural, then
the three MV+LV grids of 5,000-10,000 buses), the scenarios quarter-hours of their own
year (random rows), the surrogate data `make_dataset` around their nominal loads, and the
series add one closed-loop step: the exact AC closed loop with the IEEE 1547 default rule
at every DER (`ng.closed_loop("ac", ...)`), its time per scenario divided by the mean
number of loop steps. The peak RSS of the process after each grid is printed too.

    python benchmarks/scaling.py [--out results] [--sizes 1 3 32 96] [--milp-time-limit 300]
    python benchmarks/scaling.py --simbench 1-MV-rural--2-sw 1-MVLV-rural-all-2-sw \
        1-MVLV-semiurb-all-2-sw 1-MVLV-urban-all-2-sw --out results/scaling_simbench
"""

from __future__ import annotations

import argparse
import json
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
from neogrid_jax.internal import (  # noqa: E402
    VAR_PER_LOAD_MVA,
    atomic_write_text,
    sample_loads,
)

PF_BATCH = 1024
NN_BATCH = 512
EPOCH_SCENARIOS = 16_000
DEQ_BATCH = 16


def synthetic_feeder(copies: int, seed: int = 0) -> ng.Feeder:
    """`copies` IEEE 33 feeders joined into one random radial feeder (see module doc)."""
    base = ng.ieee33()
    par0 = np.asarray(base.parent_static)
    n0 = par0.size
    rng = np.random.default_rng(seed)
    parent = []
    for k in range(copies):
        attach = -1 if k == 0 else int(rng.integers(0, k * n0))
        parent.extend(attach if p < 0 else p + k * n0 for p in par0)
    tile = lambda a: np.tile(np.asarray(a), copies)  # noqa: E731
    p, q = tile(base.p_nom), tile(base.q_nom)
    f = ng.radial_feeder(
        parent,
        tile(base.r),
        tile(base.x),
        p,
        q,
        base_mva=base.base_mva,
        name=f"synthetic-{copies * n0}",
    )
    drop = np.asarray(f.R @ f.p_nom + f.X @ f.q_nom)
    s = 0.08 / drop.max()
    q_hat = VAR_PER_LOAD_MVA * np.abs(p + 1j * q) * s
    return ng.radial_feeder(
        parent,
        tile(base.r),
        tile(base.x),
        p * s,
        q * s,
        base_mva=base.base_mva,
        q_min=-q_hat / 6,
        q_max=q_hat,
        q_hat=q_hat,
        name=f"synthetic-{copies * n0}",
    )


def _median_time(fn, repeats=5):
    jax.block_until_ready(fn())  # warm-up (compiles)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _bytes(compiled) -> float:
    m = compiled.memory_analysis()
    return float(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def bench_power_flow(f, p, q):
    out = {}
    for method in ("tree", "auto"):
        t = _median_time(lambda m=method: ng.power_flow(f, p, q, method=m).v)
        sol = ng.power_flow(f, p, q, method=method)
        assert bool(np.all(sol.converged)), "a benchmark power flow did not converge"
        mem = _bytes(ng.power_flow.lower(f, p, q, method=method).compile().compiled)
        out[method] = dict(
            us_per_scenario=1e6 * t / p.shape[0],
            bytes_per_scenario=mem / p.shape[0],
            iterations=float(np.mean(sol.steps)),
        )
    return out


def bench_closed_loop(f, p, q):
    """The exact AC closed loop with the default rule: time per scenario and loop step."""
    rule = ng.ieee1547_default(f)
    t = _median_time(lambda: ng.closed_loop("ac", f, rule, p, q, throw=False).v, repeats=3)
    sol = ng.closed_loop("ac", f, rule, p, q, throw=False)
    assert bool(np.all(sol.converged)), "a benchmark closed loop did not converge"
    steps = float(np.mean(sol.steps))
    mem = _bytes(ng.closed_loop.lower("ac", f, rule, p, q, throw=False).compile().compiled)
    return dict(
        us_per_scenario=1e6 * t / p.shape[0],
        steps=steps,
        us_per_step=1e6 * t / (p.shape[0] * steps),
        bytes_per_scenario=mem / p.shape[0],
    )


def bench_nn_epoch(train, fit_steps=1000):
    import optax

    nn = ng.fit_mlp(
        train,
        hidden=64,
        key=jax.random.PRNGKey(0),
        steps=fit_steps,
        batch_size=NN_BATCH,
        learning_rate=1e-3,
        progress=False,
    )
    # One epoch = EPOCH_SCENARIOS / NN_BATCH Adam steps on scaled mini-batches, the same
    # arithmetic as fit_mlp's inner loop (gathered batch, MSE, gradient, Adam update).
    n_steps = EPOCH_SCENARIOS // NN_BATCH
    x = jnp.concatenate([train.p, train.q], axis=1)
    zx = (x - nn.x_min) / (nn.x_max - nn.x_min)
    zy = (train.v - nn.y_min) / (nn.y_max - nn.y_min)
    opt = optax.adam(1e-4)
    idx = jax.random.randint(jax.random.PRNGKey(1), (n_steps, NN_BATCH), 0, zx.shape[0])

    def loss(tr, xb, yb):
        m = eqx.tree_at(lambda mm: (mm.weights, mm.biases), nn, tr)
        return jnp.mean((m.scaled(xb) - yb) ** 2)

    @eqx.filter_jit
    def epoch(tr, state, idx):
        def step(carry, i):
            tr, state = carry
            val, g = jax.value_and_grad(loss)(tr, zx[i], zy[i])
            upd, state = opt.update(g, state, tr)
            return (optax.apply_updates(tr, upd), state), val

        return jax.lax.scan(step, (tr, state), idx)

    tr = (nn.weights, nn.biases)
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(tr)
        t = _median_time(lambda: epoch(tr, state, idx), repeats=3)
        mem = _bytes(
            eqx.filter_jit(jax.value_and_grad(loss))
            .lower(tr, zx[idx[0]], zy[idx[0]])
            .compile()
            .compiled
        )
    return nn, dict(
        epoch_seconds=t,
        us_per_scenario=1e6 * t / (n_steps * NN_BATCH),
        bytes_per_scenario=mem / NN_BATCH,
    )


def bench_deq_step(f, nn, p, q):
    rule = ng.ieee1547_default(f)

    @eqx.filter_jit
    def step(rule, p, q):
        loss, g = eqx.filter_value_and_grad(lambda r: ng.vvc_loss(nn, f, r, p, q))(rule)
        new = jax.tree.map(lambda a, b: a - 1e-3 * jnp.sign(b), rule, g)
        return loss, ng.project_rule(new, f)

    t = _median_time(lambda: step(rule, p, q))
    mem = _bytes(step.lower(rule, p, q).compile().compiled)
    return dict(
        seconds=t, us_per_scenario=1e6 * t / p.shape[0], bytes_per_scenario=mem / p.shape[0]
    )


def bench_milp(f, nn, p, q, time_limit):
    """Median over the scenarios (rows of p, q) of one MILP solve each."""
    t0 = time.perf_counter()
    problem = ng.vvo_problem(nn, f)
    build = time.perf_counter() - t0
    sols = [problem.solve(pi, qi, time_limit=time_limit) for pi, qi in zip(p, q)]
    data, _, _ = problem.problem.get_problem_data("HIGHS")
    nnz = int(data["A"].nnz) if "A" in data else None
    stages = sorted({k for s in sols for k in s.stage_times})
    return dict(
        seconds=float(np.median([s.solve_time for s in sols])),
        build_seconds=build,
        status=",".join(sorted({s.status for s in sols})),
        binaries=float(np.median([s.n_binary for s in sols])),
        gap=max(s.gap for s in sols),
        nonzeros=nnz,
        fallbacks=int(sum(s.fallback for s in sols)),
        stage_seconds={
            k: float(np.median([s.stage_times.get(k, 0.0) for s in sols])) for k in stages
        },
    )


def fit_exponent(n, y):
    n, y = np.asarray(n, float), np.asarray(y, float)
    return float(np.polyfit(np.log(n), np.log(y), 1)[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results")
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[1, 3, 32, 96], help="numbers of IEEE 33 copies"
    )
    ap.add_argument("--milp-time-limit", type=float, default=300.0)
    ap.add_argument(
        "--simbench",
        nargs="+",
        default=None,
        metavar="CODE",
        help="real SimBench grids instead of the synthetic feeders",
    )
    ap.add_argument(
        "--nn-fit-steps",
        type=int,
        default=1000,
        help="Adam steps of the NN that the MILP and DEQ step embed",
    )
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"device: {jax.devices()[0].platform} x{jax.device_count()}")
    import resource

    for item in args.simbench or args.sizes:
        if args.simbench:
            f, year = ng.simbench(item)
            rows_idx = np.sort(np.random.default_rng(1).choice(len(year), PF_BATCH, replace=False))
            sub = year.subset(rows_idx)
            p, q = jnp.asarray(sub.p), jnp.asarray(sub.q)
        else:
            f = synthetic_feeder(item)
            p, q = (jnp.asarray(a) for a in sample_loads(f, PF_BATCH, seed=1, q_perturbation=None))
        n = f.n_bus
        row = dict(n_bus=n, depth=f.depth, name=f.name, n_der=f.n_der)
        row["power_flow"] = bench_power_flow(f, p, q)
        if args.simbench:
            row["closed_loop"] = bench_closed_loop(f, p, q)
        train = ng.make_dataset(f, 2048, seed=2, q_scale=ng.der_load_scale(f))
        nn, row["nn_epoch"] = bench_nn_epoch(train, args.nn_fit_steps)
        row["deq_step"] = bench_deq_step(f, nn, p[:DEQ_BATCH], q[:DEQ_BATCH])
        row["milp"] = bench_milp(f, nn, np.asarray(p[:3]), np.asarray(q[:3]), args.milp_time_limit)
        row["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        rows.append(row)
        pf = row["power_flow"]
        if "closed_loop" in row:
            cl = row["closed_loop"]
            print(
                f"{f.name}: {f.n_der} DERs | closed loop {cl['us_per_scenario']:.1f} us/scenario, "
                f"{cl['steps']:.1f} steps, {cl['us_per_step']:.2f} us/step "
                f"({1e3 * cl['us_per_step'] / n:.1f} ns per bus and step) | peak RSS "
                f"{row['peak_rss_gib']:.2f} GiB"
            )
        print(
            f"N={n:5d} depth={f.depth:3d} | PF tree {pf['tree']['us_per_scenario']:9.2f} us "
            f"{pf['tree']['bytes_per_scenario'] / 1e3:8.1f} kB | PF auto "
            f"{pf['auto']['us_per_scenario']:9.2f} us | NN epoch {row['nn_epoch']['epoch_seconds']:7.3f} s"
            f" | DEQ step {row['deq_step']['seconds'] * 1e3:8.1f} ms | MILP "
            f"{row['milp']['seconds']:7.2f} s ({row['milp']['status']}, {row['milp']['binaries']} bin, "
            f"{row['milp']['fallbacks']} fallbacks; stages "
            + ", ".join(f"{k} {v:.2f} s" for k, v in row["milp"]["stage_seconds"].items())
            + ")",
            flush=True,
        )
    ns = [r["n_bus"] for r in rows]
    series = {
        "power flow (tree), us/scenario": [
            r["power_flow"]["tree"]["us_per_scenario"] for r in rows
        ],
        "power flow (auto), us/scenario": [
            r["power_flow"]["auto"]["us_per_scenario"] for r in rows
        ],
        "NN epoch, us/scenario": [r["nn_epoch"]["us_per_scenario"] for r in rows],
        "DEQ step, us/scenario": [r["deq_step"]["us_per_scenario"] for r in rows],
        "VVO MILP, s/scenario": [r["milp"]["seconds"] for r in rows],
        **(
            {
                "closed-loop step, us/scenario": [r["closed_loop"]["us_per_step"] for r in rows],
                "closed loop, bytes/scenario": [
                    r["closed_loop"]["bytes_per_scenario"] for r in rows
                ],
            }
            if args.simbench
            else {}
        ),
        "power flow (tree), bytes/scenario": [
            r["power_flow"]["tree"]["bytes_per_scenario"] for r in rows
        ],
        "NN epoch, bytes/scenario": [r["nn_epoch"]["bytes_per_scenario"] for r in rows],
        "DEQ step, bytes/scenario": [r["deq_step"]["bytes_per_scenario"] for r in rows],
        "VVO MILP, constraint nonzeros": [r["milp"]["nonzeros"] for r in rows],
    }
    exponents = {k: fit_exponent(ns, v) for k, v in series.items() if len(ns) > 1 and all(v)}
    print(
        "\n| N | depth | PF tree (us) | PF auto (us) | PF tree (kB) | NN epoch (s) | NN (kB) | "
        "DEQ step (ms) | DEQ (kB) | MILP (s) | MILP binaries | MILP nonzeros |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        pf = r["power_flow"]
        print(
            f"| {r['n_bus']} | {r['depth']} | {pf['tree']['us_per_scenario']:.2f} | "
            f"{pf['auto']['us_per_scenario']:.2f} | {pf['tree']['bytes_per_scenario'] / 1e3:.1f} | "
            f"{r['nn_epoch']['epoch_seconds']:.3f} | {r['nn_epoch']['bytes_per_scenario'] / 1e3:.1f} | "
            f"{r['deq_step']['seconds'] * 1e3:.1f} | {r['deq_step']['bytes_per_scenario'] / 1e3:.1f} | "
            f"{r['milp']['seconds']:.2f} | {r['milp']['binaries']} | {r['milp']['nonzeros']} |"
        )
    print("\nper bus (ns per bus and scenario): power flow (tree) / closed-loop step:")
    for r in rows:
        cl = r.get("closed_loop", {}).get("us_per_step", float("nan"))
        print(
            f"  N={r['n_bus']}: {1e3 * r['power_flow']['tree']['us_per_scenario'] / r['n_bus']:.1f}"
            f" / {1e3 * cl / r['n_bus']:.1f}"
        )
    print("\nfitted growth exponents (cost ~ N^k):")
    for k, e in exponents.items():
        print(f"  {k}: k = {e:.2f}")
    result = dict(
        rows=rows,
        exponents=exponents,
        device=str(jax.devices()[0]),
        device_count=jax.device_count(),
    )
    atomic_write_text(out / "scaling.json", json.dumps(result, indent=2))
    _plot(ns, series, exponents, out / "scaling.png")
    print(f"wrote {out / 'scaling.json'} and {out / 'scaling.png'}")


def _plot(ns, series, exponents, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from neogrid_jax.internal import atomic_write_bytes

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, unit in zip(axes, ("us/scenario", "bytes/scenario")):
        for k, v in series.items():
            if k.endswith(unit) or (unit == "us/scenario" and k.startswith("VVO MILP, s")):
                y = np.asarray(v, float) * (1e6 if k.startswith("VVO MILP, s") else 1.0)
                label = k.replace(", s/scenario", ", us/scenario")
                ax.loglog(ns, y, "o-", label=f"{label} (k={exponents.get(k, float('nan')):.2f})")
        first = next(k for k in series if k.startswith("power flow (tree)") and k.endswith(unit))
        ref = np.asarray(ns, float)
        ax.loglog(ref, ref / ref[0] * series[first][0] / 3, "k:", label="slope 1 (linear in N)")
        ax.set_xlabel("buses N")
        ax.set_ylabel(unit)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title("time per scenario")
    axes[1].set_title("XLA buffer memory per scenario")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    main()
