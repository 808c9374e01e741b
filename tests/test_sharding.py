"""Sharded batches across two (forced) host devices give the single-device numbers."""

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from jax.sharding import Mesh

import neogrid_jax as ng
from neogrid_jax import internal

TOL = 1e-12


def _two_device_run():
    # XLA_FLAGS must be set before JAX starts, so the check runs in a fresh interpreter.
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    script = Path(__file__).with_name("_sharded_check.py")
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_sharded_equals_unsharded_on_two_devices():
    """One subprocess (about a minute) checks everything, so xdist cannot run it twice."""
    r = _two_device_run()
    assert r["devices"] == 2 and r["default_mesh_size"] == 2
    assert r["pandapower_at_import"] is False  # `import neogrid_jax` leaves pandapower out
    assert r["pandapower_after_ieee33"] is False  # and so does `ng.ieee33()`
    # each of the host's two CPU devices takes half its chunk budget; one device all of it
    assert r["chunks"] == {"one": [8, 4, 256], "two": [4, 2, 256], "default": [4, 2, 256]}
    for method in ("dense", "tree"):  # power flow
        assert r[f"pf_{method}_converged"], method
        assert r[f"pf_{method}"] <= TOL, (method, r[f"pf_{method}"])
        assert r[f"pf_{method}_angle"] <= TOL, method
        assert r[f"pf_{method}_same_iterations"], method
    assert r["pf_grad"] <= TOL
    assert r["pf_explicit_mesh"] <= TOL  # a jax.make_mesh (Explicit axes) mesh
    # an even batch stays split over both devices
    assert r["pf_output_spec"] == "P('batch',)" and r["pf_output_devices"] == 2
    # dataset generation
    assert r["dataset_pq_equal"] and r["dataset_v"] <= TOL
    # one training step each: it moved the parameters (the comparison is not vacuous) ...
    assert r["mlp_step_size"] > 1e-4 and r["vvc_step_size"] > 1e-4
    # ... by the same amounts on one and on two devices
    assert r["mlp_step"] <= TOL and r["vvc_step"] <= TOL
    # a model trained on the mesh, in the closed loop on it (the DEQ step above used it)
    assert r["nn_closed_loop_converged"] and r["nn_closed_loop"] <= TOL


def test_two_processes_with_jax_distributed():
    """benchmarks/multihost_cpu.py: two CPU processes joined by jax.distributed (gloo)."""
    script = Path(__file__).parents[1] / "benchmarks" / "multihost_cpu.py"
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    lines = [
        ln
        for ln in proc.stdout.splitlines()
        if ln.startswith("process ") and "global devices" in ln
    ]
    assert len(lines) == 2
    for ln in lines:
        assert "2 global devices (1 local)" in ln and "fully addressable: False" in ln
        diffs = [float(x) for x in re.findall(r"\d\.\de[+-]\d\d", ln.split("= ")[1])]
        assert len(diffs) == 3 and max(diffs) <= TOL, ln
    # the SimBench year, its time axis split over the two processes (each held a part,
    # the parts disjoint and together the year), to the bit
    assert "the year split over the two processes: True" in proc.stdout, proc.stdout[-2000:]
    held = re.findall(r"process (\d) held the year's steps (\[.*\])", proc.stdout)
    assert sorted(p for p, _ in held) == ["0", "1"] and held[0][1] != held[1][1]
    assert "bit-identical: True" in proc.stdout, proc.stdout[-2000:]


def test_one_device_mesh_is_plain_path():
    feeder = ng.ieee33()
    p, q = internal.sample_loads(feeder, 5, seed=0)
    one = Mesh(np.asarray(jax.devices()[:1]), ("batch",))
    a = ng.power_flow(feeder, p, q, mesh=one)
    b = ng.power_flow(feeder, p, q)
    np.testing.assert_array_equal(np.asarray(a.v), np.asarray(b.v))


def test_bad_mesh_and_shard_batch_errors():
    feeder = ng.ieee33()
    p, q = internal.sample_loads(feeder, 2, seed=0)
    with pytest.raises(ValueError, match="mesh"):
        ng.power_flow(feeder, p, q, mesh="gpu")
    mesh = ng.default_mesh()
    x = ng.shard_batch(np.zeros((mesh.size * 3, 4)), mesh)
    assert x.sharding == ng.batch_sharding(mesh)
    with pytest.raises(ValueError, match="divisible"):
        ng.shard_batch(np.zeros((mesh.size * 3 + 1, 4)) if mesh.size > 1 else np.zeros(()), mesh)


def _cli_devices(**env):
    """`neogrid info` in a fresh interpreter: the JAX devices the command ran on."""
    base = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    base["XLA_FLAGS"] = " ".join(
        f for f in base.get("XLA_FLAGS", "").split() if "device_count" not in f
    )
    proc = subprocess.run(
        [sys.executable, "-m", "neogrid_jax._cli", "info"],
        capture_output=True,
        text=True,
        env={**base, "JAX_PLATFORMS": "cpu", **env},
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("devices: "))
    return int(line.split()[1]), line


def test_the_command_line_gives_jax_one_cpu_device_per_core():
    cores = len(os.sched_getaffinity(0))
    n, line = _cli_devices()
    assert n == cores, line
    assert ("one per core" if cores > 1 else "one core") in line
    # a count the user set is kept, whichever way it was set
    assert _cli_devices(JAX_NUM_CPU_DEVICES="3")[0] == 3
    n, line = _cli_devices(XLA_FLAGS="--xla_force_host_platform_device_count=3")
    assert n == 3 and "XLA_FLAGS" in line
    # the packaged feeders keep JAX's default (their batches are small)
    parse = lambda *a: argparse.Namespace(**dict(zip(("command", "feeder"), a)))  # noqa: E731
    assert internal.cli._packaged(parse("reproduce", "ieee33"))
    assert internal.cli._packaged(parse("powerflow", "ieee123"))
    assert not internal.cli._packaged(parse("reproduce", "simbench:1-MV-rural--2-sw"))
    assert not internal.cli._packaged(parse("info"))
    # JAX already running (this process, with an array made): nothing changes, and the
    # line says so
    jax.numpy.zeros(()).block_until_ready()
    before = jax.config.jax_num_cpu_devices
    assert ng.use_every_core().startswith("JAX was already running")
    assert jax.config.jax_num_cpu_devices == before
