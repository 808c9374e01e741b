"""One JAX CPU device per core, for the command line and the benchmarks.

JAX gives a CPU host one device. The library's batched entry points split their scenarios
over every local device ([`neogrid_jax.default_mesh`][]), so a host with one device per
core runs them on every core: the year of 1-MVLV-rural-all in the closed loop took 2.69x
less time on 2 cores this way (docs/results.md). The device count must be set before
JAX starts its CPU backend, which happens on the first array, not on `import jax`.

`import neogrid_jax` changes nothing: a library does not reconfigure its host's JAX. The
`neogrid` command and the scripts in `benchmarks/` call [`neogrid_jax.use_every_core`][]
first; a user's own script can do the same, as its first JAX call.
"""

from __future__ import annotations

import importlib.metadata
import os

import jax
from jax._src import xla_bridge  # whether the backends run: no public test in JAX

# The count a user sets: the config option, its environment variable, or XLA's flag.
_USER_ENV = "JAX_NUM_CPU_DEVICES"
_XLA_FLAG = "xla_force_host_platform_device_count"


def cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def _gpu_plugin() -> str | None:
    """The name of an installed JAX GPU plugin (CUDA or ROCm), if any."""
    for dist in importlib.metadata.distributions():
        name = (dist.metadata.get("Name") or "").lower()
        if name.startswith(("jax-cuda", "jax_cuda", "jax-rocm", "jax_rocm")):
            return name
    return None


def _backends_running() -> bool:
    running = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(running()) if running is not None else bool(getattr(xla_bridge, "_backends", {}))


def use_every_core() -> str:
    """Give JAX one CPU device per core, where that is safe and nobody chose otherwise.

    Nothing changes, and the returned line says why, when:

    - JAX's backends are already running (the count can no longer change);
    - the user set the count (`jax_num_cpu_devices`, `JAX_NUM_CPU_DEVICES`, or
        `--xla_force_host_platform_device_count` in `XLA_FLAGS`);
    - `JAX_PLATFORMS` leaves the CPU out, or a GPU plugin is installed and
        `JAX_PLATFORMS` does not ask for the CPU alone (the GPU does the work there);
    - the process has one core.

    Call it before the first JAX array; `import neogrid_jax` does not call it.

    **Returns:**

    One line for a log: the count set, or why it was left alone.
    """
    if _backends_running():
        return (
            f"JAX was already running with {jax.local_device_count()} local device(s): "
            "left as it is"
        )
    if int(jax.config.jax_num_cpu_devices) > 0 or os.environ.get(_USER_ENV):
        return "CPU devices: the count the user set"
    if _XLA_FLAG in os.environ.get("XLA_FLAGS", ""):
        return f"CPU devices: the count the user set in XLA_FLAGS ({_XLA_FLAG})"
    platforms = [p.strip() for p in os.environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if platforms and "cpu" not in platforms:
        return f"JAX_PLATFORMS={','.join(platforms)}: CPU devices left as they are"
    plugin = _gpu_plugin()
    if plugin is not None and platforms != ["cpu"]:
        return f"{plugin} is installed: CPU devices left as they are"
    n = cores()
    if n <= 1:
        return "one core: one CPU device"
    jax.config.update("jax_num_cpu_devices", n)
    return f"{n} CPU devices, one per core"
