"""The exact unbalanced power flow against OpenDSS: validation, speed and cost against size.

1. **Validation** on the IEEE 13, 34, 37 and 123-bus feeders shipped with the package
   (`ng.ieee13()` ...), with OpenDSS's tolerance at 1e-12 and the same frozen regulator
   taps: at nominal load, and on `--scenarios` random scenarios (each load scaled by
   U(0.5, 1.5), PV injections of U(0, 50) kW and U(-20, 20) kvar at 5 random DER sites),
   max relative |dV| per port (node to ground; on IEEE 37, a three-wire delta, between
   phases), and how many scenarios `check_unique` flags as having a second solution.
2. **Speed**, side by side in one run: `--speed` IEEE 123 scenarios (random load scalings)
   through `ng.power_flow_3ph` (batched, after a compiling warm-up; at tol 1e-12 and 1e-6)
   against OpenDSS snap solves in a loop over the same scenarios (each load's kW/kvar set
   through the API, then `Solve`; at OpenDSS's default tolerance and at 1e-12), as power
   flows per second.
3. **Cost against size**: IEEE 123 replicated behind its source (`ng.replicate`) to about
   3,000 nodes, the dense Z-bus and the block-tree methods, microseconds per scenario,
   with the fitted exponent of each.

    python benchmarks/powerflow_3ph.py [--scenarios 200] [--speed 10000]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402

FEEDERS = {"IEEE 13": "ieee13", "IEEE 34": "ieee34", "IEEE 37": "ieee37", "IEEE 123": "ieee123"}


def reference(path, feeder, scale=None, der=None, p=None, q=None):
    """OpenDSS's node voltages (V), in the feeder's node order."""
    names, v = ng.opendss_voltages(
        path, taps=feeder.taps, load_scale=scale, der=der, der_p=p, der_q=q
    )
    pos = {n: i for i, n in enumerate(names)}
    return v[[pos[n] for n in feeder.node_names]]


def ports(feeder, v):
    """Complex port voltages from node voltages (`..., n`)."""
    a, b = np.asarray(feeder.port_a), np.asarray(feeder.port_b)
    v = np.asarray(v)
    return v[..., a] - np.where(b >= 0, v[..., np.maximum(b, 0)], 0.0)


def validate(n_scenarios):
    rows = []
    for name, key in FEEDERS.items():
        path = ng.circuit_path(key)
        feeder = getattr(ng, key)()
        rng = np.random.default_rng(0)
        scale = rng.uniform(0.5, 1.5, (n_scenarios, feeder.n_load))
        p = np.zeros((n_scenarios, feeder.n_der))
        q = np.zeros((n_scenarios, feeder.n_der))
        sites = [np.sort(rng.choice(feeder.n_der, 5, replace=False)) for _ in range(n_scenarios)]
        for k, s in enumerate(sites):
            p[k, s], q[k, s] = rng.uniform(0, 0.05, 5), rng.uniform(-0.02, 0.02, 5)
        ref0 = reference(path, feeder)
        refs, failed = [], 0
        for k, s in enumerate(sites):
            try:
                refs.append(
                    reference(
                        path, feeder, scale[k], [feeder.der_names[i] for i in s], p[k, s], q[k, s]
                    )
                )
            except RuntimeError:  # OpenDSS itself did not converge at tolerance 1e-12
                refs.append(None)
                failed += 1
        errs, second = {}, 0
        flagged = int(np.sum(ng.power_flow_3ph(feeder, scale, p, q, check_unique=True).ambiguous))
        for method in ("dense", "tree"):
            nominal = ng.power_flow_3ph(feeder, method=method)
            r0 = ports(feeder, ref0)
            err0 = np.max(np.abs(ports(feeder, nominal.voltage) - r0) / np.abs(r0))
            batch = ng.power_flow_3ph(feeder, scale, p, q, method=method)
            e, other = [], 0
            for k, r in enumerate(refs):
                if r is None:
                    continue
                rp = ports(feeder, r)
                err = np.max(np.abs(ports(feeder, batch.voltage[k]) - rp) / np.abs(rp))
                # A different answer that still solves the same equations (OpenDSS's
                # voltages meet our KCL to 1e-6 A) is a second solution, not an error.
                if err > 1e-6 and kcl_residual(feeder, scale[k], p[k], q[k], r) <= 1e-6:
                    other += 1
                    continue
                e.append(err)
            errs[method] = (err0, max(e, default=np.nan), bool(np.all(batch.converged)))
            second = max(second, other)
        rows.append(
            (
                name,
                feeder.n_node,
                feeder.n_load,
                feeder.n_der,
                "line-line" if np.all(np.asarray(feeder.der_b) >= 0) else "node-ground",
                errs,
                n_scenarios - failed,
                second,
                flagged,
            )
        )
    print(
        "Max relative |dV| per port against OpenDSS (tolerance 1e-12, same frozen taps, "
        "controls off), at nominal and on random scenarios:"
    )
    print(
        "| feeder | nodes | loads | DER sites | dense: nominal | dense: random | "
        "tree: nominal | tree: random | scenarios | OpenDSS elsewhere | flagged by "
        "check_unique | all converged |"
    )
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for name, n, nl, nd, kind, e, m, other, flagged in rows:
        print(
            f"| {name} | {n} | {nl} | {nd} {kind} | {e['dense'][0]:.1e} | {e['dense'][1]:.1e} "
            f"| {e['tree'][0]:.1e} | {e['tree'][1]:.1e} | {m} | {other} | {flagged} | "
            f"{e['dense'][2] and e['tree'][2]} |"
        )
    print(
        "'OpenDSS elsewhere': scenarios where OpenDSS lands on another solution of the same "
        "equations (the two differ by more than 1e-6, yet its voltages meet our KCL to "
        "1e-6 A: a load sits at the Vminpu switch of its law, where the law jumps), left "
        "out of the maxima; 'flagged': those where a second start from the solution "
        "scaled by 1.02 or 0.98 finds another solution."
    )


def kcl_residual(feeder, scale, p, q, v):
    """max |Y v - I_source - I_injections(v)| (A) in this library's equations."""
    import jax.numpy as jnp

    from neogrid_jax import internal

    z = internal.zbus_3ph(feeder, "dense")
    sc = z.prepare(jnp.asarray(scale), jnp.asarray(p), jnp.asarray(q))
    inj = np.asarray(internal.node_injections(feeder, sc, jnp.asarray(v)))
    return float(np.max(np.abs(np.asarray(feeder.i_source) + inj - np.asarray(feeder.y) @ v)))


def opendss_loop(path, feeder, scales, tolerance=None):
    from neogrid_jax.internal import opendss

    _compile, _engine = opendss._compile, opendss._engine

    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    for name, tap in feeder.taps:
        dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    dss.Text.Command = "set controlmode=off"
    if tolerance is not None:
        dss.Text.Command = f"set tolerance={tolerance!r}"
        dss.Text.Command = "set maxiterations=500"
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
    path = ng.circuit_path("ieee123")
    feeder = ng.from_opendss(path)
    scales = np.random.default_rng(1).uniform(0.5, 1.5, (n, feeder.n_load))
    rows = []
    exact = None
    for tol in (1e-12, 1e-6, 1e-4):
        run = lambda t=tol: ng.power_flow_3ph(feeder, scales, tol=t)  # noqa: E731
        jax.block_until_ready(run().v)  # compile
        t0 = time.perf_counter()
        sol = run()
        jax.block_until_ready(sol.voltage)
        t = time.perf_counter() - t0
        v = np.asarray(sol.voltage)
        exact = v if exact is None else exact
        rows.append(
            (f"ng.power_flow_3ph (dense, batched), tol {tol:g}", t, v, bool(np.all(sol.converged)))
        )
    for tol, label in ((None, "default tolerance 1e-4"), (1e-12, "tolerance 1e-12")):
        t, names, v = opendss_loop(path, feeder, scales, tol)
        pos = [names.index(nm) for nm in feeder.node_names]
        rows.append((f"OpenDSS snap solves in a loop (dss-python), {label}", t, v[:, pos], True))
    t_ref = rows[-1][1]
    t_default = next(t for label, t, _, _ in rows if "default tolerance" in label)
    print(
        f"\nIEEE 123, {n:,} scenarios (each load scaled by U(0.5, 1.5)), one run, 2 cores; "
        "error: max relative |dV| against ng at tol 1e-12:"
    )
    print(
        "| tool | power flows / s | vs OpenDSS at 1e-12 | vs OpenDSS at 1e-4 | error | converged |"
    )
    print("|---|---:|---:|---:|---:|---|")
    for label, t, v, ok in rows:
        err = np.max(np.abs(v - exact) / np.abs(exact))
        print(
            f"| {label} | {n / t:,.0f} | {t_ref / t:.1f} | {t_default / t:.1f} | {err:.1e} | {ok} |"
        )


def scaling():
    base = ng.ieee123()
    rng = np.random.default_rng(2)
    rows = []
    for copies in (1, 2, 4, 11):
        feeder = ng.replicate(base, copies)
        scales = rng.uniform(0.5, 1.5, (256, feeder.n_load))
        for method in ("dense", "tree"):
            run = lambda m=method, f=feeder, s=scales: ng.power_flow_3ph(f, s, method=m)  # noqa: E731
            jax.block_until_ready(run().v)
            t0 = time.perf_counter()
            sol = run()
            jax.block_until_ready(sol.v)
            us = (time.perf_counter() - t0) / scales.shape[0] * 1e6
            rows.append((feeder.n_node, method, us, float(np.mean(sol.steps))))
    print("\nIEEE 123 replicated behind its source (ng.replicate), 256 scenarios:")
    print("| nodes | method | us per scenario | us per scenario and node | mean steps |")
    print("|---:|---|---:|---:|---:|")
    for n, m, us, st in rows:
        print(f"| {n} | {m} | {us:,.0f} | {us / n:.3f} | {st:.1f} |")
    for method in ("dense", "tree"):
        pts = [(n, us) for n, m, us, _ in rows if m == method]
        k = np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)[0]
        print(f"fitted exponent, {method} (us per scenario ~ nodes^k): k = {k:.2f}")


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
