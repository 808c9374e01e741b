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


# Trees of at most this many blocks solve in the rolled layout by default (`BlockTree`).
ROLLED_MAX_BLOCKS = 1024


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

    The steps per level are either written out one after another (unrolled: the fewest
    operations, for wide trees such as whole-grid feeders) or one `jax.lax.scan` over the
    levels, each level padded to the widest (rolled: one compiled step whatever the depth,
    so a deep tree compiles in a fraction of the time, but each solve takes 1.3x-2.1x
    as long). By default a tree of at most `ROLLED_MAX_BLOCKS` blocks is rolled where the
    padding at most quadruples them: compiling is what such a tree costs (IEEE 33 as a
    tree: 2.1 s against 5.7 s, 8.5 against 5.5 ms for 256 scenarios); a whole-grid feeder
    stays unrolled, for its sweeps' speed.

    **Arguments:**

    - `diag`, `up`, `low`: `(nb, k, k)` blocks.
    - `parent`: each block's parent block (`-1` for a root), breadth-first order.
    - `levels`: the offsets of each depth level in that order.
    - `rolled`: `True`, `False`, or `None` (the default: rolled for at most
        `ROLLED_MAX_BLOCKS` blocks whose padded levels hold at most 4 times as many).
    """

    dinv: Complex[Array, "..."]  # inverse pivots: (b, k, k), or (levels, width, k, k) rolled
    mult: Complex[Array, "..."]  # low[b] @ dinv[b], laid out as `dinv`
    up: Complex[Array, "b k k"]
    diag: Complex[Array, "b k k"]
    low: Complex[Array, "b k k"]
    up_rolled: Complex[Array, "d w k k"] | None  # `up` in the rolled layout (None unrolled)
    parent_local: tuple = eqx.field(static=True)  # per level: each block's parent in the last
    levels: tuple = eqx.field(static=True)
    rolled: bool = eqx.field(static=True)

    def __init__(self, diag, up, low, parent, levels, rolled: bool | None = None):
        parent = np.asarray(parent)
        local = [
            np.asarray(parent[levels[d] : levels[d + 1]] - levels[d - 1])
            for d in range(1, len(levels) - 1)
        ]
        self.parent_local = tuple(tuple(int(x) for x in pl) for pl in local)
        self.levels = tuple(int(x) for x in levels)
        widths = np.diff(self.levels)
        if rolled not in (None, True, False):
            raise ValueError(f"`rolled` must be True, False or None, got {rolled!r}.")
        if rolled is None:
            nb = int(widths.sum())
            rolled = nb <= ROLLED_MAX_BLOCKS and widths.size * int(widths.max()) <= 4 * nb
        self.rolled = bool(rolled)
        self.up, self.diag, self.low = up, diag, low
        self.up_rolled = None
        if self.rolled:
            zero = jnp.zeros(up.shape[-2:], up.dtype)
            self.up_rolled = self._padded(up, zero)
            self.dinv, self.mult = self._factor_rolled()
            return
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

    # The rolled layout: level `d`'s blocks in slots `0..width_d - 1` of a row of `width`
    # slots; the rest are padding (an identity pivot, zero off-diagonal blocks), whose
    # parent is the extra slot `width` that every step drops.

    def _layout(self):
        """`(slots, parent_slot, flat)`: the block in each `(level, slot)` (`nb` for
        padding), each slot's parent slot in the level above (`width` for roots and
        padding), and each block's index in the flattened `(levels * width)` layout."""
        lv = np.asarray(self.levels)
        widths = np.diff(lv)
        width, nb = int(widths.max()), int(lv[-1])
        slots = np.full((widths.size, width), nb, dtype=np.int64)
        pslot = np.full((widths.size, width), width, dtype=np.int64)
        for d, w in enumerate(widths):
            slots[d, :w] = np.arange(lv[d], lv[d + 1])
            if d > 0:
                pslot[d, :w] = self.parent_local[d - 1]
        flat = np.concatenate([d * width + np.arange(w) for d, w in enumerate(widths)])
        return slots, pslot, flat

    def _padded(self, blocks, fill):
        """`(nb, ...)` blocks in the rolled layout, padding slots `fill`."""
        slots = self._layout()[0]
        return jnp.concatenate([blocks, fill[None].astype(blocks.dtype)])[slots]

    def _unpadded(self, x):
        """The rolled layout's `(levels, width, ...)` back to `(nb, ...)`."""
        return x.reshape(-1, *x.shape[2:])[self._layout()[2]]

    def _factor_rolled(self):
        k = self.diag.shape[-1]
        _, pslot, _ = self._layout()
        width = pslot.shape[1]
        eye, zero = jnp.eye(k, dtype=self.diag.dtype), jnp.zeros((k, k), self.diag.dtype)
        diag, low, up = self._padded(self.diag, eye), self._padded(self.low, zero), self.up_rolled

        def level(schur, xs):  # from the leaves: one level's pivots, and its parents' Schur
            d, u, lo, ps = xs
            dinv = jnp.linalg.inv(d - schur)
            mult = jnp.einsum("bij,bjk->bik", lo, dinv)
            up_schur = jax.ops.segment_sum(
                jnp.einsum("bij,bjk->bik", mult, u), ps, num_segments=width + 1
            )[:width]
            return up_schur, (dinv, mult)

        init = jnp.zeros((width, k, k), self.diag.dtype)
        _, (dinv, mult) = jax.lax.scan(
            level, init, (diag, up, low, jnp.asarray(pslot)), reverse=True
        )
        return dinv, mult

    def _rolled_sweeps(self, rb, first, down, outer, across):
        """Both sweeps in the rolled layout (blocks `(levels, width, k, k)`, `None` for the
        identity): from the leaves, `w = first (b - sum over the children of down_c w_c)`;
        then from the roots, `x = outer (w - across x_parent)`."""
        _, pslot, _ = self._layout()
        width, k = pslot.shape[1], rb.shape[-1]
        ps = jnp.asarray(pslot)
        b = self._padded(rb, jnp.zeros(k, rb.dtype))
        apply = lambda a, x: x if a is None else _bmv(a, x)  # noqa: E731

        def leaves(acc, xs):
            bd, f, dn, p = xs
            w = apply(f, bd - acc)
            return jax.ops.segment_sum(_bmv(dn, w), p, num_segments=width + 1)[:width], w

        def roots(x_par, xs):
            w, o, ac, p = xs
            ext = jnp.concatenate([x_par, jnp.zeros((1, k), x_par.dtype)])
            x = apply(o, w - _bmv(ac, ext[p]))
            return x, x

        zero = jnp.zeros((width, k), rb.dtype)
        _, w = jax.lax.scan(leaves, zero, (b, first, down, ps), reverse=True)
        _, x = jax.lax.scan(roots, zero, (w, outer, across, ps))
        return self._unpadded(x)

    def _parents(self) -> np.ndarray:
        lv = self.levels
        return np.concatenate(
            [[0] * lv[1]]
            + [np.asarray(pl, dtype=np.int64) + lv[d] for d, pl in enumerate(self.parent_local)]
        ).astype(np.int64)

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
        if self.rolled:
            return self._rolled_sweeps(rb, None, self.mult, self.dinv, self.up_rolled)
        lv = self.levels
        blocks = [rb[lv[k] : lv[k + 1]] for k in range(len(lv) - 1)]
        for k in reversed(range(1, len(blocks))):
            sl = slice(lv[k], lv[k + 1])
            blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                _bmv(self.mult[sl], blocks[k]),
                np.asarray(self.parent_local[k - 1]),
                num_segments=lv[k] - lv[k - 1],
            )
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
        t = lambda a: jnp.swapaxes(a, -1, -2)  # noqa: E731
        if self.rolled:
            return self._rolled_sweeps(rb, t(self.dinv), t(self.up_rolled), None, t(self.mult))
        lv = self.levels
        blocks = [rb[lv[k] : lv[k + 1]] for k in range(len(lv) - 1)]
        ws = [None] * len(blocks)
        for k in reversed(range(len(blocks))):
            sl = slice(lv[k], lv[k + 1])
            ws[k] = _bmv(t(self.dinv[sl]), blocks[k])
            if k > 0:
                blocks[k - 1] = blocks[k - 1] - jax.ops.segment_sum(
                    _bmv(t(self.up[sl]), ws[k]),
                    np.asarray(self.parent_local[k - 1]),
                    num_segments=lv[k] - lv[k - 1],
                )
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
