"""Trees of buses: one breadth-first search, and one level-wise block LU.

Both feeder kinds are trees: a radial feeder of buses (1 x 1 blocks of the admittance
matrix), a radial multiphase feeder of buses with up to three nodes each (3 x 3 blocks,
padded). Eliminating a tree from its leaves to its root makes no fill-in, so the factors
take one pass per depth level and every solve is two sweeps of batched block products per
level: linear in the number of buses. [`BlockTree`][] is that solve for any block size.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex


def spanning_tree(n: int, edges: Iterable[tuple[int, int]], root: int):
    """A breadth-first spanning tree of an undirected graph on nodes `0..n-1`.

    **Returns:**

    `(parent, loop)`: `parent[root] = -1`, `-2` for nodes the search did not reach, and
    the first edge `(a, b)` found to close a loop (`None` if the graph is a forest).
    """
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    parent = np.full(n, -2, dtype=np.int64)
    parent[root] = -1
    frontier, loop = [root], None
    while frontier:
        nxt = []
        for a in frontier:
            for b in adj[a]:
                if parent[b] == -2 and b != root:
                    parent[b] = a
                    nxt.append(b)
                elif b != parent[a] and loop is None:
                    loop = (a, b)
        frontier = nxt
    return parent, loop


def levels(parent: Sequence[int]) -> tuple[list[int], list[int]]:
    """The breadth-first order of a forest given by `parent` (`< 0` for a root) and the
    offsets of each depth level in it."""
    n = len(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for i, p in enumerate(parent):
        (roots if p < 0 else children[p]).append(i)
    order, ptr, frontier = [], [0], roots
    while frontier:
        order.extend(frontier)
        ptr.append(len(order))
        frontier = [c for i in frontier for c in children[i]]
    return order, ptr


def _bmv(a, x):
    """Batched small matrix-vector products `a[b] @ x[b]`, as a fused multiply-add (XLA's
    batched dot is slow for 1 x 1 to 9 x 9 blocks on CPU)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


class BlockTree(eqx.Module):
    """`Y x = b` for a matrix whose nonzero blocks lie on a tree: a block LU without fill-in.

    Blocks come in breadth-first order: `diag[b] = Y[b, b]`, `up[b] = Y[b, parent(b)]`,
    `low[b] = Y[parent(b), b]` (zero for roots), each `k x k`. The factors are computed
    once, from the leaves to the roots; `solve` is a forward and a backward sweep, one
    batched step per depth level; `matvec` is `Y x` from the unfactored blocks.

    **Arguments:**

    - `diag`, `up`, `low`: `(nb, k, k)` blocks.
    - `parent`: each block's parent block (`-1` for a root), breadth-first order.
    - `levels`: the offsets of each depth level in that order.
    """

    dinv: Complex[Array, "b k k"]  # inverse pivots
    mult: Complex[Array, "b k k"]  # low[b] @ dinv[b]
    up: Complex[Array, "b k k"]
    diag: Complex[Array, "b k k"]
    low: Complex[Array, "b k k"]
    parent_local: tuple = eqx.field(static=True)  # per level: each block's parent in the last
    levels: tuple = eqx.field(static=True)

    def __init__(self, diag, up, low, parent, levels):
        parent = np.asarray(parent)
        local = [np.asarray(parent[levels[d] : levels[d + 1]] - levels[d - 1])
                 for d in range(1, len(levels) - 1)]  # fmt: skip
        blocks = [diag[levels[k] : levels[k + 1]] for k in range(len(levels) - 1)]
        dinvs, mults = [None] * len(blocks), [None] * len(blocks)
        for k in reversed(range(len(blocks))):
            dinvs[k] = jnp.linalg.inv(blocks[k])
            sl = slice(levels[k], levels[k + 1])
            mults[k] = jnp.einsum("bij,bjk->bik", low[sl], dinvs[k])
            if k > 0:
                schur = jnp.einsum("bij,bjk->bik", mults[k], up[sl])
                blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                    schur, local[k - 1], num_segments=levels[k] - levels[k - 1]
                )
        self.dinv, self.mult = jnp.concatenate(dinvs), jnp.concatenate(mults)
        self.up, self.diag, self.low = up, diag, low
        self.parent_local = tuple(tuple(int(x) for x in pl) for pl in local)
        self.levels = tuple(int(x) for x in levels)

    def _parents(self) -> np.ndarray:
        lv = self.levels
        return np.concatenate([[0] * lv[1]] + [np.asarray(pl, dtype=np.int64) + lv[d]
                              for d, pl in enumerate(self.parent_local)]).astype(np.int64)  # fmt: skip

    def matvec(self, xb: Complex[Array, "b k"]) -> Complex[Array, "b k"]:
        """`Y x` (blocks in, blocks out), exact: the tree holds every nonzero of `Y`."""
        par = self._parents()
        out = _bmv(self.diag, xb) + _bmv(self.up, xb[par])
        return out.at[par].add(_bmv(self.low, xb))

    def solve(self, rb: Complex[Array, "b k"]) -> Complex[Array, "b k"]:
        """`Y^{-1} r` (blocks in, blocks out).

        Its vector-Jacobian product in `r` is the transposed solve `Y^{-T} g`
        ([`BlockTree.solve_transpose`][]: the same two sweeps in mirror order, O(N)); a
        reverse pass through the sweeps themselves would cost several times more (each
        level's slice transposes to a pad of the whole vector). Where the tree's own
        arrays are differentiated too, the reverse pass goes through the sweeps.
        """
        return _solve((self, rb))

    def _sweeps(self, rb):
        lv = self.levels
        blocks = [rb[lv[k] : lv[k + 1]] for k in range(len(lv) - 1)]
        for k in reversed(range(1, len(blocks))):
            sl = slice(lv[k], lv[k + 1])
            blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                _bmv(self.mult[sl], blocks[k]), np.asarray(self.parent_local[k - 1]),
                num_segments=lv[k] - lv[k - 1],
            )  # fmt: skip
        xs = [_bmv(self.dinv[: lv[1]], blocks[0])]
        for k in range(1, len(blocks)):
            sl = slice(lv[k], lv[k + 1])
            par = xs[k - 1][np.asarray(self.parent_local[k - 1])]
            xs.append(_bmv(self.dinv[sl], blocks[k] - _bmv(self.up[sl], par)))
        return jnp.concatenate(xs)

    def solve_transpose(self, rb: Complex[Array, "b k"]) -> Complex[Array, "b k"]:
        """`Y^{-T} r` (the transpose, not the conjugate transpose) from the same factors.

        With `Y = L P U` (`L`: `mult` below the pivots `P`, `U`: `P^{-1} up` above),
        `Y^T = (P U)^T L^T`: a sweep from the leaves to the roots with `dinv^T` and `up^T`,
        then one from the roots to the leaves with `mult^T`.
        """
        lv = self.levels
        t = lambda a: jnp.swapaxes(a, -1, -2)  # noqa: E731
        blocks = [rb[lv[k] : lv[k + 1]] for k in range(len(lv) - 1)]
        ws = [None] * len(blocks)
        for k in reversed(range(len(blocks))):
            sl = slice(lv[k], lv[k + 1])
            ws[k] = _bmv(t(self.dinv[sl]), blocks[k])
            if k > 0:
                blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                    _bmv(t(self.up[sl]), ws[k]), np.asarray(self.parent_local[k - 1]),
                    num_segments=lv[k] - lv[k - 1],
                )  # fmt: skip
        xs = [ws[0]]
        for k in range(1, len(blocks)):
            sl = slice(lv[k], lv[k + 1])
            par = xs[k - 1][np.asarray(self.parent_local[k - 1])]
            xs.append(ws[k] - _bmv(t(self.mult[sl]), par))
        return jnp.concatenate(xs)


@eqx.filter_custom_vjp
def _solve(tree_rb):
    tree, rb = tree_rb
    return tree._sweeps(rb)


@_solve.def_fwd
def _solve_fwd(perturbed, tree_rb):
    del perturbed
    tree, rb = tree_rb
    return tree._sweeps(rb), None


@_solve.def_bwd
def _solve_bwd(residuals, g, perturbed, tree_rb):
    del residuals
    tree, rb = tree_rb
    if any(jax.tree.leaves(perturbed[0])):  # the factors themselves are differentiated
        _, vjp = eqx.filter_vjp(lambda tr: tr[0]._sweeps(tr[1]), tree_rb)
        return vjp(g)[0]
    no_ct = jax.tree.map(lambda _: None, eqx.filter(tree, eqx.is_inexact_array))
    return no_ct, tree.solve_transpose(g)
