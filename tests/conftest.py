import os
import warnings

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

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
