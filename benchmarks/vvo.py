"""VVO MILP timing (paper Table 2 setting): the 64-unit ReLU surrogate embedded by big-M.

For the 20 test scenarios of dataset 2 (samples 80..99) and the default 32-DER placement:
median and max solve time per scenario (cvxpy + HiGHS, exact per-scenario bounds, DPP
re-solve), model build time, the number of binaries with exact bounds vs a naive uniform
big-M (M = 10, a binary on every unit), the time ratio of the two, and the same MILP
through Pyomo + OMLT with CBC or HiGHS (the paper's toolchain) if installed.

    python benchmarks/vvo.py [--steps 20000]
"""

import argparse
import shutil
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import neogrid_jax as ng  # noqa: E402


def timed_solves(prob, p, q):
    sols = [prob.solve(p[k], q[k], mip_gap=1e-7) for k in range(p.shape[0])]
    return sols, np.array([s.solve_time for s in sols])


def omlt_solve(model, feeder, p, q, solver_name):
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
    solver.solve(m)
    return pyo.value(m.obj), time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000)
    args = ap.parse_args()
    feeder = ng.ieee33()
    train, _ = ng.make_dataset(feeder, 20_000, seed=0).split(16_000)
    nn = ng.fit_mlp(train, key=jax.random.PRNGKey(0), steps=args.steps, batch_size=512,
                    learning_rate=1e-3, progress=False)  # fmt: skip
    test = ng.make_dataset(feeder, 100, seed=1, q_perturbation=None).subset(slice(80, 100))
    p, q = np.asarray(test.p), np.asarray(test.q)
    rows = []
    ref_obj = None
    for label, big_m in (("exact bounds", None), ("naive big-M = 10", 10.0)):
        prob = ng.VVOProblem(nn, feeder, big_m=big_m)
        sols, times = timed_solves(prob, p, q)
        objs = np.array([s.objective for s in sols])
        ref_obj = objs if ref_obj is None else ref_obj
        rows.append((f"cvxpy + HiGHS, {label}", prob.build_time, np.median(times), times.max(),
                     np.mean([s.n_binary for s in sols]), np.max(np.abs(objs - ref_obj))))  # fmt: skip
    for solver_name in ("cbc", "appsi_highs"):
        try:
            import pyomo.environ as pyo

            if solver_name == "cbc" and shutil.which("cbc") is None:
                raise ImportError("cbc not on PATH")
            if not pyo.SolverFactory(solver_name).available(exception_flag=False):
                raise ImportError(f"{solver_name} not available")
            out = [omlt_solve(nn, feeder, p[k], q[k], solver_name) for k in range(p.shape[0])]
            objs = np.array([o[0] for o in out])
            times = np.array([o[1] for o in out])
            rows.append((f"Pyomo + OMLT + {solver_name} (incl. build)", float("nan"),
                         np.median(times), times.max(), float("nan"),
                         np.max(np.abs(objs - ref_obj))))  # fmt: skip
        except ImportError as e:
            print(f"(Pyomo + OMLT + {solver_name} skipped: {e})")
    print(f"VVO MILP, 64 hidden units, {feeder.n_der} DERs, 20 test scenarios, device cpu")
    print(
        "| method | build (s) | median solve (s) | max solve (s) | binaries (mean) | max objective diff |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for label, build, med, mx, nb, diff in rows:
        print(f"| {label} | {build:.3f} | {med:.3f} | {mx:.3f} | {nb:.1f} | {diff:.1e} |")
    print(f"naive / exact median time ratio: {rows[1][2] / rows[0][2]:.2f}")


if __name__ == "__main__":
    main()
