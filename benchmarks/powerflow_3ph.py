"""The exact unbalanced power flow against OpenDSS: validation, speed and cost against size.

1. **Validation** on the IEEE 13, 34, 37 and 123-bus feeders (`../shared/feeders/opendss`),
   with OpenDSS's tolerance at 1e-12 and the same frozen regulator taps: at nominal load,
   and on `--scenarios` random scenarios (each load scaled by U(0.5, 1.5), PV injections
   of U(0, 50) kW and U(-20, 20) kvar at 5 random DER nodes), max relative |dV| per node.
2. **Speed**, side by side in one run: `--speed` IEEE 123 scenarios (random load scalings)
   through `ng.power_flow_3ph` (batched, after a compiling warm-up) against OpenDSS snap
   solves in a loop over the same scenarios (each load's kW/kvar set through the API, then
   `Solve`), as power flows per second.
3. **Cost against size**: IEEE 123 replicated behind its source (`ng.replicate`) to about
   3,000 nodes, the dense Z-bus and the block-tree methods, microseconds per scenario.

    python benchmarks/powerflow_3ph.py [--scenarios 200] [--speed 10000]
"""

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402

ROOT = Path(__file__).resolve().parents[2] / "shared" / "feeders" / "opendss"
FEEDERS = {
    "IEEE 13": ROOT / "13Bus" / "IEEE13Nodeckt.dss",
    "IEEE 34": ROOT / "34Bus" / "ieee34Mod1.dss",
    "IEEE 37": ROOT / "37Bus" / "ieee37.dss",
    "IEEE 123": ROOT / "123Bus" / "IEEE123Master.dss",
}


def reference(path, feeder, scale=None, der=None, p=None, q=None):
    names, v = ng.opendss_voltages(path, taps=feeder.taps, load_scale=scale, der=der, der_p=p,
                                   der_q=q)  # fmt: skip
    pos = {n: i for i, n in enumerate(names)}
    return v[[pos[n] for n in feeder.node_names]]


def validate(n_scenarios):
    rows = []
    for name, path in FEEDERS.items():
        feeder = ng.from_opendss(path)
        rng = np.random.default_rng(0)
        scale = rng.uniform(0.5, 1.5, (n_scenarios, feeder.n_load))
        p = np.zeros((n_scenarios, feeder.n_der))
        q = np.zeros((n_scenarios, feeder.n_der))
        sites = [np.sort(rng.choice(feeder.n_der, 5, replace=False)) for _ in range(n_scenarios)]
        for k, s in enumerate(sites):
            p[k, s], q[k, s] = rng.uniform(0, 0.05, 5), rng.uniform(-0.02, 0.02, 5)
        nominal = ng.power_flow_3ph(feeder)
        err0 = np.max(np.abs(np.asarray(nominal.v) - reference(path, feeder)) / np.abs(reference(path, feeder)))
        batch = ng.power_flow_3ph(feeder, scale, p, q)
        errs, failed = [], 0
        for k, s in enumerate(sites):
            try:
                ref = reference(path, feeder, scale[k], [feeder.der_names[i] for i in s], p[k, s], q[k, s])
            except RuntimeError:  # OpenDSS itself did not converge at tolerance 1e-12
                failed += 1
                continue
            errs.append(np.max(np.abs(np.asarray(batch.v[k]) - ref) / np.abs(ref)))
        rows.append((name, feeder.n_node, feeder.n_load, err0, max(errs) if errs else float("nan"),
                     len(errs), failed, bool(np.all(batch.converged))))  # fmt: skip
    print("| feeder | nodes | loads | nominal: max rel dV | random: max rel dV | scenarios compared | OpenDSS not converged | all ours converged |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.1e} | {r[4]:.1e} | {r[5]} | {r[6]} | {r[7]} |")


def opendss_loop(path, feeder, scales):
    from neogrid_jax._opendss import _compile, _engine

    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    for name, tap in feeder.taps:
        dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    dss.Text.Command = "set controlmode=off"
    loads = c.Loads
    base = []
    i = loads.First
    while i:
        base.append((loads.kW, loads.kvar))
        i = loads.Next
    base = np.asarray(base)
    out = np.empty((scales.shape[0], c.NumNodes), complex)
    t0 = time.perf_counter()
    for k, scale in enumerate(scales):
        i, j = loads.First, 0
        while i:
            loads.kW, loads.kvar = base[j, 0] * scale[j], base[j, 1] * scale[j]
            i, j = loads.Next, j + 1
        c.Solution.Solve()
        out[k] = np.asarray(c.YNodeVarray).view(complex)
    return time.perf_counter() - t0, [n.lower() for n in c.YNodeOrder], out


def speed(n):
    path = FEEDERS["IEEE 123"]
    feeder = ng.from_opendss(path)
    scales = np.random.default_rng(1).uniform(0.5, 1.5, (n, feeder.n_load))
    ng.power_flow_3ph(feeder, scales[:256]).v.block_until_ready()  # compile a chunk shape
    jax.block_until_ready(ng.power_flow_3ph(feeder, scales).v)
    t0 = time.perf_counter()
    sol = ng.power_flow_3ph(feeder, scales)
    jax.block_until_ready(sol.v)
    t_ng = time.perf_counter() - t0
    t_dss, names, v_dss = opendss_loop(path, feeder, scales)
    pos = [names.index(nm) for nm in feeder.node_names]
    err = np.max(np.abs(np.asarray(sol.v) - v_dss[:, pos]) / np.abs(v_dss[:, pos]))
    print(f"\nIEEE 123, {n} scenarios, one run (OpenDSS at its default tolerance 1e-4):")
    print("| tool | power flows / s | ratio |\n|---|---:|---:|")
    print(f"| ng.power_flow_3ph (dense, batched) | {n / t_ng:,.0f} | {t_dss / t_ng:.1f} |")
    print(f"| OpenDSS snap solves in a loop (dss-python) | {n / t_dss:,.0f} | 1.0 |")
    print(f"max relative |dV| between the two: {err:.1e}; all ours converged: "
          f"{bool(np.all(sol.converged))}")  # fmt: skip


def scaling():
    base = ng.from_opendss(FEEDERS["IEEE 123"])
    rng = np.random.default_rng(2)
    rows = []
    for copies in (1, 2, 4, 11):
        feeder = ng.replicate(base, copies)
        scales = rng.uniform(0.5, 1.5, (256, feeder.n_load))
        for method in ("dense", "tree"):
            if method == "dense" and feeder.n_node > 1200:
                continue
            run = lambda m=method, f=feeder: ng.power_flow_3ph(f, scales, method=m).v  # noqa: E731
            jax.block_until_ready(run())
            t0 = time.perf_counter()
            jax.block_until_ready(run())
            us = (time.perf_counter() - t0) / scales.shape[0] * 1e6
            rows.append((feeder.n_node, method, us))
    print("\nIEEE 123 replicated behind its source, 256 scenarios:")
    print("| nodes | method | us per scenario | us per scenario and node |\n|---:|---|---:|---:|")
    for n, m, us in rows:
        print(f"| {n} | {m} | {us:.0f} | {us / n:.3f} |")
    tree = [(n, us) for n, m, us in rows if m == "tree"]
    k = np.polyfit(np.log([t[0] for t in tree]), np.log([t[1] for t in tree]), 1)[0]
    print(f"fitted exponent of the block-tree cost (us per scenario ~ nodes^k): k = {k:.2f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=200)
    ap.add_argument("--speed", type=int, default=10_000)
    args = ap.parse_args()
    validate(args.scenarios)
    speed(args.speed)
    scaling()


if __name__ == "__main__":
    main()
