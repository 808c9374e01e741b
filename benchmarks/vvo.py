"""VVO MILP timing: the stages of the fast path switched on one by one, and the peers.

Side by side in one run, on the same ReLU surrogate (64 hidden units) and scenarios, one
row per method: median and max time per scenario (every stage included), free binaries,
fallbacks to the plain MILP, the max relative difference of the reported objectives to the
plain MILP's, and the worst relative excess of the network's objective recomputed at each
answer over the plain MILP's answer:

- plain MILP: cvxpy + HiGHS with exact interval bounds (no incumbent, no tightening);
- + incumbent: a walk over the network's linear pieces gives HiGHS a cutoff;
- + cutoff bound tightening: two rounds of LP bound tightening under that cutoff;
- + bounds from the LPs' duals: each tightening LP's duals bound the other units' LPs
  (Lagrangian bounds), settling some units without their own LP;
- full default (`ng.vvo_problem(nn, feeder)`): the above with HiGHS's primal heuristics
  off (RENS, RINS, root reduced cost, feasibility jump, ZI round, shifting);
- Pyomo + OMLT (`ReluBigMFormulation`) with CBC (the paper's toolchain) and with HiGHS
  (appsi), model build included.

Feeders: `ieee33` (32 DERs; the 20 test scenarios of dataset 2), `cigre-mv`, or a
`neogrid reproduce` output folder of a SimBench grid (`--from DIR`: its NN and its 192 VVO
quarter-hours). The NN is trained as `neogrid reproduce` trains it unless `--from` names
a run that has one.

    python benchmarks/vvo.py [--feeder ieee33 | cigre-mv] [--from results/mv] [--scenarios 20]
"""

import argparse
import json
import logging
import shutil
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402

STAGES = (
    ("plain MILP", dict(incumbent=False, tighten_rounds=0)),
    ("+ incumbent", dict(incumbent=True, tighten_rounds=0, heuristics=True)),
    ("+ cutoff bound tightening", dict(tighten_rounds=2, dual_bounds=False, heuristics=True)),
    ("+ bounds from the LPs' duals", dict(tighten_rounds=2, heuristics=True)),
    ("full default", dict()),
)


def omlt_solve(model, feeder, p, q, solver_name):
    # Pyomo warns once per fixed input (W1002) when OMLT initialises them; not an error.
    logging.getLogger("pyomo").setLevel(logging.ERROR)
    import pyomo.environ as pyo
    from omlt import OmltBlock
    from omlt.neuralnet import NetworkDefinition, ReluBigMFormulation
    from omlt.neuralnet.layer import DenseLayer, InputLayer

    w1, b1, w2, b2 = (np.asarray(a) for a in model.affine_relu())
    n, der = feeder.n_bus, np.asarray(feeder.der_buses)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    xlo = np.concatenate([p, q])
    xhi = xlo.copy()
    xlo[n + der] = q[der] - hi
    xhi[n + der] = q[der] - lo
    t0 = time.perf_counter()
    net = NetworkDefinition(
        scaled_input_bounds={i: (float(xlo[i]), float(xhi[i])) for i in range(2 * n)}
    )
    inp = InputLayer([2 * n])
    hid = DenseLayer([2 * n], [w1.shape[0]], activation="relu", weights=w1.T, biases=b1)
    out = DenseLayer([w1.shape[0]], [n], activation="linear", weights=w2.T, biases=b2)
    for layer in (inp, hid, out):
        net.add_layer(layer)
    net.add_edge(inp, hid)
    net.add_edge(hid, out)
    m = pyo.ConcreteModel()
    m.nn = OmltBlock()
    m.nn.build_formulation(ReluBigMFormulation(net))
    m.qg = pyo.Var(range(der.size), bounds=lambda _, k: (float(lo[k]), float(hi[k])))
    m.t = pyo.Var(range(n), within=pyo.NonNegativeReals)
    pos = {int(b): k for k, b in enumerate(der)}
    m.link = pyo.Constraint(
        range(2 * n),
        rule=lambda mm, i: (
            mm.nn.inputs[i]
            == (xlo[i] if i < n or (i - n) not in pos else q[i - n] - mm.qg[pos[i - n]])
        ),
    )
    m.up = pyo.Constraint(range(n), rule=lambda mm, i: mm.t[i] >= mm.nn.outputs[i] - 1)
    m.dn = pyo.Constraint(range(n), rule=lambda mm, i: mm.t[i] >= 1 - mm.nn.outputs[i])
    m.obj = pyo.Objective(expr=sum(m.t[i] for i in range(n)))
    solver = pyo.SolverFactory(solver_name)
    if solver_name == "cbc":
        solver.options["ratioGap"] = 1e-7
    else:
        solver.highs_options = {"mip_rel_gap": 1e-7, "mip_abs_gap": 1e-10}
    solver.solve(m)
    q_g = np.array([pyo.value(m.qg[k]) for k in range(der.size)])
    return pyo.value(m.obj), time.perf_counter() - t0, q_g


def setting(args):
    """(feeder, nn, p, q, description)."""
    if args.from_dir:
        out = Path(args.from_dir)
        res = json.loads((out / "results.json").read_text())
        feeder = ng.feeder_by_name(res["settings"]["feeder"])
        nn = ng.load_model(out / "model_nn.npz", feeder)
        meta, arrays = internal.read_npz(out / "selection.npz", "selection")
        _, year = ng.simbench(res["settings"]["feeder"].split(":", 1)[1])
        idx = arrays["vvo"][: args.scenarios]
        desc = res["vvo_scenarios"]
        if idx.size < len(arrays["vvo"]):
            desc = f"the first {idx.size} of its {len(arrays['vvo'])} VVO quarter-hours ({desc})"
        return feeder, nn, np.asarray(year.p)[idx], np.asarray(year.q)[idx], desc
    feeder = ng.feeder_by_name(args.feeder)
    spec = internal.FEEDERS[args.feeder]
    scale = ng.der_load_scale(feeder) if spec.scaled_perturbation else None
    train, _ = ng.make_dataset(feeder, 20_000, seed=0, q_scale=scale).split(16_000)
    nn = ng.fit_mlp(
        train,
        key=jax.random.PRNGKey(0),
        steps=args.steps,
        batch_size=512,
        learning_rate=1e-3,
        progress=False,
    )
    test = ng.make_dataset(feeder, 100, seed=1, q_perturbation=None).subset(slice(80, 100))
    k = args.scenarios
    return feeder, nn, np.asarray(test.p)[:k], np.asarray(test.q)[:k], f"{k} test scenarios"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--feeder", default="ieee33")
    ap.add_argument("--from", dest="from_dir", default=None)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--scenarios", type=int, default=20)
    args = ap.parse_args()
    feeder, nn, p, q, desc = setting(args)
    net = internal.ReluNet(nn, feeder)

    def at_answer(k, q_g):  # the network's own objective at an answer, recomputed
        return net.objective(net.z0(p[k], q[k]), np.asarray(q_g))

    rows, plain_obj, plain_true = [], None, None
    for label, options in STAGES:
        prob = ng.vvo_problem(nn, feeder, **options)
        sols = [prob.solve(p[k], q[k]) for k in range(p.shape[0])]
        times = np.array([s.solve_time for s in sols])
        objs = np.array([s.objective for s in sols])
        true = np.array([at_answer(k, s.q_g) for k, s in enumerate(sols)])
        plain_obj = objs if plain_obj is None else plain_obj
        plain_true = true if plain_true is None else plain_true
        rows.append(
            (
                label,
                np.median(times),
                times.max(),
                np.mean([s.n_binary for s in sols]),
                np.mean([s.n_bound_lp for s in sols]),
                sum(s.fallback for s in sols),
                np.max(np.abs(objs - plain_obj) / np.abs(plain_obj)),
                np.max((true - plain_true) / plain_true),
            )
        )
    for solver_name in ("cbc", "appsi_highs"):
        try:
            import pyomo.environ as pyo

            if solver_name == "cbc" and shutil.which("cbc") is None:
                raise ImportError("cbc not on PATH (Debian: apt-get install coinor-cbc)")
            if not pyo.SolverFactory(solver_name).available(exception_flag=False):
                raise ImportError(f"{solver_name} not available")
            out = [omlt_solve(nn, feeder, p[k], q[k], solver_name) for k in range(p.shape[0])]
            objs, times = np.array([o[0] for o in out]), np.array([o[1] for o in out])
            true = np.array([at_answer(k, o[2]) for k, o in enumerate(out)])
            rows.append(
                (
                    f"Pyomo + OMLT + {solver_name} (incl. build)",
                    np.median(times),
                    times.max(),
                    float("nan"),
                    float("nan"),
                    0,
                    np.max(np.abs(objs - plain_obj) / np.abs(plain_obj)),
                    np.max((true - plain_true) / plain_true),
                )
            )
        except ImportError as e:
            print(f"(Pyomo + OMLT + {solver_name} skipped: {e})")
    print(
        f"VVO MILP on {feeder.name}: {feeder.n_der} DERs, {nn.hidden[0]} hidden units, {desc}; "
        f"device cpu"
    )
    print(
        "| method | median solve (s) | max solve (s) | free binaries (mean) | bound LPs (mean) "
        "| fallbacks | max rel. objective diff to plain | worst rel. excess at the answer "
        "over plain |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, med, mx, nb, nlp, fb, diff, excess in rows:
        print(
            f"| {label} | {med:.3f} | {mx:.3f} | {nb:.1f} | {nlp:.1f} | {fb} | {diff:.1e} | "
            f"{excess:+.1e} |"
        )
    print(
        "'objective diff': the solvers' reported objectives; 'excess at the answer': the "
        "network's sum |v - 1| recomputed at each answer's q_g, minus plain's (negative: "
        "better than the plain MILP's answer)."
    )
    med = {r[0]: r[1] for r in rows}
    default = med["full default"]
    for label, m in med.items():
        if label != "full default":
            print(f"{label} / full default median time: {m / default:.1f}x")


if __name__ == "__main__":
    main()
