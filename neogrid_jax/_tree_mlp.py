"""The topology-aware ReLU surrogate: a linear map plus a block-sparse ReLU correction.

    v = L(p, q) + s * T E(z),   z = the branch flows (P_j, Q_j), scaled

- `L` is a linear model fitted to the data (least squares): the network contains it
  exactly, and starts as it (the correction's output weights start at zero).
- The features are the branch flows: for every bus `j`, the net load of its subtree
  `P_j = sum_{i below j} p_i` (and `Q_j`), which on a radial feeder are what the
  nonlinear part of the voltage drop across branch `j` depends on (LinDistFlow's loss
  term `r (P^2 + Q^2) / v^2`).
- The buses are split into blocks of connected parts of the tree ([`tree_partition`][]).
  Block `k` has its own hidden units, which see only the flows of the block's buses and
  write one correction `e_j` per bus of the block: the error of the linear model's drop
  across branch `j`.
- `T` sums the corrections along each bus's path from the source, as the drops add up:
  a correction at branch `j` moves every bus below `j`, its own block's and every block
  downstream ("whatever the physics couples").

Parameters grow like `N * hidden` (each bus has `2 * hidden` input weights and `hidden`
output weights), against `2 N * hidden` and `N * hidden` for every unit of the dense
network: `O(N)` per unit of width instead of `O(N^2)` for a width that grows with the grid.
The subtree sums and path sums are each one cumulative sum over the buses in depth-first
preorder (a subtree is one contiguous range there), no loop over the tree's levels.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ._checks import check_pq
from ._data import Dataset
from ._grids.base import AbstractFeeder
from ._grids.multiphase import MultiphaseFeeder
from ._grids.radial import Feeder
from ._progress import progress_bar
from ._sharding import resolve_mesh, sharded_mean
from ._surrogates import LeastSquares, _training_arrays, der_response, fit_least_squares

# ---- the tree --------------------------------------------------------------------------------


@functools.singledispatch
def feeder_tree(feeder) -> np.ndarray:
    """The tree over a feeder's per-bus vectors the topology-aware surrogate follows: each
    entry's parent (an index into the per-bus vectors, `-1` for an entry fed by the source).

    **Arguments:**

    - `feeder`: a radial or multiphase feeder.

    **Returns:**

    An integer array `(N,)`. Radial feeders: the buses' parents. Multiphase feeders: each
    port's parent is the port of the same phases on the parent bus (the bus tree the
    power flow eliminates), or that bus's first port if it has none of those phases, or
    the nearest such port further up.
    """
    raise ValueError(
        f"The topology-aware surrogate needs a radial or multiphase feeder; got "
        f"{type(feeder).__name__}."
    )


@feeder_tree.register
def _(feeder: Feeder) -> np.ndarray:
    return np.asarray(feeder.parent_static, dtype=np.int64)


def _port_buses(feeder: MultiphaseFeeder) -> tuple[np.ndarray, np.ndarray]:
    """Each port's bus (of the bus tree the power flow eliminates) and each bus's parent."""
    if feeder.bus_tree is None:
        raise ValueError(
            f"The multiphase feeder {feeder.name!r} has no bus tree (its buses do not form a "
            "tree); the topology-aware surrogate needs one."
        )
    slot, block_parent, _ = feeder.bus_tree
    node_block = {}
    for b, nodes in enumerate(slot):
        for node in nodes:
            if node >= 0:
                node_block[int(node)] = b
    port_bus = np.array([node_block[int(a)] for a in np.asarray(feeder.port_a)], dtype=np.int64)
    return port_bus, np.asarray(block_parent, dtype=np.int64)


@feeder_tree.register
def _(feeder: MultiphaseFeeder) -> np.ndarray:
    port_bus, block_parent = _port_buses(feeder)
    names = feeder.port_names
    phases = [".".join(name.split("#")[0].split(".")[1:]) for name in names]
    ports_of: dict[int, list[int]] = {}
    for k, b in enumerate(port_bus):
        ports_of.setdefault(int(b), []).append(k)
    parent = np.full(port_bus.size, -1, dtype=np.int64)
    for k, b0 in enumerate(port_bus):
        b = block_parent[b0]
        while b >= 0 and b not in ports_of:
            b = block_parent[b]
        if b < 0:
            continue
        same = [j for j in ports_of[b] if phases[j] == phases[k]]
        parent[k] = same[0] if same else ports_of[b][0]
    return parent


def _preorder(parent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(order, size)`: the entries in depth-first preorder (roots in index order) and each
    entry's subtree size; entry `order[i]`'s subtree is `order[i : i + size[order[i]]]`."""
    n = parent.size
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for j, p in enumerate(parent.tolist()):
        (roots if p < 0 else children[p]).append(j)
    order, stack = [], list(reversed(roots))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    order = np.asarray(order, dtype=np.int64)
    size = np.ones(n, dtype=np.int64)
    for j in order[::-1]:
        if parent[j] >= 0:
            size[parent[j]] += size[j]
    return order, size


def _check_parent(parent, n: int | None = None) -> np.ndarray:
    parent = np.asarray(parent)
    if parent.ndim != 1 or (n is not None and parent.size != n):
        raise ValueError(f"`parent` must be one index per bus, got shape {parent.shape}.")
    if not np.issubdtype(parent.dtype, np.integer):
        raise ValueError(f"`parent` must hold integers, got {parent.dtype}.")
    parent = parent.astype(np.int64)
    if np.any(parent >= parent.size) or np.any(parent < -1):
        raise ValueError("`parent` holds an index outside the buses.")
    order, _ = _preorder(parent)
    if order.size != parent.size:
        raise ValueError("`parent` does not form a tree (it has a loop).")
    return parent


def tree_partition(parent, block_size: int = 32, *, weights=None) -> tuple[np.ndarray, ...]:
    """Split a tree's buses into blocks of at most `block_size` buses, each a connected
    part of the tree or a few sibling subtrees.

    The rule, from the leaves up: each bus collects itself and the open parts of its
    children's subtrees, the smallest first, while they fit in `block_size`; the parts that
    do not fit are closed as blocks, packed together where several fit in one. What is
    left open at the source's children is closed there, packed the same way. So every
    block is the lower part of a subtree (or of a few sibling subtrees), cut where a block
    boundary lies, and every bus belongs to one block. An LV grid behind its transformer
    smaller than `block_size` lies in one block; a larger one is split along its feeders.

    **Arguments:**

    - `parent`: each bus's parent (`-1` at the source), for example [`feeder_tree`][]`(feeder)`.
    - `block_size`: the largest block (buses, or total weight); at least 1.
    - `weights`: optional non-negative integer sizes of the buses (default 1 each): a block
        holds at most `block_size` of weight (a bus heavier than that is a block alone).
        [`feeder_partition`][] partitions a multiphase feeder's buses weighted by their
        ports.

    **Returns:**

    The blocks, each a sorted integer array of bus indices; together they hold every bus
    exactly once.
    """
    if int(block_size) != block_size or block_size < 1:
        raise ValueError(f"`block_size` must be a positive integer, got {block_size!r}.")
    block_size = int(block_size)
    parent = _check_parent(parent)
    order, _ = _preorder(parent)
    n = parent.size
    if weights is None:
        weight = np.ones(n, dtype=np.int64)
    else:
        weight = np.asarray(weights)
        if (
            weight.shape != (n,)
            or not np.issubdtype(weight.dtype, np.integer)
            or np.any(weight < 0)
        ):
            raise ValueError(f"`weights` must be {n} non-negative integers, one per bus.")
        weight = weight.astype(np.int64)
    # An open part is (its weight, its buses).
    open_part: list[tuple[int, list[int]]] = [(0, []) for _ in range(n)]
    children: list[list[int]] = [[] for _ in range(n)]
    for j in order:
        if parent[j] >= 0:
            children[parent[j]].append(int(j))
    blocks: list[list[int]] = []

    def close(parts: list[tuple[int, list[int]]]) -> None:
        # first-fit packing of parts (each of at most block_size) into blocks
        bins: list[list] = []
        for w, part in sorted(parts, key=lambda wp: wp[0], reverse=True):
            for b in bins:
                if b[0] + w <= block_size:
                    b[0] += w
                    b[1].extend(part)
                    break
            else:
                bins.append([w, list(part)])
        blocks.extend(b[1] for b in bins)

    at_roots = []
    for j in order[::-1]:
        mine, spill = (int(weight[j]), [int(j)]), []
        for part in sorted((open_part[c] for c in children[j]), key=lambda wp: wp[0]):
            if mine[0] + part[0] <= block_size:
                mine = (mine[0] + part[0], mine[1] + part[1])
            else:
                spill.append(part)
        close(spill)
        for c in children[j]:
            open_part[c] = (0, [])
        open_part[j] = mine
        if parent[j] < 0:  # the source's children: packed together where they fit
            at_roots.append(mine)
            open_part[j] = (0, [])
    close(at_roots)
    return tuple(np.sort(np.asarray(b, dtype=np.int64)) for b in blocks)


@functools.singledispatch
def feeder_partition(feeder, block_size: int = 32) -> tuple[np.ndarray, ...]:
    """The topology-aware surrogate's default blocks on a feeder's per-bus vectors.

    - Radial feeders: [`tree_partition`][] of [`feeder_tree`][].
    - Multiphase feeders: whole buses, never a bus's phases apart (their lines couple
        them): [`tree_partition`][] of the bus tree, each bus weighted by its ports, so
        that a block holds at most `block_size` ports.

    **Returns:**

    The blocks, each a sorted array of indices into the per-bus vectors (ports).
    """
    raise ValueError(
        f"The topology-aware surrogate needs a radial or multiphase feeder; got "
        f"{type(feeder).__name__}."
    )


@feeder_partition.register
def _(feeder: Feeder, block_size: int = 32) -> tuple[np.ndarray, ...]:
    return tree_partition(feeder_tree(feeder), block_size)


@feeder_partition.register
def _(feeder: MultiphaseFeeder, block_size: int = 32) -> tuple[np.ndarray, ...]:
    port_bus, bus_parent = _port_buses(feeder)
    weights = np.bincount(port_bus, minlength=bus_parent.size)
    blocks = tree_partition(bus_parent, block_size, weights=weights)
    parts = (np.nonzero(np.isin(port_bus, b))[0] for b in blocks)
    return tuple(p.astype(np.int64) for p in parts if p.size)


def check_partition(blocks, n: int) -> tuple[np.ndarray, ...]:
    """`blocks` (sequences of bus indices) checked to hold each of `n` buses exactly once."""
    try:
        blocks = tuple(np.asarray(b).reshape(-1) for b in blocks)
    except TypeError:
        raise ValueError("`partition` must be a sequence of arrays of bus indices.") from None
    if not blocks or any(b.size == 0 for b in blocks):
        raise ValueError("`partition` must hold at least one block and no empty block.")
    if any(not np.issubdtype(b.dtype, np.integer) for b in blocks):
        raise ValueError("`partition` must hold integer bus indices.")
    flat = np.concatenate(blocks).astype(np.int64)
    if np.any(flat < 0) or np.any(flat >= n):
        raise ValueError(f"`partition` holds indices outside the {n} buses.")
    counts = np.bincount(flat, minlength=n)
    if np.any(counts > 1):
        raise ValueError(f"`partition` repeats buses {np.nonzero(counts > 1)[0][:10].tolist()}.")
    if np.any(counts == 0):
        raise ValueError(f"`partition` misses buses {np.nonzero(counts == 0)[0][:10].tolist()}.")
    return tuple(np.sort(b.astype(np.int64)) for b in blocks)


# ---- linear maps on the tree, as gathers and cumulative sums ---------------------------------
#
# Each map below is linear, and each one's transpose is another of them: subtree sums and
# path sums are each other's transposes, and so are the gathers into and out of the block
# layout. Written with `jax.custom_vjp`, their gradients are those gathers too: JAX's own
# transpose of a gather is a scatter-add, which XLA on CPU runs an update at a time (it made
# training on IEEE 123 several times slower).


class TreeIndex(eqx.Module):
    """The index arrays of a tree and its blocks (see [`TreeMLP`][]).

    - `order`: the buses in depth-first preorder; `start`, `stop`: bus `j`'s subtree is
        `order[start[j]:stop[j]]`.
    - `tour`, `sign`, `entry`: the Euler tour (each bus entered with `+1` and left with
        `-1`; `entry[j]` its entering position).
    - `members`: `(blocks, width)` each block's buses, padded with `N`; `slot`: each bus's
        position in the flattened `members`.
    """

    order: Int[Array, " n"]
    start: Int[Array, " n"]
    stop: Int[Array, " n"]
    tour: Int[Array, " two_n"]
    sign: Float[Array, " two_n"]
    entry: Int[Array, " n"]
    members: Int[Array, "blocks width"]
    slot: Int[Array, " n"]

    @classmethod
    def build(cls, parent: np.ndarray, blocks: Sequence[np.ndarray]) -> TreeIndex:
        """The index of a tree (`parent`, `-1` for roots) partitioned into `blocks`."""
        n = parent.size
        order, size = _preorder(parent)
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
        # Euler tour: walk the preorder, leaving every subtree that ends before the next bus.
        tour, sign, entry, stack = [], [], np.empty(n, dtype=np.int64), []
        for j in order:
            while stack and pos[j] >= pos[stack[-1]] + size[stack[-1]]:
                tour.append(stack.pop())
                sign.append(-1.0)
            entry[j] = len(tour)
            tour.append(int(j))
            sign.append(1.0)
            stack.append(int(j))
        while stack:
            tour.append(stack.pop())
            sign.append(-1.0)
        width = max(b.size for b in blocks)
        members = np.full((len(blocks), width), n, dtype=np.int64)
        slot = np.empty(n, dtype=np.int64)
        for k, b in enumerate(blocks):
            members[k, : b.size] = b
            slot[b] = k * width + np.arange(b.size)
        return cls(
            *(
                jnp.asarray(a)
                for a in (
                    order,
                    pos,
                    pos + size,
                    np.asarray(tour),
                    np.asarray(sign),
                    entry,
                    members,
                    slot,
                )
            )
        )

    @property
    def n(self) -> int:
        """Number of buses of the tree."""
        return int(self.order.shape[0])


def _subtree_impl(x, t: TreeIndex):
    c = jnp.cumsum(x[..., t.order], axis=-1)
    c = jnp.concatenate([jnp.zeros_like(c[..., :1]), c], axis=-1)
    return c[..., t.stop] - c[..., t.start]


def _path_impl(e, t: TreeIndex):
    seq = e[..., t.tour] * t.sign.astype(e.dtype)
    return jnp.cumsum(seq, axis=-1)[..., t.entry]


def _to_blocks_impl(x, t: TreeIndex):
    xp = jnp.concatenate([x, jnp.zeros_like(x[..., :1])], axis=-1)
    return xp[..., t.members]


def _from_blocks_impl(e, t: TreeIndex):
    return e.reshape(*e.shape[:-2], -1)[..., t.slot]


def _linear_pair(fwd_impl, bwd_impl):
    @jax.custom_vjp
    def f(x, t):
        return fwd_impl(x, t)

    def f_fwd(x, t):
        return fwd_impl(x, t), t

    def f_bwd(t, g):
        return bwd_impl(g, t), None

    f.defvjp(f_fwd, f_bwd)
    return f


def _blocks_transpose(g, t):  # the cotangent of `_from_blocks`: padding slots get zero
    return _to_blocks_impl(g, t)


def _from_blocks_transpose(g, t):  # the cotangent of `_to_blocks`: padding dropped
    return _from_blocks_impl(g, t)


subtree_sum = _linear_pair(_subtree_impl, _path_impl)
subtree_sum.__doc__ = "Each bus's subtree sum of `x` (last axis): `T^T x`."
path_sum = _linear_pair(_path_impl, _subtree_impl)
path_sum.__doc__ = "Each bus's sum of `e` over its path from the source (last axis): `T e`."
to_blocks = _linear_pair(_to_blocks_impl, _from_blocks_transpose)
from_blocks = _linear_pair(_from_blocks_impl, _blocks_transpose)


# ---- the model -------------------------------------------------------------------------------


class TreeMLP(eqx.Module):
    """The topology-aware ReLU surrogate `v = L(p, q) + s T E(z)` (see the module's
    docstring, and `docs/concepts.md`).

    **Fields:**

    - `linear`: the linear part `L`, a [`neogrid_jax.LeastSquares`][] model.
    - `tree`: the tree and its blocks' index arrays ([`TreeIndex`][]).
    - `f_min`, `f_max`: the flows' range on the training data (scaling to [0, 1]).
    - `w1`, `b1`: `(blocks, hidden, 2 width)` and `(blocks, hidden)`: each block's units
        on its buses' scaled flows `[P; Q]` (weights on padding are zero).
    - `w2`: `(blocks, width, hidden)`: each bus's branch correction from its block's units.
    - `scale`: `s`, the correction's unit (p.u.): the RMS of the linear part's residual on
        the training data.
    - `feeder_hash`: the feeder it was made for.
    """

    linear: LeastSquares
    tree: TreeIndex
    f_min: Float[Array, " two_n"]
    f_max: Float[Array, " two_n"]
    w1: Float[Array, "blocks hidden two_width"]
    b1: Float[Array, "blocks hidden"]
    w2: Float[Array, "blocks width hidden"]
    scale: Float[Array, ""]
    feeder_hash: str = eqx.field(static=True, default="")

    @property
    def n_bus(self) -> int:
        """Number of buses N."""
        return self.tree.n

    @property
    def n_blocks(self) -> int:
        """Number of blocks of the partition."""
        return int(self.tree.members.shape[0])

    @property
    def hidden(self) -> int:
        """Hidden units per block."""
        return int(self.w1.shape[1])

    @property
    def n_units(self) -> int:
        """Hidden units in all."""
        return self.n_blocks * self.hidden

    def partition(self) -> tuple[np.ndarray, ...]:
        """The blocks' buses."""
        m = np.asarray(self.tree.members)
        return tuple(row[row < self.n_bus] for row in m)

    def n_parameters(self) -> dict[str, int]:
        """The trained parameters, padding excluded: `correction` (the ReLU blocks) and
        `linear` (the linear part's)."""
        width = np.array([b.size for b in self.partition()])
        h = self.hidden
        correction = int(np.sum(width * 3 * h) + self.n_blocks * h)
        return dict(correction=correction, linear=int(self.linear.W.size + self.linear.b.size))

    # -- the pieces (on the last axis, any leading batch axes) --

    def flows(self, x: Float[Array, "*batch two_n"]) -> Float[Array, "*batch two_n"]:
        """The branch flows `[P; Q]`: each bus's subtree sums of `p` and of `q`."""
        n = self.n_bus
        f = subtree_sum(x.reshape(*x.shape[:-1], 2, n), self.tree)
        return f.reshape(*x.shape[:-1], 2 * n)

    def scaled_flows(self, x: Float[Array, "*batch two_n"]) -> Float[Array, "*batch two_n"]:
        """The branch flows of the scaled injections `x`, scaled to [0, 1] by their training range."""
        return (self.flows(x) - self.f_min) / (self.f_max - self.f_min)

    def pre_activations(self, z: Float[Array, "*batch two_n"]) -> Float[Array, "*batch k h"]:
        """Each block's units' pre-activations from the scaled flows `z`."""
        n = self.n_bus
        zb = to_blocks(z.reshape(*z.shape[:-1], 2, n), self.tree)  # (..., 2, blocks, width)
        zb = jnp.concatenate([zb[..., 0, :, :], zb[..., 1, :, :]], axis=-1)
        return jnp.einsum("...ki,khi->...kh", zb, self.w1) + self.b1

    def corrections(self, h: Float[Array, "*batch k h"]) -> Float[Array, "*batch n"]:
        """The voltage corrections (p.u.) from the units' activations `h`: each bus's branch
        correction, summed along every bus's path from the source, times `scale`."""
        e = jnp.einsum("...kh,kwh->...kw", h, self.w2)
        return self.scale * path_sum(from_blocks(e, self.tree), self.tree)

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        p, q = check_pq(p, q, self.n_bus, leading=True)
        x = jnp.concatenate([p, q], axis=-1)
        h = jax.nn.relu(self.pre_activations(self.scaled_flows(x)))
        return self.linear(p, q) + self.corrections(h)


@der_response.register
def _(model: TreeMLP, der):
    # The linear part keeps its own d x d step; the correction is O(N hidden) per step.
    lin_prepare, lin_step = der_response(model.linear, der)
    n = model.n_bus

    def prepare(p, q):
        x = jnp.concatenate([p, q])
        return lin_prepare(p, q), model.flows(x)

    def step(state, dq):
        lin, f0 = state
        dx = jnp.zeros(2 * n, dq.dtype).at[n + der].add(dq)
        z = (f0 + model.flows(dx) - model.f_min) / (model.f_max - model.f_min)
        h = jax.nn.relu(model.pre_activations(z))
        return lin_step(lin, dq) + model.corrections(h)[der]

    return prepare, step


# ---- training --------------------------------------------------------------------------------


def _optimiser(*, learning_rate: float, steps: int, alpha: float):
    return optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha))


@eqx.filter_jit
def _chunk(model, tr, state, keys, fz, r, *, batch_size, mesh, learning_rate, steps, alpha):
    opt = _optimiser(learning_rate=learning_rate, steps=steps, alpha=alpha)
    n = fz.shape[0]

    def squared_errors(tr, zb, rb):
        m = eqx.tree_at(lambda mm: (mm.w1, mm.b1, mm.w2), model, tr)
        return (m.corrections(jax.nn.relu(m.pre_activations(zb))) / m.scale - rb) ** 2

    def loss_fn(tr, zb, rb):
        return sharded_mean(squared_errors, mesh, tr, zb, rb)

    def step(carry, k):
        tr, state = carry
        idx = jax.random.randint(k, (batch_size,), 0, n)
        loss, g = jax.value_and_grad(loss_fn)(tr, fz[idx], r[idx])
        updates, state = opt.update(g, state, tr)
        return (optax.apply_updates(tr, updates), state), loss

    (tr, state), losses = jax.lax.scan(step, (tr, state), keys)
    return tr, state, jnp.mean(losses)


@eqx.filter_jit
def _residual_sse(model, fz, r):
    h = jax.nn.relu(model.pre_activations(fz))
    return jnp.sum((model.corrections(h) / model.scale - r) ** 2)


def _batched_sse(model, fz, r, rows: int = 4096) -> float:
    return float(
        sum(
            _residual_sse(model, fz[i : i + rows], r[i : i + rows])
            for i in range(0, fz.shape[0], rows)
        )
    )


class _Prepared(NamedTuple):
    model: TreeMLP  # the tree, the flows' scaling, the linear part and `scale` set
    flows: Array  # the training data's scaled flows `z`, `(rows, 2 N)`
    resid: Array  # the linear part's residual in units of `scale`, `(rows, N)`
    blocks: tuple[np.ndarray, ...]
    parent: np.ndarray


def _prepare(train, feeder, linear, hidden: int, make_blocks, fit_linear) -> _Prepared:
    """The checks and the data both fits share. `make_blocks(parent)` gives the blocks;
    `fit_linear(model, parent, z, y)` the linear part where `linear` is `None` (`model`
    has the tree and the flows' scaling set, `z` the scaled flows, `y` the voltages)."""
    x, y = _training_arrays(train)
    n = feeder.n_bus
    if x.shape[1] != 2 * n:
        raise ValueError(f"`feeder` has {n} buses but `train` has {x.shape[1] // 2}.")
    if train.feeder_hash and not feeder.made_for(train.feeder_hash):
        raise ValueError(
            "`feeder` is not the feeder `train` was made for (its fingerprint differs)."
        )
    if linear is not None:
        if not isinstance(linear, LeastSquares):
            raise ValueError(f"`linear` must be a LeastSquares model, got {type(linear).__name__}.")
        if linear.n_bus != n or (linear.feeder_hash and not feeder.made_for(linear.feeder_hash)):
            raise ValueError(
                "`linear` was made for another feeder (its buses or fingerprint differ)."
            )
    parent = _check_parent(feeder_tree(feeder), n)
    blocks = make_blocks(parent)
    tree = TreeIndex.build(parent, blocks)
    width = int(tree.members.shape[1])
    k = len(blocks)
    model = TreeMLP(
        linear,
        tree,
        jnp.zeros(2 * n),
        jnp.ones(2 * n),
        jnp.zeros((k, hidden, 2 * width)),
        jnp.zeros((k, hidden)),
        jnp.zeros((k, width, hidden)),
        jnp.asarray(1.0),
        train.feeder_hash,
    )
    xj = jnp.asarray(x)
    flows = np.array(model.flows(xj))
    f_min, f_max = flows.min(0), flows.max(0)
    f_max = np.where(f_max > f_min, f_max, f_min + 1.0)
    flows -= f_min
    flows /= f_max - f_min
    model = eqx.tree_at(
        lambda m: (m.f_min, m.f_max), model, (jnp.asarray(f_min), jnp.asarray(f_max))
    )
    fz = jnp.asarray(flows)
    del flows
    if linear is None:
        linear = fit_linear(model, parent, fz, y)
    resid = np.array(y - np.asarray(linear(xj[:, :n], xj[:, n:])))
    del xj, x, y
    scale = float(np.sqrt(np.mean(resid**2)))
    scale = scale if scale > 0 else 1.0
    resid /= scale
    model = eqx.tree_at(
        lambda m: (m.linear, m.scale),
        model,
        (linear, jnp.asarray(scale)),
        is_leaf=lambda a: a is None,
    )
    return _Prepared(model, fz, jnp.asarray(resid), tuple(blocks), parent)


def fit_tree_mlp(
    train: Dataset,
    feeder: AbstractFeeder,
    *,
    key: PRNGKeyArray,
    block_size: int = 32,
    hidden: int = 16,
    partition: Sequence | None = None,
    linear: LeastSquares | None = None,
    steps: int = 20_000,
    batch_size: int = 512,
    learning_rate: float = 1e-3,
    final_learning_rate: float = 1e-5,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
    mesh: Mesh | None = None,
) -> TreeMLP:
    """Fit the topology-aware ReLU surrogate [`neogrid_jax.TreeMLP`][]: the linear part
    by least squares, then the block-sparse correction by Adam on its residual.

    The correction's output weights start at zero, so training starts at the linear fit;
    at the end the correction is kept only if it lowers the training data's squared
    error (else it is switched off): on its own training data the model is never worse
    than its linear part.

    **Arguments:**

    - `train`: the training [`neogrid_jax.Dataset`][].
    - `feeder`: the feeder `train` was made for (its tree: [`feeder_tree`][]).
    - `key`: a `jax.random` key (keyword-only).
    - `block_size`: the largest block of buses, or ports of a multiphase feeder
        ([`feeder_partition`][]); default 32.
    - `hidden`: hidden units per block; default 16.
    - `partition`: the blocks by hand (sequences of bus indices that hold every bus
        exactly once, e.g. one block per LV grid); overrides `block_size`.
    - `linear`: the linear part, a [`neogrid_jax.LeastSquares`][] fitted to the same
        feeder (default: fitted to `train`).
    - `steps`, `batch_size`, `learning_rate`, `final_learning_rate`: Adam with a cosine
        decay, as [`neogrid_jax.fit_mlp`][].
    - `progress`: show a progress bar (default: only on a terminal).
    - `callback`: called as `callback(step, loss)` after every chunk of 1,000 steps, with
        the chunk's mean squared residual in units of `scale^2`.
    - `mesh`: the devices that share each mini-batch (default: every local device).

    **Returns:**

    A [`neogrid_jax.TreeMLP`][].
    """
    if int(hidden) != hidden or hidden < 1:
        raise ValueError(f"`hidden` (units per block) must be a positive integer, got {hidden!r}.")
    if steps < 1 or batch_size < 1:
        raise ValueError("`steps` and `batch_size` must be positive.")
    hidden = int(hidden)
    prep = _prepare(
        train,
        feeder,
        linear,
        hidden,
        lambda parent: (
            feeder_partition(feeder, block_size)
            if partition is None
            else check_partition(partition, parent.size)
        ),
        lambda *_: fit_least_squares(train),
    )
    skeleton, flows, resid, blocks = prep.model, prep.flows, prep.resid, prep.blocks
    members = np.asarray(skeleton.tree.members)
    n, width = skeleton.n_bus, members.shape[1]
    # Units: weights uniform in +-1/sqrt(fan-in) (fan-in: the block's own flows, padding
    # weights zero), biases so that each unit switches inside the flows' box.
    k_w, k_b, batch_key = jax.random.split(key, 3)
    fan = np.array([2 * b.size for b in blocks], dtype=np.float64)
    lim = 1.0 / np.sqrt(fan)[:, None, None]
    real = np.concatenate([members < n, members < n], axis=1)[:, None, :]
    w1 = (
        np.asarray(
            jax.random.uniform(k_w, (len(blocks), hidden, 2 * width), minval=-1.0, maxval=1.0)
        )
        * lim
        * real
    )
    centre = np.asarray(jax.random.uniform(k_b, (len(blocks), hidden, 2 * width)))
    b1 = -np.sum(w1 * centre, axis=-1)  # the unit's kink passes through a random point
    model = eqx.tree_at(lambda m: (m.w1, m.b1), skeleton, (jnp.asarray(w1), jnp.asarray(b1)))
    fz, r = flows, resid
    del prep, flows, resid
    schedule = dict(
        learning_rate=float(learning_rate),
        steps=int(steps),
        alpha=float(final_learning_rate / learning_rate),
    )
    trainable = (model.w1, model.b1, model.w2)
    state = _optimiser(**schedule).init(trainable)
    static = dict(batch_size=int(batch_size), mesh=resolve_mesh(mesh), **schedule)
    chunk = min(1000, steps)
    n_chunks = -(-steps // chunk)
    keys = jax.random.split(batch_key, n_chunks * chunk)
    keys = keys.reshape((n_chunks, chunk) + keys.shape[1:])
    bar = progress_bar(range(n_chunks), progress=progress, desc="fit_tree_mlp", unit="kstep")
    for c in bar:
        with jax.numpy_dtype_promotion("standard"):
            trainable, state, loss = _chunk(model, trainable, state, keys[c], fz, r, **static)
        bar.set_postfix(scaled_mse=f"{float(loss):.2e}")
        if callback is not None:
            callback(min((c + 1) * chunk, steps), float(loss))
    model = eqx.tree_at(lambda m: (m.w1, m.b1, m.w2), model, trainable)
    # Never worse than the linear part on the training data: its squared error is
    # sum(r^2), the correction's at zero output weights.
    if not _batched_sse(model, fz, r) < float(jnp.sum(r**2)):
        model = eqx.tree_at(lambda m: m.w2, model, jnp.zeros_like(model.w2))
    return model


# ---- fitting with fixed hinges: the output layer by linear least squares ---------------------
#
# With the hidden units fixed, the model is linear in its output weights `w2`, and the
# training loss is a linear least-squares problem in them: `min |r - J w2|^2`, with `J w2`
# the corrections the units' activations give. It is solved by conjugate gradients on the
# normal equations `J^T J w2 = J^T r` (each product one pass over the data, in chunks of
# rows), preconditioned by the blocks of `J^T J` that belong to one bus's output weights:
# `size_j G_k`, with `G_k` the Gram matrix of block `k`'s activations and `size_j` the
# number of buses whose path crosses branch `j` (the diagonal of `T^T T`).

# The directions in a bus's own (P, Q) plane its hinge units lie across.
_DIRECTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]])


def _row_chunks(a, rows: int):
    pad = -a.shape[0] % rows
    a = jnp.concatenate([a, jnp.zeros((pad, *a.shape[1:]), a.dtype)])
    return a.reshape(-1, rows, *a.shape[1:])


def _output_map(model: TreeMLP, h):
    """`w2 -> J w2` at the units' activations `h` (the corrections in units of `scale`)."""
    return lambda w2: eqx.tree_at(lambda m: m.w2, model, w2).corrections(h) / model.scale


@eqx.filter_jit
def _normal_rhs_gram(model: TreeMLP, up, fzc, rc, mc):
    """`J^T r`, each block's Gram matrix of activations, and each bus's regression of its
    own drop `r_j - r_parent(j)` on its block's activations (the start: `up` holds each
    bus's parent, `N` at the source)."""

    def body(acc, xs):
        fz, r, m = xs
        h = jax.nn.relu(model.pre_activations(fz)) * m[:, None, None]  # padding rows: 0
        _, vjp = jax.vjp(_output_map(model, h), model.w2)
        rm = r * m[:, None]
        drop = to_blocks(
            rm - jnp.concatenate([rm, jnp.zeros_like(rm[:, :1])], 1)[:, up], model.tree
        )
        return (
            acc[0] + vjp(rm)[0],
            acc[1] + jnp.einsum("bkh,bkg->khg", h, h),
            acc[2] + jnp.einsum("bkh,bkw->kwh", h, drop),
        ), None

    k, h = model.b1.shape
    init = (
        jnp.zeros_like(model.w2),
        jnp.zeros((k, h, h), model.w2.dtype),
        jnp.zeros_like(model.w2),
    )
    return jax.lax.scan(body, init, (fzc, rc, mc))[0]


@eqx.filter_jit
def _normal_matvec(model: TreeMLP, fzc, mc, w2):
    def body(acc, xs):
        fz, m = xs
        h = jax.nn.relu(model.pre_activations(fz)) * m[:, None, None]  # padding rows: 0
        y, vjp = jax.vjp(_output_map(model, h), w2)
        return acc + vjp(y)[0], None

    return jax.lax.scan(body, jnp.zeros_like(w2), (fzc, mc))[0]


def _fit_output_layer(
    model: TreeMLP,
    parent,
    fz,
    r,
    *,
    iterations: int,
    tol: float,
    ridge: float,
    progress,
    callback,
    desc: str,
) -> TreeMLP:
    """`model` with the least-squares output weights for targets `r` (units of `scale`) on
    the rows `fz`, by preconditioned conjugate gradients (until the relative residual of
    the normal equations is at most `tol`, or `iterations`).

    The start is the better (on the training loss) of zero and the per-branch fit: each
    bus's own drop regressed on its block's activations, which ignores how the drops add
    up along the paths but is close where each drop depends on its own branch."""
    n, units = model.n_bus, model.hidden
    rows = int(max(1, min(fz.shape[0], (1 << 22) // max(1, n * units))))
    fzc, rc = _row_chunks(fz, rows), _row_chunks(r, rows)
    mc = _row_chunks(jnp.ones(fz.shape[0], fz.dtype), rows)
    up = jnp.asarray(np.where(parent < 0, n, parent))
    rhs, gram, local = _normal_rhs_gram(model, up, fzc, rc, mc)
    members = np.asarray(model.tree.members)
    size = np.asarray(model.tree.stop - model.tree.start, dtype=np.float64)
    size = np.concatenate([size, [1.0]])[members]  # (blocks, width); padding: 1
    diag = size[..., None, None] * np.asarray(gram)[:, None]  # (blocks, width, h, h)
    lam = ridge * max(float(np.mean(np.trace(diag, axis1=-2, axis2=-1))) / units, 1e-300)
    eye = np.eye(units)
    m_inv = jnp.asarray(np.linalg.pinv(diag + lam * eye, hermitian=True))
    precond = lambda g: jnp.einsum("kwhg,kwg->kwh", m_inv, g)  # noqa: E731
    dot = lambda a, b: float(jnp.vdot(a, b))  # noqa: E731
    # The start: the loss at x is |r|^2 - 2 x.rhs + x.(A x), against |r|^2 at zero.
    x = jnp.einsum(
        "khg,kwg->kwh",
        jnp.asarray(np.linalg.pinv(np.asarray(gram) + lam * eye, hermitian=True)),
        local,
    )
    ax = _normal_matvec(model, fzc, mc, x) + lam * x
    if not dot(x, ax) - 2 * dot(x, rhs) < 0:
        x, ax = jnp.zeros_like(x), jnp.zeros_like(x)
    res = rhs - ax
    z = precond(res)
    d, rz = z, dot(res, z)
    norm0 = np.sqrt(dot(rhs, rhs))
    rel = 0.0 if norm0 == 0 else float(np.sqrt(dot(res, res)) / norm0)
    bar = progress_bar(range(iterations), progress=progress, desc=desc, unit="it")
    for it in bar:
        if rel <= tol:
            break
        ad = _normal_matvec(model, fzc, mc, d) + lam * d
        alpha = rz / dot(d, ad)
        x = x + alpha * d
        res = res - alpha * ad
        z = precond(res)
        rz, rz_old = dot(res, z), rz
        d = z + (rz / rz_old) * d
        rel = float(np.sqrt(dot(res, res)) / norm0)
        bar.set_postfix(residual=f"{rel:.1e}")
        if callback is not None:
            callback(it + 1, rel)
    return eqx.tree_at(lambda m: m.w2, model, x)


def _branch_linear(
    model: TreeMLP, parent, fz, y, *, iterations: int, tol: float, ridge: float, progress
) -> LeastSquares:
    """LinDistFlow's tree form with fitted branch parameters: `v = T (c + a P + b Q)`
    (each bus's drop linear in its own branch flows, summed along its path), fitted to the
    voltages `y` by least squares and written as a [`neogrid_jax.LeastSquares`][] model."""
    n = model.n_bus
    # Three units per bus that are linear on the training data (there z lies in [0, 1]).
    w1 = jnp.broadcast_to(jnp.asarray([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (n, 3, 2))
    lin = TreeMLP(
        None,
        model.tree,
        model.f_min,
        model.f_max,
        w1,
        jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0]), (n, 3)),
        jnp.zeros((n, 1, 3)),
        jnp.asarray(1.0),
        model.feeder_hash,
    )
    lin = _fit_output_layer(
        lin,
        parent,
        fz,
        jnp.asarray(y),
        iterations=iterations,
        tol=tol,
        ridge=ridge,
        progress=progress,
        callback=None,
        desc="branch-linear",
    )
    c, a, b = (np.asarray(lin.w2[:, 0, i]) for i in range(3))
    span = np.asarray(model.f_max - model.f_min)
    f_min = np.asarray(model.f_min)
    alpha_p, alpha_q = a / span[:n], b / span[n:]
    const = c - alpha_p * f_min[:n] - alpha_q * f_min[n:]
    tree = model.tree
    bias = np.asarray(path_sum(jnp.asarray(const), tree))
    W = np.empty((n, 2 * n))
    step = 512
    for i in range(0, n, step):  # W_p = T diag(alpha_p) T^T, column block by column block
        j = min(i + step, n)
        s = subtree_sum(jnp.eye(n)[i:j], tree)  # rows e_j: subtree_sum(e_j) marks j's path
        W[:, i:j] = np.asarray(path_sum(s * alpha_p, tree)).T
        W[:, n + i : n + j] = np.asarray(path_sum(s * alpha_q, tree)).T
    return LeastSquares(jnp.asarray(W), jnp.asarray(bias), model.feeder_hash)


def fit_tree_hinges(
    train: Dataset,
    feeder: AbstractFeeder,
    *,
    knots: int = 4,
    linear: LeastSquares | None = None,
    iterations: int = 200,
    tol: float = 1e-6,
    ridge: float = 1e-8,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> TreeMLP:
    """Fit the topology-aware ReLU surrogate [`neogrid_jax.TreeMLP`][] with one block per
    bus and fixed hinge units, its output layer by linear least squares: no gradient
    descent, and a cost linear in the buses.

    Each bus's units see only its own branch flows `(P_j, Q_j)` (scaled): hinges
    `relu(d . z_j - t)` across the four directions `P`, `Q`, `P + Q`, `P - Q`, with `knots`
    kinks each: the first at the training data's minimum (a unit that is linear there),
    the others at its quantiles `1/knots, ..., (knots - 1)/knots`. With the units fixed,
    the model is linear in its output weights; they are fitted to the linear part's
    residual on the voltages (every bus's path sum, not each branch alone) by
    preconditioned conjugate gradients, which lowers the training error at every
    iteration from the linear part's. The same guard as [`fit_tree_mlp`][] switches the
    correction off should it not lower it.

    This is the fit for grids of thousands of buses, where a branch's voltage drop
    depends mostly on its own flows: on small, heavily loaded or multiphase feeders
    (losses and coupling across branches) [`fit_tree_mlp`][]'s trained blocks do better.

    **Arguments:**

    - `train`: the training [`neogrid_jax.Dataset`][].
    - `feeder`: the feeder `train` was made for (its tree: [`feeder_tree`][]).
    - `knots`: kinks per direction (so `4 knots` units per bus); default 4.
    - `linear`: the linear part, a [`neogrid_jax.LeastSquares`][] model fitted to the same
        feeder. Default: LinDistFlow's tree form with fitted branch parameters,
        `v = T (c + a P + b Q)` (three parameters per bus, fitted by least squares the
        same way), written as a `LeastSquares` model.
    - `iterations`, `tol`: the conjugate-gradient iterations at most (default 200), and
        the relative residual of the normal equations to stop at (default 1e-6).
    - `ridge`: a relative Tikhonov term on the output weights (default 1e-8).
    - `progress`: show a progress bar (default: only on a terminal).
    - `callback`: called as `callback(iteration, relative_residual)` after every iteration.

    **Returns:**

    A [`neogrid_jax.TreeMLP`][] (one block per bus, `4 knots` hidden units each).
    """
    if int(knots) != knots or knots < 1:
        raise ValueError(
            f"`knots` (kinks per direction) must be a positive integer, got {knots!r}."
        )
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"`iterations` must be a positive integer, got {iterations!r}.")
    if not (tol >= 0 and ridge >= 0):
        raise ValueError("`tol` and `ridge` must be non-negative.")
    knots, iterations = int(knots), int(iterations)
    solve = dict(iterations=iterations, tol=float(tol), ridge=float(ridge))
    prep = _prepare(
        train,
        feeder,
        linear,
        4 * knots,
        lambda parent: tuple(np.array([j]) for j in range(parent.size)),
        lambda m, up, fz, y: _branch_linear(m, up, fz, y, progress=progress, **solve),
    )
    model, fz, r, parent = prep.model, prep.flows, prep.resid, prep.parent
    del prep
    n = model.n_bus
    # Each bus's hinges: (direction, knot) -> weight row and kink, on its own (P, Q).
    zp, zq = fz[:, :n], fz[:, n:]
    w1 = np.empty((n, 4 * knots, 2))
    b1 = np.empty((n, 4 * knots))
    levels = np.arange(1, knots) / knots
    for d, (a, b) in enumerate(_DIRECTIONS):
        s = np.asarray(a * zp + b * zq)
        kinks = np.concatenate([s.min(0)[None], np.quantile(s, levels, axis=0)])  # (knots, n)
        w1[:, d * knots : (d + 1) * knots] = (a, b)
        b1[:, d * knots : (d + 1) * knots] = -kinks.T
        del s
    model = eqx.tree_at(lambda m: (m.w1, m.b1), model, (jnp.asarray(w1), jnp.asarray(b1)))
    model = _fit_output_layer(
        model, parent, fz, r, progress=progress, callback=callback, desc="fit_tree_hinges", **solve
    )
    if not _batched_sse(model, fz, r) < float(jnp.sum(r**2)):
        model = eqx.tree_at(lambda m: m.w2, model, jnp.zeros_like(model.w2))
    return model
