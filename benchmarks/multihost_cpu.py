"""Multi-process check on one machine: `jax.distributed` over two CPU processes.

Starts two processes, each with one CPU device. Each one calls
`jax.distributed.initialize` (coordinator on localhost, gloo CPU collectives), builds the
two-device global mesh, and runs the sharded power flow and dataset generation of
docs/parallel.md on the same seeded scenarios, and a SimBench year (35,136 quarter-hours)
through the exact AC closed loop with the IEEE 1547 default rule, its time axis sharded
over the mesh (each process solves half of the year). It then gathers the results and
compares them with a single-process run. The parent reads the SimBench grid and its year
once (simbench's CSV files take seconds) and hands them to the workers in an `.npz`; its
own single-process reference uses the grid as `ng.simbench` returns it.

    python benchmarks/multihost_cpu.py [--code 1-LV-rural1--2-sw]
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile

N_SCENARIOS = 200
YEAR_CODE = "1-LV-rural1--2-sw"


def year_voltages(feeder, p, q, mesh=None):
    """The year `(p, q)` through the exact closed loop (default rule), the time axis over
    `mesh`: `(v at every step and bus, seconds, rows)`, `v` gathered to every process and
    `rows` the `[start, stop)` ranges of the steps this process's devices hold."""
    import time

    import numpy as np

    import neogrid_jax as ng

    rule = ng.ieee1547_default(feeder)
    t0 = time.perf_counter()
    sol = ng.closed_loop("ac", feeder, rule, p, q, mesh=mesh)
    n = sol.v.shape[0]
    rows = sorted(
        {
            (sh.index[0].start or 0, n if sh.index[0].stop is None else sh.index[0].stop)
            for sh in sol.v.addressable_shards
        }
    )
    v = np.asarray(ng.gather(sol.v))
    return v, time.perf_counter() - t0, np.asarray(rows, np.int64)


def write_case(path: str, feeder, year) -> None:
    """A feeder and its year's `(p, q)` in one `.npz` (array fields as arrays, the static
    ones in the JSON metadata), for [`read_case`][]."""
    import numpy as np

    from neogrid_jax._grids.base import feeder_fields
    from neogrid_jax.internal import atomic_savez

    kind, fields = feeder_fields(feeder)
    arrays = {f"feeder_{k}": v for k, v in fields.items() if isinstance(v, np.ndarray)}
    static = {k: v for k, v in fields.items() if f"feeder_{k}" not in arrays}
    atomic_savez(
        path, dict(kind=kind, static=static), **arrays, p=np.asarray(year.p), q=np.asarray(year.q)
    )


def read_case(path: str):
    """`(feeder, p, q)` from [`write_case`][]'s file."""
    from neogrid_jax._grids.base import feeder_from_fields
    from neogrid_jax.internal import read_npz

    meta, arrays = read_npz(path, "case")
    tuples = lambda v: tuple(map(tuples, v)) if isinstance(v, list) else v  # noqa: E731
    fields = {k: tuples(v) for k, v in meta["static"].items()}
    fields.update({k[len("feeder_") :]: v for k, v in arrays.items() if k.startswith("feeder_")})
    return feeder_from_fields(meta["kind"], fields), arrays["p"], arrays["q"]


def worker(process_id: int, port: int, out_path: str, case: str) -> None:
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=f"127.0.0.1:{port}",
        num_processes=2,
        process_id=process_id,
        local_device_ids=[0],
    )
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import neogrid_jax as ng
    from neogrid_jax import internal

    mesh = jax.make_mesh((jax.device_count(),), ("batch",))
    feeder = ng.ieee33()
    p, q = internal.sample_loads(feeder, N_SCENARIOS, seed=0)
    sol = ng.power_flow(feeder, p, q, mesh=mesh)
    v = ng.gather(sol.v)
    data = ng.make_dataset(feeder, N_SCENARIOS, seed=0, mesh=mesh)
    year_v, year_s, year_rows = year_voltages(*read_case(case), mesh)
    meta = dict(
        process=jax.process_index(),
        processes=jax.process_count(),
        devices=jax.device_count(),
        local_devices=jax.local_device_count(),
        fully_addressable=bool(sol.v.is_fully_addressable),
        year_s=year_s,
    )
    from neogrid_jax.internal import atomic_savez

    atomic_savez(
        out_path,
        meta,
        v=np.asarray(v),
        dataset_v=np.asarray(data.v),
        year_v=year_v,
        year_rows=year_rows,
    )
    jax.distributed.shutdown()


def main() -> None:
    code = sys.argv[sys.argv.index("--code") + 1] if "--code" in sys.argv else YEAR_CODE
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    tmp = tempfile.mkdtemp(prefix="neogrid-multihost-")
    import jax

    jax.config.update("jax_enable_x64", True)
    import neogrid_jax as ng

    grid, year = ng.simbench(code)
    case = os.path.join(tmp, "case.npz")
    write_case(case, grid, year)
    paths = [os.path.join(tmp, f"worker{i}.npz") for i in range(2)]
    logs = [open(os.path.join(tmp, f"worker{i}.log"), "w") for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", str(i), str(port), paths[i], case],
            env=env,
            stdout=logs[i],
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]
    from neogrid_jax.internal import read_npz

    results = []
    for i, pr in enumerate(procs):
        rc = pr.wait(timeout=600)
        logs[i].close()
        if rc != 0:  # the folder stays, with the workers' logs
            print(open(logs[i].name).read()[-3000:])
            raise SystemExit(f"worker {i} failed with code {rc} (log: {logs[i].name})")
        meta, arrays = read_npz(paths[i], "worker result")
        results.append(dict(meta, **arrays))
    shutil.rmtree(tmp)  # both workers finished: their results are read

    import numpy as np

    from neogrid_jax import internal

    feeder = ng.ieee33()
    p, q = internal.sample_loads(feeder, N_SCENARIOS, seed=0)
    ref = np.asarray(ng.power_flow(feeder, p, q).v)
    ref_data = np.asarray(ng.make_dataset(feeder, N_SCENARIOS, seed=0).v)
    ref_year, year_s, _ = year_voltages(grid, year.p, year.q)
    for r in results:
        dv = np.max(np.abs(np.asarray(r["v"]) - ref))
        dd = np.max(np.abs(np.asarray(r["dataset_v"]) - ref_data))
        dy = np.max(np.abs(np.asarray(r["year_v"]) - ref_year))
        print(
            f"process {r['process']} of {r['processes']}: {r['devices']} global devices "
            f"({r['local_devices']} local), output fully addressable: {r['fully_addressable']}; "
            f"max |v - single-process v| = {dv:.1e} (power flow), {dd:.1e} (dataset), "
            f"{dy:.1e} (year)"
        )
    # Each process's devices held a part of the year's steps, the parts disjoint and
    # together the whole year: the time axis was split, not solved twice.
    held = [sorted(map(tuple, np.asarray(r["year_rows"]).tolist())) for r in results]
    steps = [set().union(*(range(a, b) for a, b in h)) for h in held]
    split = (
        all(0 < len(s) < ref_year.shape[0] for s in steps)
        and not (steps[0] & steps[1])
        and len(steps[0] | steps[1]) == ref_year.shape[0]
    )
    for r, h in zip(results, held):
        print(f"process {r['process']} held the year's steps {h}")
    print(f"the year split over the two processes: {split}")
    same = all(np.array_equal(r["year_v"], ref_year) for r in results)
    print(
        f"the {code} year ({ref_year.shape[0]} quarter-hours x {ref_year.shape[1]} buses) "
        f"through the closed loop: {float(results[0]['year_s']):.1f} s on two processes, "
        f"{year_s:.1f} s on one (with compilation); bit-identical: {same}"
    )


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5])
    else:
        main()
