"""Scenario-batch parallelism across devices on JAX's own machinery.

Every batched entry point ([`neogrid_jax.power_flow`][], [`neogrid_jax.make_dataset`][],
[`neogrid_jax.fit_mlp`][], [`neogrid_jax.train_vvc`][]) takes a `mesh`: a
`jax.sharding.Mesh` whose devices share the scenario batch (the batch axis is split over
all the mesh's axes, `NamedSharding(mesh, PartitionSpec(mesh.axis_names))`). The default
is [`neogrid_jax.default_mesh`][], every local device. Inside the jitted computation the
batch is padded to a multiple of the device count (with copies of its last scenario, so
padded scenarios are valid and converge), constrained to that sharding, and processed
per device by `jax.shard_map`; reductions (training losses) are `psum`s over the mesh.
A one-device mesh runs the plain single-device code.

Multi-host runs: call `jax.distributed.initialize()` in every process first, build one
global mesh, e.g. `jax.make_mesh((jax.device_count(),), ("batch",))`, and pass it as
`mesh=`; every process passes the same full scenario arrays (the generators are seeded,
so they are identical) and [`neogrid_jax.gather`][] brings results back to each host.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def default_mesh() -> Mesh:
    """A one-axis mesh (`"batch"`) over every local device.

    **Returns:**

    A `jax.sharding.Mesh`.
    """
    return Mesh(np.asarray(jax.local_devices()), (BATCH_AXIS,))


def resolve_mesh(mesh: Mesh | None) -> Mesh:
    """`mesh`, or [`neogrid_jax.default_mesh`][] if `None`; a clear error otherwise."""
    if mesh is None:
        return default_mesh()
    if not isinstance(mesh, Mesh):
        raise ValueError(f"`mesh` must be a jax.sharding.Mesh or None, got {type(mesh).__name__}.")
    return mesh


def batch_spec(mesh: Mesh) -> PartitionSpec:
    """The PartitionSpec splitting a leading batch axis over every axis of `mesh`."""
    return PartitionSpec(tuple(mesh.axis_names))


def batch_sharding(mesh: Mesh | None = None) -> NamedSharding:
    """The `NamedSharding` that splits a leading scenario axis across `mesh`.

    **Arguments:**

    - `mesh`: a `jax.sharding.Mesh` (default: [`neogrid_jax.default_mesh`][]).

    **Returns:**

    A `jax.sharding.NamedSharding`.
    """
    mesh = resolve_mesh(mesh)
    return NamedSharding(mesh, batch_spec(mesh))


def _is_explicit(mesh: Mesh) -> bool:
    return any(t == jax.sharding.AxisType.Explicit for t in getattr(mesh, "axis_types", ()))


def _constrain(x, mesh: Mesh):
    """Lay `x` out with its leading axis split across `mesh` (Auto or Explicit axes)."""
    sharding = NamedSharding(mesh, batch_spec(mesh))
    if _is_explicit(mesh):
        return jax.sharding.reshard(x, sharding)
    return jax.lax.with_sharding_constraint(x, sharding)


def _unpad(x, n: int, mesh: Mesh):
    """The first `n` rows of a padded batch (replicated first if the mesh is Explicit)."""
    if x.shape[0] == n:
        return x
    if _is_explicit(mesh):
        x = jax.sharding.reshard(x, NamedSharding(mesh, PartitionSpec()))
    return x[:n]


def _pad(x, size):
    n = x.shape[0]
    if n == size:
        return x
    return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (size - n,) + x.shape[1:])])


def _split(batched, mesh: Mesh):
    """Pad each batch to a multiple of the device count and split it across `mesh`."""
    size = -(-batched[0].shape[0] // mesh.size) * mesh.size
    return size, tuple(_constrain(_pad(x, size), mesh) for x in batched)


def _with_shared(fn: Callable, shared):
    """`(fn, shared)` as a function of `(shared, *batched)` and its `shared` (`None`: an
    empty pytree, which `fn` does not see)."""
    if shared is None:
        return (lambda _, *xs: fn(*xs)), ()
    return fn, shared


def sharded_map(fn: Callable, mesh: Mesh, *batched, shared=None):
    """Apply `fn` (batch in, batch out) with its leading axis split across `mesh`.

    Traced inside jit. `fn` receives each device's shard of `batched` and returns arrays
    (or pytrees of arrays) with the same leading axis. With `shared` (a pytree of arrays,
    e.g. a model's), `fn(shared, *shard)`: `shared` enters replicated, as an input of the
    `shard_map`. Arrays closed over instead keep the outer mesh's sharding (a model
    trained on the mesh), which operations inside the `shard_map` refuse.
    """
    fn, shared = _with_shared(fn, shared)
    n = batched[0].shape[0]
    if mesh.size == 1:
        return fn(shared, *batched)
    _, args = _split(batched, mesh)
    spec = batch_spec(mesh)
    out = jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(PartitionSpec(),) + (spec,) * len(args),
        out_specs=spec,
        check_vma=False,
    )(shared, *args)
    return jax.tree.map(lambda a: _unpad(a, n, mesh), out)


# Bus-scenarios per chunk of a batched solve on one host: past this a chunk's iterates (and
# Anderson's history) fall out of the CPU caches and every sweep runs at memory speed (see
# the closed-loop chunk sizes in docs/results.md). A host's CPU devices share it.
CHUNK_BUS_SCENARIOS = 65_536


def _host_cpu_devices(mesh: Mesh) -> int:
    """How many of `mesh`'s devices are CPUs of this process (at least 1)."""
    me = jax.process_index()
    return max(1, sum(d.platform == "cpu" and d.process_index == me for d in mesh.devices.flat))


def default_chunk(chunk_size: int | None, n_bus: int, cap: int, mesh: Mesh | None = None) -> int:
    """`chunk_size`, or (`None`) the scenarios per device in a chunk: the largest power of
    two of at most `cap` such that this host's chunks together hold at most
    `CHUNK_BUS_SCENARIOS` bus-scenarios and at least 4 scenarios. With `k` CPU devices of
    this process in `mesh` (default: [`neogrid_jax.default_mesh`][]; one device per core
    with `jax_num_cpu_devices`), each device's chunk gets a `k`-th of that budget: the
    cores share the host's caches."""
    if chunk_size is not None:
        if int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size}.")
        return int(chunk_size)
    k = _host_cpu_devices(resolve_mesh(mesh))
    fit = max(CHUNK_BUS_SCENARIOS // (k * max(n_bus, 1)), 1)
    return int(max(-(-4 // k), min(cap, 2 ** int(np.log2(fit)))))


def map_chunks(fn: Callable, chunk: int, *batched):
    """`fn` (a chunk of rows in, rows out) over the leading axis, `chunk` rows at a time
    (the last chunk shorter), in one `lax.map`: `lax.map(..., batch_size=chunk)` for a
    function that is batched already."""
    n = batched[0].shape[0]
    full, rest = divmod(n, chunk)
    outs = []
    if full:
        head = tuple(x[: full * chunk].reshape((full, chunk) + x.shape[1:]) for x in batched)
        out = jax.lax.map(lambda args: fn(*args), head)
        outs.append(jax.tree.map(lambda a: a.reshape((full * chunk,) + a.shape[2:]), out))
    if rest:
        outs.append(fn(*(x[full * chunk :] for x in batched)))
    return outs[0] if len(outs) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *outs)


def chunked(
    fn: Callable, mesh: Mesh | None, chunk_size: int, *batched, rows: bool = False, shared=None
):
    """Map `fn` over the leading axis in chunks of `chunk_size`, split across `mesh`.

    Each chunk is one vectorised solve that stops when its own scenarios are done: `fn`
    maps one scenario (and is vectorised over the chunk), or with `rows=True` a whole
    chunk of them at once. With `shared`, `fn(shared, ...)` (see [`sharded_map`][]).
    """
    mesh = resolve_mesh(mesh)
    chunk = max(1, min(chunk_size, -(-batched[0].shape[0] // mesh.size)))
    fn, shared = _with_shared(fn, shared)

    def local(sh, *xs):
        if rows:
            return map_chunks(functools.partial(fn, sh), chunk, *xs)
        return jax.lax.map(lambda args: fn(sh, *args), xs, batch_size=chunk)

    return sharded_map(local, mesh, *batched, shared=shared)


def _concrete_rows(x) -> bool:
    """`x` is a concrete `(B, ...)` array of this process (numpy, or a fully addressable
    `jax.Array`), not a tracer."""
    if isinstance(x, np.ndarray):
        return x.ndim >= 2
    return (
        isinstance(x, jax.Array)
        and not isinstance(x, jax.core.Tracer)
        and x.ndim >= 2
        and x.is_fully_addressable
    )


@functools.lru_cache(maxsize=8)
def _device_ops(mesh: Mesh):
    """Jitted per-device operations on a `(k * m, ...)` batch split over `mesh`'s `k`
    devices: `put(buf, block, i)` writes each device's share of a block (`r` rows) at
    its own rows `i * r` (in place: `buf` is donated), and `head(buf, m0)` keeps each
    device's first `m0` rows."""
    spec = batch_spec(mesh)

    def put(buf, block, i):
        return jax.lax.dynamic_update_slice_in_dim(buf, block, i * block.shape[0], 0)

    def head(buf, m0: int):
        return jax.shard_map(
            lambda b: b[:m0], mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False
        )(buf)

    put = jax.shard_map(
        put, mesh=mesh, in_specs=(spec, spec, PartitionSpec()), out_specs=spec, check_vma=False
    )
    return jax.jit(put, donate_argnums=0), jax.jit(head, static_argnums=1)


def _block_index(n: int, k: int, m0: int, rows: int, i: int) -> np.ndarray:
    """The rows of a `(n, ...)` batch in block `i` of `top_level_blocks`: `rows` from
    each of the `k` devices' shares of `m0` rows, as inside the jitted functions (the
    batch padded to `k * m0` rows with copies of its last row), past the end of a share
    copies of the share's last row."""
    j = np.minimum(i * rows + np.arange(rows), m0 - 1)
    return np.minimum(np.arange(k)[:, None] * m0 + j, n - 1).reshape(-1)


def feeder_rows(cap: int) -> Callable[[dict], int | None]:
    """`rows_per_device` for [`top_level_blocks`][] of an entry point with arguments
    `feeder`, `p`, `chunk_size` and `mesh`: [`default_chunk`][] with `cap`, or `None` if
    `p` does not fit the feeder (the entry point raises its own error)."""

    def rows(arguments) -> int | None:
        n = getattr(arguments["feeder"], "n_bus", None)
        if not isinstance(n, int) or arguments["p"].shape[-1] != n:
            return None
        return default_chunk(arguments["chunk_size"], n, cap, arguments["mesh"])

    return rows


# Chunks per device in one block of `top_level_blocks`: each call of a jitted entry point
# pays its own set-up (on 1-MVLV-rural, two devices: 18.0 ms for a call of one 4-scenario
# chunk per device, 6.1 ms a chunk in a call of 16), which a block of this many chunks
# spreads; the last block's padding costs at most this many chunks.
BLOCK_CHUNKS = 16


def _pow2(n: int) -> int:
    """The least power of two `>= n` (`n >= 1`)."""
    return 1 << (n - 1).bit_length()


def top_level_blocks(batched: tuple[str, ...], rows_per_device: Callable[[dict], int | None]):
    """Decorate a jitted batched entry point so that a call from the top level compiles
    once per block shape, not once per batch size.

    A jitted function of a `(B, N)` batch is one program per `B`: its chunks' loop count
    is part of it, and on a grid of thousands of buses each new `B` costs tens of seconds
    of compilation. Called from the top level with concrete arrays (every argument named
    in `batched` that is not `None` a `(B, ...)` array of this process), the decorated
    function solves the batch in blocks of `BLOCK_CHUNKS` chunks per device of the mesh,
    each block one call of the jitted function with its `chunk_size` set to the chunk,
    the last one padded with copies of its last scenario. The chunk is
    `rows_per_device(arguments)` (the bound arguments, defaults applied); a batch of at
    most one chunk per device is one block of the least power of two rows that holds
    it. Every output leaf must carry the batch as its leading axis.
    Traced calls (inside `jit`, `grad`, `vmap`), one-scenario calls, arrays spread over
    other processes, meshes with Explicit axes, and `rows_per_device` returning `None`
    (arguments it cannot read: the jitted function raises its own error) go straight to
    the jitted function.
    """

    def decorate(jitted: Callable) -> Callable:
        sig = inspect.signature(jitted)

        @functools.wraps(jitted)
        def wrapper(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            arguments = bound.arguments
            xs = {k: arguments[k] for k in batched if arguments[k] is not None}
            mesh = arguments.get("mesh")
            if (
                not xs
                or not all(_concrete_rows(x) for x in xs.values())
                or len({x.shape[0] for x in xs.values()}) != 1
                or (mesh is not None and (not isinstance(mesh, Mesh) or _is_explicit(mesh)))
            ):
                return jitted(*args, **kwargs)
            mesh = resolve_mesh(mesh)
            chunk = rows_per_device(arguments)
            n = next(iter(xs.values())).shape[0]
            if chunk is None or n == 0:
                return jitted(*args, **kwargs)
            k = mesh.size
            m0 = -(-n // k)  # rows per device, as inside the jitted function
            # One block of a power of two rows per device for a batch of at most one
            # chunk, else blocks of `BLOCK_CHUNKS` whole chunks.
            arguments["chunk_size"] = chunk = min(chunk, _pow2(m0))
            rows = chunk if m0 <= chunk else chunk * BLOCK_CHUNKS  # per device and block
            count = -(-m0 // rows)
            xs = {name: np.asarray(x) for name, x in xs.items()}
            put, head = _device_ops(mesh)
            sharding = batch_sharding(mesh)
            bufs = treedef = None
            for i in range(count):  # block i: rows i * rows.. of every device's share
                index = _block_index(n, k, m0, rows, i)
                arguments.update({name: x[index] for name, x in xs.items()})
                leaves, treedef = jax.tree.flatten(jitted(*bound.args, **bound.kwargs))
                if bufs is None:
                    if not all(leaf.shape[:1] == (k * rows,) for leaf in leaves):
                        raise AssertionError("every output needs the batch as its leading axis")
                    bufs = [
                        jnp.zeros((k * count * rows,) + leaf.shape[1:], leaf.dtype, device=sharding)
                        for leaf in leaves
                    ]
                # (a model that carries another placement may take the output there)
                bufs = [
                    put(b, jax.device_put(leaf, sharding), jnp.asarray(i))
                    for b, leaf in zip(bufs, leaves)
                ]
            out = [head(b, m0) if count * rows != m0 else b for b in bufs]
            return jax.tree.unflatten(treedef, [_unpad(b, n, mesh) for b in out])

        return wrapper

    return decorate


def sharded_mean(fn: Callable, mesh: Mesh, params, *batched):
    """The mean of every entry of `fn(params, *batch) -> per-example values (B, ...)`.

    With a multi-device `mesh` the batch is split across it (padded examples are masked
    out) and the per-device sums are `psum`-reduced; `params` are replicated, so gradients
    with respect to them are summed over the devices by the transpose of the replication.
    On one device this is exactly `jnp.mean(fn(params, *batched))`.
    """
    n = batched[0].shape[0]
    if mesh.size == 1:
        return jnp.mean(fn(params, *batched))
    size, args = _split(batched, mesh)
    mask = _constrain(jnp.arange(size) < n, mesh)
    spec = batch_spec(mesh)
    axes = tuple(mesh.axis_names)

    def local(params, mask, *xs):
        vals = fn(params, *xs)
        keep = mask.reshape(mask.shape + (1,) * (vals.ndim - 1))
        total = jax.lax.psum(jnp.sum(jnp.where(keep, vals, 0.0)), axes)
        return total / (n * int(np.prod(vals.shape[1:])))

    return jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(PartitionSpec(), spec) + (spec,) * len(args),
        out_specs=PartitionSpec(),
        check_vma=False,
    )(params, mask, *args)


def shard_batch(x, mesh: Mesh | None = None):
    """Place an array with its leading (scenario) axis split across `mesh`.

    The leading axis must be divisible by the number of devices of `mesh`.

    **Arguments:**

    - `x`: an array of shape `(B, ...)`.
    - `mesh`: a `jax.sharding.Mesh` (default: [`neogrid_jax.default_mesh`][]).

    **Returns:**

    A `jax.Array` with sharding [`neogrid_jax.batch_sharding`][]`(mesh)`.
    """
    mesh = resolve_mesh(mesh)
    if not hasattr(x, "shape"):
        x = np.asarray(x)
    if x.ndim == 0 or x.shape[0] % mesh.size:
        raise ValueError(
            f"`x` needs a leading axis divisible by the mesh's {mesh.size} devices; "
            f"got shape {x.shape}."
        )
    return jax.device_put(x, batch_sharding(mesh))


def gather(x):
    """Bring a (possibly multi-host) array back to this host as numpy.

    Arrays spread over devices of other processes are all-gathered
    (`jax.experimental.multihost_utils.process_allgather`); others are copied.
    """
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)
