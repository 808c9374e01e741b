"""Run in a subprocess with two host devices (see test_sharding.py); prints JSON.

Compares each batched entry point on a two-device mesh against a one-device mesh.
"""

import os

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2 " + os.environ.get(
    "XLA_FLAGS", ""
)

import json  # noqa: E402
import sys  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402

import neogrid_jax as ng  # noqa: E402
from neogrid_jax import internal  # noqa: E402

# A fresh interpreter: whether importing the package imported pandapower (it should not:
# that import takes seconds, and a circuit read from OpenDSS never needs it).
PANDAPOWER_AT_IMPORT = "pandapower" in sys.modules


def maxdiff(a, b):
    return float(
        max(
            np.max(np.abs(np.asarray(x) - np.asarray(y)))
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
        )
    )


def main():
    devices = jax.devices()
    assert len(devices) == 2, devices
    one = Mesh(np.asarray(devices[:1]), ("batch",))
    two = ng.default_mesh()
    out = {
        "devices": len(devices),
        "default_mesh_size": int(two.size),
        "pandapower_at_import": PANDAPOWER_AT_IMPORT,
    }
    # Default chunks per device (rural and urban MVLV sizes, and IEEE 33's): the host's
    # budget is shared by its two CPU devices.
    from neogrid_jax._sharding import default_chunk

    out["chunks"] = {
        name: [default_chunk(None, n, 256, mesh) for n in (5478, 10452, 32)]
        for name, mesh in (("one", one), ("two", two), ("default", None))
    }
    feeder = ng.ieee33()
    # the packaged feeders' data ships with the package: building one imports no pandapower
    out["pandapower_after_ieee33"] = "pandapower" in sys.modules
    p, q = internal.sample_loads(feeder, 301, seed=3)
    # The tree method on a shallow tree of as many buses (3 levels, not IEEE 33's 17): the
    # sharding is the same, and the sweeps compile in a fraction of the time.
    parents = [-1] * 4 + [i % 4 for i in range(12)] + [4 + i % 12 for i in range(16)]
    m = len(parents)
    shallow = ng.radial_feeder(
        parents, [0.004] * m, [0.006] * m, [0.03] * m, [0.015] * m, base_mva=1.0
    )
    cases = {
        "dense": (feeder, p, q),
        "tree": (shallow, *internal.sample_loads(shallow, 301, seed=3)),
    }
    single = {}
    for method, n in (("dense", 300), ("tree", 301)):  # 301: exercises the padding
        grid, pm, qm = cases[method]
        a = ng.power_flow(grid, pm[:n], qm[:n], method=method, mesh=one)
        b = ng.power_flow(grid, pm[:n], qm[:n], method=method, mesh=two)
        single[method] = a.v
        out[f"pf_{method}"] = maxdiff(a.v, b.v)
        out[f"pf_{method}_angle"] = maxdiff(a.angle, b.angle)
        out[f"pf_{method}_same_iterations"] = bool(np.array_equal(a.steps, b.steps))
        out[f"pf_{method}_converged"] = bool(np.all(a.converged) and np.all(b.converged))
        if method == "dense":  # an even batch stays sharded over both devices
            out["pf_output_spec"] = str(b.v.sharding.spec)
            out["pf_output_devices"] = len(b.v.sharding.device_set)
    # A mesh from jax.make_mesh has Explicit axes (resharded, not constrained).
    explicit = jax.make_mesh((2,), ("batch",))
    c = ng.power_flow(feeder, p[:300], q[:300], method="dense", mesh=explicit)
    out["pf_explicit_mesh"] = maxdiff(c.v, single["dense"])
    # Gradients through the sharded power flow.
    g1, g2 = (
        jax.grad(lambda pp, m=m: ng.power_flow(feeder, pp, q[:8], mesh=m).v.sum())(p[:8])
        for m in (one, two)
    )
    out["pf_grad"] = maxdiff(g1, g2)
    d1 = ng.make_dataset(feeder, 101, seed=5, mesh=one)
    d2 = ng.make_dataset(feeder, 101, seed=5, mesh=two)
    out["dataset_v"] = maxdiff(d1.v, d2.v)
    out["dataset_pq_equal"] = bool(np.array_equal(d1.p, d2.p) and np.array_equal(d1.q, d2.q))
    key = jax.random.PRNGKey(0)
    m1 = ng.fit_mlp(d1, hidden=16, key=key, steps=1, batch_size=63, progress=False, mesh=one)
    m2 = ng.fit_mlp(d1, hidden=16, key=key, steps=1, batch_size=63, progress=False, mesh=two)
    out["mlp_step"] = maxdiff((m1.weights, m1.biases), (m2.weights, m2.biases))
    m0 = ng.fit_mlp(
        d1,
        hidden=16,
        key=key,
        steps=1,
        batch_size=63,
        progress=False,
        learning_rate=1e-12,
        final_learning_rate=1e-12,
        mesh=one,
    )
    out["mlp_step_size"] = maxdiff((m1.weights, m1.biases), (m0.weights, m0.biases))
    d = ng.make_dataset(feeder, 15, seed=6, q_perturbation=None)  # odd batch
    # The NN trained on the two-device mesh (its arrays carry that mesh's sharding): one
    # DEQ training step on each mesh (the DEQ loss and its adjoint) and the closed loop.
    # It enters each device's part as an input; a closure would keep the outer mesh.
    r1, _ = ng.train_vvc(m2, feeder, d, epochs=1, batch_size=15, key=key, progress=False, mesh=one)
    r2, _ = ng.train_vvc(m2, feeder, d, epochs=1, batch_size=15, key=key, progress=False, mesh=two)
    out["vvc_step"] = maxdiff(r1, r2)
    rule = ng.ieee1547_default(feeder)
    c1, c2 = (ng.closed_loop(m2, feeder, rule, d.p, d.q, mesh=m) for m in (one, two))
    out["nn_closed_loop"] = maxdiff(c1.v, c2.v)
    out["nn_closed_loop_converged"] = bool(np.all(c1.converged) and np.all(c2.converged))
    out["vvc_step_size"] = maxdiff(r1, rule)
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main()
