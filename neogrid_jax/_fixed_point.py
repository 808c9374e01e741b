"""Fixed-point solvers with implicit (adjoint) differentiation.

`fixed_point(fn, x0, args)` solves `x* = fn(x*, args)`. The forward solve runs under
`lax.while_loop` and keeps none of its iterations; the backward pass solves the adjoint
system `(I - J^T) lambda = g` (with `J = d fn / d x` at `x*`), by default as the fixed point
`lambda = J^T lambda + g` using vector-Jacobian products only, or with any lineax linear
solver; then returns `lambda^T d fn / d args`.

The solvers are also optimistix fixed-point solvers: `optx.fixed_point(fn, ng.Anderson(),
y0)` runs the same iteration under optimistix's loop and adjoint.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.lax as lax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int, PyTree


class RESULTS(eqx.Enumeration):
    """Result codes of [`neogrid_jax.fixed_point`][], of the solvers built on it, and of
    VVO's optimisation (`not_optimal`)."""

    successful = ""
    max_steps_reached = (
        "The fixed-point solver reached `max_steps` without meeting its tolerance. "
        "The map may not be a contraction; try more steps, damping, or `throw=False` "
        "to inspect `solution.result` per sample."
    )
    nonfinite = "The fixed-point iteration produced a non-finite (NaN or inf) value."
    diverged = (
        "The fixed-point iteration diverged: an iterate or its residual grew beyond "
        "`divergence` times the problem's starting scale max(|x0|, |fn(x0)|). The map may "
        "have no fixed point, or the iteration is not contractive from this start; check "
        "the map, damp the iteration or start closer to the solution."
    )
    nonphysical = (
        "The solution is not physical: a voltage magnitude is at or below 1e-3 p.u. (the "
        "loads are beyond voltage collapse)."
    )
    linear_solve_failed = (
        "The adjoint's linear solve (lineax) failed: (I - J^T) may be singular or the "
        "iterative linear solver did not converge."
    )
    not_optimal = (
        "The optimisation solver ended without a proven optimum (see the solution's `status`)."
    )


class FixedPointStats(eqx.Module):
    """Statistics of one solve (forward or adjoint).

    **Fields:**

    - `steps`: number of evaluations of the map.
    - `residual`: final `max |fn(x) - x|`.
    """

    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]


class ResultCoded:
    """A solution with a `result` code: `converged` is `result == RESULTS.successful`."""

    result: RESULTS

    @property
    def converged(self) -> Bool[Array, "*batch"]:
        """Per sample or scenario: `result == RESULTS.successful`."""
        return self.result == RESULTS.successful


class FixedPointSolution(ResultCoded, eqx.Module):
    """The output of [`neogrid_jax.fixed_point`][].

    **Fields:**

    - `value`: the fixed point (same pytree structure as `x0`).
    - `result`: a [`neogrid_jax.RESULTS`][] code, per sample under `vmap`.
    - `stats`: a [`neogrid_jax.FixedPointStats`][] of the solve.
    """

    value: PyTree[Array]
    result: RESULTS
    stats: FixedPointStats


class _LoopState(eqx.Module):
    """The loop carry of every solver: the iterate, counters and the solver's memory."""

    x: Float[Array, "*b n"]  # one problem, or (run_rows) a row per problem
    steps: Int[Array, " *b"]
    residual: Float[Array, " *b"]
    scale: Float[Array, " *b"]  # max(|x0|, |fn(x0)|), fixed at the first evaluation
    converged: Bool[Array, " *b"]
    failure: RESULTS  # `successful` until a non-finite value or divergence is seen
    memory: Any


def _max_norm(x: Array) -> Array:
    return jnp.max(jnp.abs(x)) if x.size > 0 else jnp.zeros((), x.dtype)


def _successful(shape) -> RESULTS:
    """`RESULTS.successful` of the given (batch) shape."""
    return jax.tree.map(lambda v: jnp.broadcast_to(v, shape), RESULTS.successful)


def results_where(pred, a: RESULTS, b: RESULTS) -> RESULTS:
    """`RESULTS.where`, also elementwise for a `pred` with a batch shape (`a`, `b` scalar
    items or of that shape)."""
    if jnp.ndim(pred) == 0:
        return RESULTS.where(pred, a, b)

    def axis(r):
        return 0 if jnp.ndim(jax.tree.leaves(r)[0]) else None

    return jax.vmap(results_where, in_axes=(0, axis(a), axis(b)))(pred, a, b)


def _final_result(s: _LoopState) -> RESULTS:
    ran_out = results_where(s.failure == RESULTS.successful, RESULTS.max_steps_reached, s.failure)
    return results_where(s.converged, RESULTS.successful, ran_out)


class AbstractFixedPointSolver(optx.AbstractFixedPointSolver):
    """Base class of the fixed-point solvers. A solver holds hyperparameters only.

    Convergence test: `max |fn(x) - x| <= atol + rtol * s`, with `s = max(max |x0|,
    max |fn(x0)|)` the scale of the problem at the start, fixed for the whole solve, so
    iterates that run off to infinity can never pass a relative test. An iterate or
    residual larger than `divergence * s` ends the solve as `RESULTS.diverged`; a NaN or
    inf as `RESULTS.nonfinite`.

    Every solver is also an `optimistix.AbstractFixedPointSolver`, usable as
    `optx.fixed_point(fn, solver, y0)` (optimistix's `max_steps` argument then applies).
    """

    rtol: eqx.AbstractVar[float]
    atol: eqx.AbstractVar[float]
    max_steps: eqx.AbstractVar[int]
    divergence: eqx.AbstractVar[float]
    norm: eqx.AbstractVar[Callable[[PyTree], Array]]

    @abc.abstractmethod
    def _init_memory(self, x0: Float[Array, " n"]) -> Any:
        """The solver's own loop state for a flat iterate like `x0`."""

    @abc.abstractmethod
    def _next(self, x, f, residual, steps, memory) -> tuple[Float[Array, " n"], Any]:
        """The next iterate from `x`, `f = fn(x)` and the memory."""

    def _check_common(self):
        if self.max_steps < 1:
            raise ValueError(f"`max_steps` must be at least 1, got {self.max_steps}.")
        if not (self.rtol >= 0 and self.atol >= 0):
            raise ValueError(
                f"`rtol` and `atol` must be non-negative, got {self.rtol}, {self.atol}."
            )
        if not (self.divergence > 1):
            raise ValueError(f"`divergence` must be greater than 1, got {self.divergence}.")

    def _first_state(self, x0: Float[Array, "*b n"]) -> _LoopState:
        zero = jnp.zeros(x0.shape[:-1], x0.dtype)
        return _LoopState(
            x0,
            jnp.zeros(x0.shape[:-1], int),
            zero + jnp.inf,
            zero,
            jnp.zeros(x0.shape[:-1], bool),
            _successful(x0.shape[:-1]),
            self._init_memory(x0),
        )

    def _advance(self, fn: Callable[[Array], Array], state: _LoopState, counter=None) -> _LoopState:
        """One step. `x` is `(n,)`, or `(b, n)` rows each with its own test; `counter` (rows
        only) is the loop's shared step count, which every running row's own equals."""
        x = state.x
        f = fn(x)
        norm = self.norm if x.ndim == 1 else jax.vmap(self.norm)
        res = norm(f - x)
        f_norm = norm(f)
        # The scale is set at the first step only (for rows that is the shared counter's
        # first step: no pass over `x` on the others).
        first = state.steps == 0 if counter is None else counter == 0
        scale = lax.cond(first, lambda: jnp.maximum(norm(x), f_norm), lambda: state.scale)
        nonfinite = ~jnp.isfinite(res) | ~jnp.isfinite(f_norm)
        converged = (res <= self.atol + self.rtol * scale) & ~nonfinite
        bound = self.divergence * scale
        diverged = ~converged & ((f_norm > bound) | (res > bound))
        steps = state.steps if counter is None else counter
        x_next, memory = self._next(x, f, res, steps, state.memory)
        failure = results_where(
            nonfinite,
            RESULTS.nonfinite,
            results_where(diverged, RESULTS.diverged, RESULTS.successful),
        )
        return _LoopState(
            jnp.where(converged[..., None], f, x_next),
            state.steps + 1,
            res,
            scale,
            converged,
            failure,
            memory,
        )

    def run(
        self, fn: Callable[[Float[Array, " n"]], Float[Array, " n"]], x0: Float[Array, " n"]
    ) -> tuple[Float[Array, " n"], RESULTS, FixedPointStats]:
        """Solve `x = fn(x)` for a flat vector `x0`.

        **Arguments:**

        - `fn`: a map from a flat vector to a vector of the same shape.
        - `x0`: the initial guess.

        **Returns:**

        `(value, result, stats)`.
        """

        def cond(s: _LoopState):
            return (s.steps < self.max_steps) & ~s.converged & (s.failure == RESULTS.successful)

        s = lax.while_loop(cond, lambda s: self._advance(fn, s), self._first_state(x0))
        return s.x, _final_result(s), FixedPointStats(s.steps, s.residual)

    def run_rows(
        self, fn: Callable[[Float[Array, "b n"]], Float[Array, "b n"]], x0: Float[Array, "b n"]
    ) -> tuple[Float[Array, "b n"], RESULTS, FixedPointStats]:
        """Solve `b` independent problems `x[i] = fn(x)[i]` in one loop.

        Each row has its own convergence test, result code and step count, and stops
        (keeps its value) when it is done; the loop ends when every row is. The rows'
        iterates are those of `jax.vmap` over `run` up to
        round-off, but the loop's counter, the history slot and the memory updates are
        shared, so that the memory is updated in place rather than selected row by row.

        **Arguments:**

        - `fn`: a map from `(b, n)` to `(b, n)` whose row `i` depends on row `i` only.
        - `x0`: the initial guesses, `(b, n)`.

        **Returns:**

        `(value, result, stats)`, with a result and stats per row.
        """
        if x0.ndim != 2:
            raise ValueError(f"`x0` must be a (b, n) array of rows, got shape {x0.shape}.")

        def running(s: _LoopState):
            return ~s.converged & (s.failure == RESULTS.successful)

        def cond(carry):
            k, s = carry
            return (k < self.max_steps) & jnp.any(running(s))

        def body(carry):
            k, s = carry
            new, run = self._advance(fn, s, k), running(s)

            def keep(a, b):
                return jnp.where(run.reshape(run.shape + (1,) * (a.ndim - 1)), a, b)

            return k + 1, _LoopState(
                keep(new.x, s.x),
                keep(new.steps, s.steps),
                keep(new.residual, s.residual),
                keep(new.scale, s.scale),
                keep(new.converged, s.converged),
                results_where(run, new.failure, s.failure),
                new.memory,
            )

        _, s = lax.while_loop(cond, body, (jnp.array(0), self._first_state(x0)))
        return s.x, _final_result(s), FixedPointStats(s.steps, s.residual)

    # ---- the optimistix interface ---------------------------------------------------------

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        """optimistix's interface: the loop state at the start `y`."""
        del fn, args, options, f_struct, aux_struct, tags
        return self._first_state(ravel_pytree(y)[0])

    def step(self, fn, y, args, options, state, tags):
        """optimistix's interface: one iteration from `y`."""
        del options, tags
        x, unravel = ravel_pytree(y)
        aux = []

        def flat(v):
            f, a = fn(unravel(v), args)
            aux.append(a)
            return ravel_pytree(f)[0]

        state = self._advance(flat, eqx.tree_at(lambda s: s.x, state, x))
        return unravel(state.x), state, aux[0]

    def terminate(self, fn, y, args, options, state, tags):
        """optimistix's interface: whether to stop, and optimistix's result code."""
        del fn, y, args, options, tags
        failed = state.failure != RESULTS.successful
        code = optx.RESULTS.where(
            state.failure == RESULTS.nonfinite,
            optx.RESULTS.nonfinite,
            optx.RESULTS.where(failed, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful),
        )
        return state.converged | failed, code

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        """optimistix's interface: the solution as it stands."""
        del fn, args, options, state, tags, result
        return y, aux, {}


class Picard(AbstractFixedPointSolver):
    """Damped Picard iteration `x <- (1 - damping) x + damping fn(x)`.

    **Arguments:**

    - `damping`: in (0, 1]; 1 is the plain iteration.
    - `rtol`, `atol`: tolerances of the convergence test.
    - `max_steps`: maximum number of evaluations of the map.
    - `divergence`: growth over the starting scale that counts as divergence.
    - `norm`: the norm of the tests (optimistix convention; default the max norm).
    """

    damping: float = 1.0
    rtol: float = 1e-10
    atol: float = 1e-12
    max_steps: int = 2000
    divergence: float = 1e8
    norm: Callable[[PyTree], Array] = _max_norm

    def __check_init__(self):
        if not (0.0 < self.damping <= 1.0):
            raise ValueError(f"`damping` must lie in (0, 1], got {self.damping}.")
        self._check_common()

    def _init_memory(self, x0):
        return None

    def _next(self, x, f, residual, steps, memory):
        return x + self.damping * (f - x), memory


def _spd_solve(a: Array, b: Array) -> Array:
    """Solve a small SPD system by an unrolled Cholesky factorisation.

    Unrolled (the size is static and small), so that under `vmap` it is plain vectorised
    arithmetic rather than a batched LAPACK call. A non-positive pivot yields NaN, which
    the caller treats as an ill-conditioned system.
    """
    m = a.shape[-1]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        d = a[..., j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(jnp.where(d > 0, d, jnp.nan))
        for i in range(j + 1, m):
            low[i][j] = (a[..., i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    z = []
    for i in range(m):
        z.append((b[..., i] - sum(low[i][k] * z[k] for k in range(i))) / low[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (z[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return jnp.stack(x, axis=-1)


class _AndersonMemory(eqx.Module):
    fs: Float[Array, "*b m n"]  # past map values
    rs: Float[Array, "*b m n"]  # their residuals fn(x) - x
    gram: Float[Array, "*b m m"]  # their inner products (kept only for rows)
    valid: Bool[Array, "*b m"]  # slots in use since the last restart
    best: Float[Array, " *b"]  # smallest residual since the last restart


class Anderson(AbstractFixedPointSolver):
    """Anderson acceleration (type II, Walker & Ni 2011) with safeguards.

    Each step mixes the last `history` iterates through the small least-squares problem
    `min ||sum_i alpha_i r_i||_2` subject to `sum_i alpha_i = 1`, where `r_i = fn(x_i) - x_i`,
    regularised by `ridge` (relative to the largest residual norm in the history).

    Safeguards: the history restarts (the step falls back to a Picard step) when the
    residual grows by more than `restart_factor` over the best seen since the last restart,
    or when the small system is singular or ill-conditioned (non-finite or huge weights).
    A singular Gram matrix therefore never produces NaN.

    **Arguments:**

    - `history`: number of past iterates mixed (m).
    - `mixing`: beta in (0, 1]; 1 takes the mixed map values, smaller values mix in the
        mixed iterates.
    - `ridge`: relative Tikhonov regularisation of the Gram matrix.
    - `restart_factor`: residual growth that triggers a restart.
    - `rtol`, `atol`, `max_steps`, `divergence`, `norm`: as for [`neogrid_jax.Picard`][].
    """

    history: int = 5
    mixing: float = 1.0
    ridge: float = 1e-10
    restart_factor: float = 10.0
    rtol: float = 1e-10
    atol: float = 1e-12
    max_steps: int = 500
    divergence: float = 1e8
    norm: Callable[[PyTree], Array] = _max_norm

    def __check_init__(self):
        if self.history < 1:
            raise ValueError(f"`history` must be at least 1, got {self.history}.")
        if not (0.0 < self.mixing <= 1.0):
            raise ValueError(f"`mixing` must lie in (0, 1], got {self.mixing}.")
        if self.ridge < 0:
            raise ValueError(f"`ridge` must be non-negative, got {self.ridge}.")
        self._check_common()

    def _init_memory(self, x0):
        m, rows = self.history, x0.shape[:-1]
        z = jnp.zeros(rows + (m, x0.shape[-1]), x0.dtype)
        return _AndersonMemory(
            z,
            z,
            jnp.zeros(rows + (m, m), x0.dtype),
            jnp.zeros(rows + (m,), bool),
            jnp.full(rows, jnp.inf, x0.dtype),
        )

    def _next(self, x, f, residual, steps, memory):
        # `x` is `(n,)`, or `(b, n)` rows with a shared `steps`; the memory is `(*b, m, n)`.
        m = self.history
        dtype = x.dtype
        slot = steps % m
        onehot = jnp.arange(m) == slot
        grew = residual > self.restart_factor * memory.best
        valid = jnp.where(grew[..., None], onehot, memory.valid | onehot)
        best = jnp.where(grew, residual, jnp.minimum(memory.best, residual))
        r = f - x
        # A slice update at the slot (a scatter there became a select over the whole history)
        fs = lax.dynamic_update_slice_in_dim(memory.fs, f[..., None, :], slot, axis=-2)
        rs = lax.dynamic_update_slice_in_dim(memory.rs, r[..., None, :], slot, axis=-2)
        # Invalid slots' residuals are stale: masked in the Gram matrix, never mixed.
        if x.ndim == 1:
            gram = rs @ rs.T
        else:  # rows: only the new residual's products, one fused pass over the history
            dots = jnp.sum(rs * r[..., None, :], axis=-1)
            gram = memory.gram.at[..., slot, :].set(dots).at[..., :, slot].set(dots)
        gram_raw = gram
        diag = jnp.where(valid, jnp.diagonal(gram, axis1=-2, axis2=-1), 0.0)
        scale = jnp.maximum(jnp.max(diag, axis=-1), jnp.finfo(dtype).tiny)
        mask2 = valid[..., :, None] & valid[..., None, :]
        # Invalid slots become identity rows (weight 0 after masking the right side).
        eye = jnp.eye(m, dtype=dtype)
        gram = (
            jnp.where(mask2, gram / scale[..., None, None], 0.0)
            + eye * jnp.where(valid, self.ridge, 1.0)[..., None, :]
        )
        # min ||R^T alpha|| s.t. sum(alpha) = 1  <=>  alpha = y / sum(y), G y = 1.
        y = jnp.where(valid, _spd_solve(gram, valid.astype(dtype)), 0.0)
        alpha = y / jnp.sum(y, axis=-1, keepdims=True)
        ok = jnp.all(jnp.isfinite(alpha), axis=-1) & (jnp.max(jnp.abs(alpha), axis=-1) < 1e8)
        safe_alpha = jnp.where(ok[..., None], alpha, onehot.astype(dtype))

        def mix(a):
            if x.ndim == 1:
                return safe_alpha @ a
            return sum(safe_alpha[..., i, None] * a[..., i, :] for i in range(m))

        mixed = mix(fs)
        if self.mixing != 1.0:
            mixed = self.mixing * mixed + (1 - self.mixing) * mix(fs - rs)
        return mixed, _AndersonMemory(
            fs, rs, gram_raw, jnp.where(ok[..., None], valid, onehot), best
        )


AdjointSolver = AbstractFixedPointSolver | lx.AbstractLinearSolver


def _ravel(x, batched: bool):
    """`(flat, unravel)`: one flat vector, or (`batched`) one flat row per problem."""
    if not batched:
        return ravel_pytree(x)
    _, unravel_row = ravel_pytree(jax.tree.map(lambda a: a[0], x))
    return jax.vmap(lambda r: ravel_pytree(r)[0])(x), jax.vmap(unravel_row)


def _run(solver: AbstractFixedPointSolver, fn, x0, batched: bool):
    return solver.run_rows(fn, x0) if batched else solver.run(fn, x0)


def _forward(fn, x0, solver: AbstractFixedPointSolver, throw: bool, batched: bool = False):
    flat_x0, unravel = _ravel(x0, batched)

    def flat_fn(x):
        return _ravel(fn(unravel(x)), batched)[0]

    value, result, stats = _run(solver, flat_fn, flat_x0, batched)
    if throw:
        value = result.error_if(value, result != RESULTS.successful)
    return unravel(value), result, stats


def _adjoint_solve(
    fn, value, cotangent, solver: AdjointSolver, batched: bool = False
) -> FixedPointSolution:
    """Solve `(I - J^T) lambda = cotangent` at the fixed point `value` of `fn(x)` (for
    `batched` rows, each row's own system with a fixed-point solver)."""
    _, vjp_x = jax.vjp(fn, value)
    linear = isinstance(solver, lx.AbstractLinearSolver)
    rows = batched and not linear  # a lineax solver sees the batch as one system
    flat_g, unravel = _ravel(cotangent, rows)

    def jt(lam):
        return _ravel(vjp_x(unravel(lam))[0], rows)[0]

    if linear:
        struct = jax.ShapeDtypeStruct(flat_g.shape, flat_g.dtype)
        op = lx.FunctionLinearOperator(lambda lam: lam - jt(lam), struct)
        sol = lx.linear_solve(op, flat_g, solver=solver, throw=False)
        lam = sol.value
        res = _max_norm(lam - jt(lam) - flat_g)
        ok = (sol.result == lx.RESULTS.successful) & jnp.isfinite(res)
        result = RESULTS.where(ok, RESULTS.successful, RESULTS.linear_solve_failed)
        steps = jnp.asarray(sol.stats.get("num_steps", 0))
        return FixedPointSolution(unravel(lam), result, FixedPointStats(steps, res))
    lam, result, stats = _run(solver, lambda lam: jt(lam) + flat_g, flat_g, rows)
    return FixedPointSolution(unravel(lam), result, stats)


@eqx.filter_custom_vjp
def _solve(fn, x0, solver, adjoint_solver, throw, batched):
    return _forward(fn, x0, solver, throw, batched)


@_solve.def_fwd
def _solve_fwd(perturbed, fn, x0, solver, adjoint_solver, throw, batched):
    del perturbed
    out = _forward(fn, x0, solver, throw, batched)
    return out, (out[0], out[1])


def _where_leaves(tree, bad):
    return jtu.tree_map(
        lambda g: g if g is None else jnp.where(jnp.any(bad), jnp.nan, g),
        tree,
        is_leaf=lambda z: z is None,
    )


@_solve.def_bwd
def _solve_bwd(residuals, grad_obj, perturbed, fn, x0, solver, adjoint_solver, throw, batched):
    del x0
    value, forward_result = residuals
    g_value = jtu.tree_map(
        lambda g, v: jnp.zeros_like(v) if g is None else g,
        grad_obj[0],
        value,
        is_leaf=lambda z: z is None,
    )
    adj = _adjoint_solve(fn, value, g_value, adjoint_solver, batched)
    _, vjp_params = eqx.filter_vjp(lambda f: f(value), fn)
    (grads,) = vjp_params(adj.value)
    failed = adj.result != RESULTS.successful
    if throw:
        grads = jtu.tree_map(
            lambda g: g if g is None else adj.result.error_if(g, failed),
            grads,
            is_leaf=lambda z: z is None,
        )
    else:
        # A gradient at a point that is not a fixed point (or from a failed adjoint) is
        # never returned as a number.
        grads = _where_leaves(grads, failed | (forward_result != RESULTS.successful))
    return jtu.tree_map(
        lambda g, p: g if p else None, grads, perturbed, is_leaf=lambda z: z is None
    )


class _Closure(eqx.Module):
    """A closure-converted `fn(x)` evaluated from its jaxpr.

    Like calling equinox's closure-converted function, but the input check compares only
    shapes and dtypes: inside `jax.shard_map` the loop carries acquire a (manual-axis)
    sharding that the example input lacks, and the stricter check would reject them.
    """

    closed: Any

    def __call__(self, x):
        c = self.closed
        flat = jax.tree.leaves(x)
        expected = c.in_dynamic_struct[0]
        if len(flat) != len(expected) or any(
            jnp.shape(a) != e.shape or jnp.result_type(a) != e.dtype for a, e in zip(flat, expected)
        ):
            raise ValueError("internal error: fixed-point map called with a different structure")
        out = jax.core.eval_jaxpr(c.jaxpr, c.consts, *flat)
        return jax.tree.unflatten(c.out_dynamic_struct[1], out)


def _strip_weak_consts(closed):
    # Weakly typed closed-over tracers (a Python float under `jax.grad`) otherwise lose
    # their gradient across `filter_custom_vjp`; give each an explicit dtype.
    consts = getattr(closed, "consts", None)
    if not consts:
        return closed
    fixed = [
        jnp.asarray(c, dtype=jnp.result_type(c)) if eqx.is_array_like(c) else c for c in consts
    ]
    return eqx.tree_at(lambda c: c.consts, closed, fixed)


def _check_x0(x0) -> None:
    for a in jax.tree.leaves(x0):
        if not jnp.issubdtype(jnp.result_type(a), jnp.floating):
            raise ValueError(
                f"`x0` must hold real floating-point arrays, got dtype {jnp.result_type(a)}."
            )


def _closure_convert(fn, x0) -> _Closure:
    """Trace `fn` once at `x0`, check its output against `x0`, and hoist its closure."""
    try:
        closed = eqx.filter_closure_convert(lambda x: fn(x), x0)
    except Exception as e:  # pragma: no cover - message passthrough
        raise ValueError(f"`fn(x0, args)` failed to trace: {e}") from e
    out_leaves, out_tree = closed.out_dynamic_struct
    out_static = [s for s in closed.out_static[0] if s is not None]
    in_tree = jax.tree.structure(x0)
    if out_static or out_tree != in_tree:
        raise ValueError(
            "`fn(x, args)` must return a pytree of arrays with the same structure as `x0`; "
            f"got {out_tree} for `x0` of structure {in_tree}."
        )
    for a, b in zip(jax.tree.leaves(x0), out_leaves):
        if jnp.shape(a) != b.shape or jnp.result_type(a) != b.dtype:
            raise ValueError(
                "`fn(x, args)` must return arrays of the same shapes and dtypes as `x0`; "
                f"got {b.shape}/{b.dtype} for {jnp.shape(a)}/{jnp.result_type(a)}."
            )
    return _Closure(_strip_weak_consts(closed))


def _check_solvers(solver, adjoint_solver):
    if solver is None:
        solver = Anderson()
    if not isinstance(solver, AbstractFixedPointSolver):
        raise ValueError(f"`solver` must be a fixed-point solver, got {type(solver).__name__}.")
    if adjoint_solver is None:
        adjoint_solver = solver
    if not isinstance(adjoint_solver, AbstractFixedPointSolver | lx.AbstractLinearSolver):
        raise ValueError(
            "`adjoint_solver` must be a fixed-point solver or a lineax linear solver, got "
            f"{type(adjoint_solver).__name__}."
        )
    return solver, adjoint_solver


def fixed_point(
    fn: Callable[[PyTree[Array], Any], PyTree[Array]],
    x0: PyTree[Array],
    args: Any = None,
    *,
    solver: AbstractFixedPointSolver | None = None,
    adjoint_solver: AdjointSolver | None = None,
    throw: bool = True,
    batched: bool = False,
) -> FixedPointSolution:
    """Solve `x* = fn(x*, args)`, differentiable in `args` by implicit differentiation.

    Gradients never backpropagate through the iterations: the backward pass solves the
    adjoint system `(I - J^T) lambda = g` (J the Jacobian of `fn` in `x` at `x*`, applied
    only through vector-Jacobian products) and returns `lambda^T d fn / d args`, also with
    respect to arrays that `fn` closes over. If the adjoint solve fails, the gradient
    raises (`throw=True`) or is NaN (`throw=False`); so is the gradient of a sample whose
    forward solve failed. It is never a silent number.

    Works under `jax.jit` and `jax.vmap` (per-sample result codes and step counts).

    **Arguments:**

    - `fn`: the map, called as `fn(x, args)`, returning a pytree like `x0`.
    - `x0`: initial guess, a pytree of real floating arrays.
    - `args`: any pytree of extra arguments.
    - `solver`: [`neogrid_jax.Anderson`][] (default) or [`neogrid_jax.Picard`][].
    - `adjoint_solver`: the adjoint's solver: a fixed-point solver (default: `solver`),
        iterating `lambda = J^T lambda + g`, or a lineax linear solver for
        `(I - J^T) lambda = g` (e.g. `lineax.GMRES(rtol, atol)` for large or slowly
        contracting problems, `lineax.LU()` to factorise the materialised Jacobian).
    - `throw`: raise a runtime error (through `equinox.error_if`) when the forward solve
        fails. With `throw=False` inspect `solution.result` instead.
    - `batched`: `x0`'s leaves carry a leading axis of independent problems, and `fn`
        maps each row on its own (row `i` of `fn(x, args)` depends on row `i` of `x`
        only; `args` is passed whole). Each row has its own test, result code and step
        count, as under `jax.vmap` of an unbatched solve, and gives the same iterates up
        to round-off; but the rows share one loop (the solver's `run_rows`), which
        updates the solver's memory in place instead of selecting it row by row (see
        `benchmarks/closed_loop_rows.py`). The adjoint is batched the same way with a
        fixed-point `adjoint_solver` (a lineax solver sees one system). The gradient is
        NaN (or raises) as a whole if any row failed, forward or adjoint.

    **Returns:**

    A [`neogrid_jax.FixedPointSolution`][].

    **Raises:**

    `ValueError` at trace time if `fn` does not return a pytree like `x0`, `x0` is not
    real floating point, or a solver is of the wrong type.
    """
    solver, adjoint_solver = _check_solvers(solver, adjoint_solver)
    if not callable(fn):
        raise ValueError("`fn` must be callable as `fn(x, args)`.")
    # The fixed point does not depend on the initial guess: no gradient flows to `x0`.
    x0 = jax.lax.stop_gradient(jax.tree.map(jnp.asarray, x0))
    _check_x0(x0)
    if not isinstance(batched, bool):
        raise ValueError(f"`batched` must be True or False, got {batched!r}.")
    if batched:
        rows = {jnp.shape(a)[0] if jnp.ndim(a) else None for a in jax.tree.leaves(x0)}
        if len(rows) != 1 or None in rows:
            raise ValueError(
                "With `batched=True` every leaf of `x0` needs the same leading "
                f"(batch) axis; got leading sizes {sorted(map(str, rows))}."
            )
    closed = _closure_convert(lambda x: fn(x, args), x0)
    value, result, stats = _solve(closed, x0, solver, adjoint_solver, throw, batched)
    return FixedPointSolution(value, result, stats)


def fixed_point_rows(fn, x0, args, **kwargs) -> FixedPointSolution:
    """[`neogrid_jax.fixed_point`][]`(..., batched=True)` from one problem's map and
    start: `fn(x, args)` and `x0` are those of a single problem, every leaf of `args` has
    a leading axis of problems, and each row starts from `x0`. `kwargs` as for
    `fixed_point`."""
    b = jax.tree.leaves(args)[0].shape[0]
    rows = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), x0)
    return fixed_point(jax.vmap(fn), rows, args, batched=True, **kwargs)


def fixed_point_vjp(
    fn: Callable[[PyTree[Array], Any], PyTree[Array]],
    value: PyTree[Array],
    args: Any,
    cotangent: PyTree[Array],
    *,
    solver: AdjointSolver | None = None,
) -> tuple[Any, FixedPointSolution]:
    """The adjoint solve used by [`neogrid_jax.fixed_point`][]'s backward pass, exposed.

    Use it to inspect the adjoint's convergence (its result code and stats), which a
    `jax.grad` call cannot return.

    **Arguments:**

    - `fn`: the map, as for `fixed_point`.
    - `value`: the fixed point `x*`.
    - `args`: the arguments of `fn`.
    - `cotangent`: `dL/dx*`, a pytree like `value`.
    - `solver`: the adjoint solver (default [`neogrid_jax.Anderson`][]; or a lineax solver).

    **Returns:**

    `(grad_args, adjoint_solution)`: the gradient with respect to `args`, and the
    [`neogrid_jax.FixedPointSolution`][] of the adjoint vector `lambda`.
    """
    _, solver = _check_solvers(Anderson(), Anderson() if solver is None else solver)
    adj = _adjoint_solve(lambda x: fn(x, args), value, cotangent, solver)
    _, vjp_args = eqx.filter_vjp(lambda a: fn(value, a), args)
    (grads,) = vjp_args(adj.value)
    return grads, adj
