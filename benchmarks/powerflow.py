"""Batch AC power flow throughput on case33bw, against pandapower and power-grid-model.

The same 20,000 dataset-1 scenarios (CONVENTIONS.md section 3) are solved by:

- `neogrid_jax.power_flow` (after warm-up; stops per chunk at a 1e-11 p.u. update),
- a pandapower `runpp` loop (Newton, tolerance 1e-10; timed on 200 scenarios),
- power-grid-model batch calculations (Newton-Raphson and iterative current, sequential
  and all threads; error tolerance 1e-10), if installed,
- lightsim2grid `InjectionSweepCPP` with NR-KLU (flat start per scenario, 1 and 2
  threads, tolerance 1e-10), if installed.

Prints power flows per second, the ratio to neogrid_jax, and the max voltage difference to
pandapower on the 200 scenarios. Then the time per scenario of `power_flow` on synthetic
radial feeders of about 33, 330 and 3300 buses (copies of the 33-bus tree).

    python benchmarks/powerflow.py [--scenarios 20000]
"""

import argparse
import copy
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandapower as pp  # noqa: E402
import pandapower.networks as pn  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402

warnings.simplefilter("ignore")


def best_of(f, repeat=3):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return out, best


def run_neogrid(feeder, p, q):
    pj, qj = jnp.asarray(p), jnp.asarray(q)
    jax.block_until_ready(ng.power_flow(feeder, pj, qj))
    sol, dt = best_of(lambda: jax.block_until_ready(ng.power_flow(feeder, pj, qj)))
    assert bool(jnp.all(sol.converged))
    return np.asarray(sol.v), dt


def run_pandapower(net, p, q):
    net = copy.deepcopy(net)
    loads = net.load.index.to_numpy()
    pp.runpp(net, algorithm="nr", tolerance_mva=1e-10)  # warm-up (numba compilation, if any)
    out = []
    t = time.perf_counter()
    for k in range(p.shape[0]):
        net.load.loc[loads, "p_mw"] = p[k]
        net.load.loc[loads, "q_mvar"] = q[k]
        pp.runpp(net, algorithm="nr", tolerance_mva=1e-10)
        out.append(net.res_bus.vm_pu.to_numpy()[1:].copy())
    return np.stack(out), time.perf_counter() - t


def run_pgm(net, p, q):
    import pandas as pd
    from power_grid_model import CalculationMethod, PowerGridModel, initialize_array
    from power_grid_model_io.converters import PandaPowerConverter

    data = {k: net[k] for k in net.keys() if isinstance(net[k], pd.DataFrame)}
    input_data, _ = PandaPowerConverter().load_input_data(data)
    loads = input_data["sym_load"]
    loads = loads[loads["type"] == 0]  # constant power only
    input_data["sym_load"] = loads
    input_data["source"]["sk"] = 1e40
    input_data["source"]["u_ref"] = 1.0
    node_ids = list(input_data["node"]["id"])
    # node order follows net.bus; feeder bus i is pandapower bus i + 1 here
    col = np.array([node_ids.index(n) - 1 for n in loads["node"]])
    batch = initialize_array("update", "sym_load", p.shape)
    batch["id"] = loads["id"][None, :]
    batch["status"] = 1
    batch["p_specified"] = 1e6 * p[:, col]
    batch["q_specified"] = 1e6 * q[:, col]
    model = PowerGridModel(input_data)
    results = {}
    for method, mname in (
        (CalculationMethod.newton_raphson, "Newton-Raphson"),
        (CalculationMethod.iterative_current, "iterative current"),
    ):
        for threading, tname in ((-1, "1 thread"), (0, "all threads")):

            def calc(method=method, threading=threading):
                return model.calculate_power_flow(
                    update_data={"sym_load": batch},
                    symmetric=True,
                    error_tolerance=1e-10,
                    max_iterations=50,
                    calculation_method=method,
                    threading=threading,
                )

            out, dt = best_of(calc, repeat=2)
            u = out["node"]["u_pu"][:, 1:]
            results[f"power-grid-model {mname}, {tname}"] = (u, dt)
    return results


def run_lightsim2grid(net, p, q):
    from lightsim2grid.gridmodel import init_from_pandapower
    from lightsim2grid.lightsim2grid_cpp import InjectionSweepCPP

    try:
        from lightsim2grid.algorithm import AlgorithmType
    except ImportError:  # older releases
        from lightsim2grid.solver import SolverType as AlgorithmType
    results = {}
    v_init = np.ones(len(net.bus), dtype=complex)
    for threads in (1, 2):
        comp = InjectionSweepCPP(init_from_pandapower(net))
        comp.change_algorithm(AlgorithmType.NR_KLU)
        comp.nb_thread = threads
        # the first modify call fixes the batch size: warm up at full size
        comp.modify_load_p(np.ascontiguousarray(p))
        comp.modify_load_q(np.ascontiguousarray(q))

        def calc(comp=comp):
            comp.compute(v_init, 50, 1e-10)
            assert comp.get_status() == 1
            return np.abs(comp.get_voltages())

        u, dt = best_of(calc, repeat=2)
        results[f"lightsim2grid InjectionSweep NR-KLU, {threads} thread(s)"] = (u[:, 1:], dt)
    return results


def synthetic(copies):
    base = ng.ieee33()
    par0 = np.asarray(base.parent_static)
    parent = np.concatenate([np.where(par0 < 0, -1, par0 + 32 * c) for c in range(copies)])
    r = np.tile(np.asarray(base.r), copies)
    x = np.tile(np.asarray(base.x), copies)
    return ng.radial_feeder(
        parent,
        r,
        x,
        np.tile(np.asarray(base.p_nom), copies),
        np.tile(np.asarray(base.q_nom), copies),
        base_mva=base.base_mva,
        name=f"synthetic-{32 * copies}",
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=20_000)
    args = ap.parse_args()
    feeder = ng.ieee33()
    net = pn.case33bw()
    p, q = internal.sample_loads(feeder, args.scenarios, seed=0)
    rows = []
    v_ng, dt = run_neogrid(feeder, p, q)
    rows.append(("neogrid_jax power_flow (auto = dense)", args.scenarios / dt, v_ng))
    v_loose, dt = run_neogrid_method(feeder, p, q, "dense", tol=1e-9)
    rows.append(("neogrid_jax power_flow (dense, tol=1e-9)", args.scenarios / dt, v_loose))
    v_sw, dt = run_neogrid_method(feeder, p, q, "tree")
    rows.append(("neogrid_jax power_flow (tree)", args.scenarios / dt, v_sw))
    n_pp = min(200, args.scenarios)
    v_pp, dt = run_pandapower(net, p[:n_pp], q[:n_pp])
    rows.append(("pandapower runpp loop (Newton)", n_pp / dt, v_pp))
    try:
        for label, (u, dt) in run_pgm(net, p, q).items():
            rows.append((label, args.scenarios / dt, u))
    except ImportError:
        print("(power-grid-model not installed: pip install '.[bench]')")
    try:
        for label, (u, dt) in run_lightsim2grid(net, p, q).items():
            rows.append((label, args.scenarios / dt, u))
    except ImportError:
        print("(lightsim2grid not installed: pip install '.[bench]')")
    ref = rows[0][1]
    print(f"case33bw, {args.scenarios} dataset-1 scenarios, device {jax.devices()[0]}")
    print("| tool | power flows / s | neogrid_jax / tool | max \\|v - v_pandapower\\| (200) |")
    print("|---|---:|---:|---:|")
    for label, rate, v in rows:
        diff = np.max(np.abs(v[:n_pp] - v_pp))
        print(f"| {label} | {rate:,.0f} | {ref / rate:.2f} | {diff:.1e} |")

    print("\nsynthetic radial feeders (copies of the 33-bus tree), 1000 scenarios each")
    print("| buses | method | ms per 1000 scenarios | us per scenario per bus |")
    print("|---:|---|---:|---:|")
    for copies in (1, 10, 103):
        f = synthetic(copies)
        ps, qs = internal.sample_loads(f, 1000, seed=0, q_perturbation=None)
        methods = ("dense", "tree") if f.n_bus <= 512 else ("tree",)
        for m in methods:
            _, dt = run_neogrid_method(f, ps, qs, m)
            print(f"| {f.n_bus} | {m} | {1e3 * dt:.1f} | {1e6 * dt / 1000 / f.n_bus:.3f} |")


def run_neogrid_method(feeder, p, q, method, tol=1e-11):
    pj, qj = jnp.asarray(p), jnp.asarray(q)
    run = lambda: jax.block_until_ready(ng.power_flow(feeder, pj, qj, method=method, tol=tol))
    run()
    sol, dt = best_of(run)
    assert bool(jnp.all(sol.converged))
    return np.asarray(sol.v), dt


if __name__ == "__main__":
    main()
