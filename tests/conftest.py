import os
import shutil
import tempfile
import uuid
import warnings

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)
# The suite compiles about 3,000 distinct programs, most of them run once or a few times, so
# XLA's backend optimization (LLVM at -O2) costs more than it saves: the tests compile with
# JAX's `jax_disable_most_optimizations` (the HLO passes still run), in this process and in
# the subprocesses that inherit the environment. `JAX_DISABLE_MOST_OPTIMIZATIONS=0 pytest`
# runs the suite on the optimizing compiler that users get; both pass. The exceptions are
# tests marked `optimized` (and fixtures inside `helpers.optimized()`): a network trained
# for hundreds of steps runs about 3x faster optimized, which repays the longer compile
# (measured per test with both settings: IEEE 33's tree network, 600 steps, 9.5 s
# against 18.2 s).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


# One compilation cache for this session's workers (xdist gives them one run id; a run
# without xdist gets its own): the same computation compiled in several test modules and
# workers is compiled once. Fresh per session, so no run reuses another's executables.
def _cache_dir(run: str) -> str:
    return os.path.join(tempfile.gettempdir(), f"neogrid-jax-tests-{run}")


jax.config.update(
    "jax_compilation_cache_dir",
    _cache_dir(os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


# The longest tests (over 30 s on 2 cores) start first, so that `pytest -n 2` does not end
# with one worker running a long test while the other waits (they use no module-scoped
# fixtures, so moving them costs nothing). The rest keep their order.
LONG_TESTS = (
    "test_reproduce.py::test_reproduce_multiphase_on_the_circuits_own_year",
    "test_reproduce.py::test_reproduce_quick_end_to_end",
    "test_reproduce.py::test_reproduce_quick_simbench_lv",
    "test_reproduce.py::test_reproduce_quick_cigre_mv",
    "test_sharding.py::test_sharded_equals_unsharded_on_two_devices",
    "test_sharding.py::test_two_processes_with_jax_distributed",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_TESTS)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("/")[-1], len(rank)))


@pytest.fixture(autouse=True)
def _optimized_marker(request):
    """`@pytest.mark.optimized`: the test compiles with XLA's optimizations
    (`helpers.optimized`)."""
    if request.node.get_closest_marker("optimized") is None:
        yield
        return
    from helpers import optimized

    with optimized():
        yield


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "optimized: compile this test's programs with XLA's optimizations (a long training loop)",
    )
    # The controller names the run, so that it can remove the workers' cache at the end.
    if not hasattr(config, "workerinput") and getattr(config.option, "numprocesses", None):
        config.option.testrunuid = config.option.testrunuid or uuid.uuid4().hex


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):
        run = getattr(config.option, "testrunuid", None) or f"pid{os.getpid()}"
        shutil.rmtree(_cache_dir(run), ignore_errors=True)


warnings.filterwarnings("ignore", message=".*numba.*")


@pytest.fixture(scope="module")
def ieee13():
    """The packaged IEEE 13-node feeder (ports = nodes to ground)."""
    import neogrid_jax as ng

    return ng.ieee13()


@pytest.fixture(scope="module")
def ieee37():
    """The packaged IEEE 37-node feeder (a delta: line-to-line ports and DERs)."""
    import neogrid_jax as ng

    return ng.ieee37()
