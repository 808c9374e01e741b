"""Fixed-point solvers with implicit (adjoint) differentiation.

`fixed_point(fn, x0, args)` solves `x* = fn(x*, args)`. The forward solve runs under
`lax.while_loop` and keeps none of its iterations; the backward pass solves the adjoint
fixed point `lambda = J^T lambda + g` (with `J = d fn / d x` at `x*`) using vector-Jacobian
products only, then returns `lambda^T d fn / d args`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.lax as lax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int, PyTree


class RESULTS(eqx.Enumeration):
    """Result codes of [`neogrid_jax.fixed_point`][]."""

    successful = ""
    max_steps_reached = (
        "The fixed-point solver reached `max_steps` without meeting its tolerance. "
        "The map may not be a contraction; try more steps, damping, or `throw=False` "
        "to inspect `solution.result` per sample."
    )
    nonfinite = "The fixed-point iteration produced a non-finite (NaN or inf) value."


class FixedPointStats(eqx.Module):
    """Statistics of one solve (forward or adjoint).

    **Fields:**

    - `steps`: number of evaluations of the map.
    - `residual`: final `max |fn(x) - x|`.
    """

    steps: Int[Array, "*batch"]
    residual: Float[Array, "*batch"]


class FixedPointSolution(eqx.Module):
    """The output of [`neogrid_jax.fixed_point`][].

    **Fields:**

    - `value`: the fixed point (same pytree structure as `x0`).
    - `result`: a [`neogrid_jax.RESULTS`][] code, per sample under `vmap`.
    - `stats`: a [`neogrid_jax.FixedPointStats`][] of the forward solve.
    """

    value: PyTree[Array]
    result: RESULTS
    stats: FixedPointStats


def _inf_norm(x: Array) -> Array:
    return jnp.max(jnp.abs(x)) if x.size > 0 else jnp.zeros((), x.dtype)


def _result_code(converged: Array, nonfinite: Array) -> RESULTS:
    return RESULTS.where(
        converged,
        RESULTS.successful,
        RESULTS.where(nonfinite, RESULTS.nonfinite, RESULTS.max_steps_reached),
    )


class AbstractFixedPointSolver(eqx.Module):
    """Base class of the fixed-point solvers. A solver holds hyperparameters only.

    Convergence test: `max |fn(x) - x| <= atol + rtol * max |fn(x)|`.
    """

    rtol: eqx.AbstractVar[float]
    atol: eqx.AbstractVar[float]
    max_steps: eqx.AbstractVar[int]

    @abc.abstractmethod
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

    def _tolerance(self, f: Array) -> Array:
        return self.atol + self.rtol * _inf_norm(f)


class Picard(AbstractFixedPointSolver):
    """Damped Picard iteration `x <- (1 - damping) x + damping fn(x)`.

    **Arguments:**

    - `damping`: in (0, 1]; 1 is the plain iteration.
    - `rtol`, `atol`: tolerances of the convergence test.
    - `max_steps`: maximum number of evaluations of the map.
    """

    damping: float = 1.0
    rtol: float = 1e-10
    atol: float = 1e-12
    max_steps: int = 2000

    def __check_init__(self):
        if not (0.0 < self.damping <= 1.0):
            raise ValueError(f"`damping` must lie in (0, 1], got {self.damping}.")
        if self.max_steps < 1:
            raise ValueError(f"`max_steps` must be at least 1, got {self.max_steps}.")

    def run(self, fn, x0):
        dtype = x0.dtype

        def cond(carry):
            k, _, _, converged, nonfinite = carry
            return (k < self.max_steps) & ~converged & ~nonfinite

        def body(carry):
            k, x, _, _, _ = carry
            f = fn(x)
            res = _inf_norm(f - x)
            converged = res <= self._tolerance(f)
            nonfinite = ~jnp.isfinite(res)
            damped = x + self.damping * (f - x)
            return k + 1, jnp.where(converged, f, damped), res, converged, nonfinite

        init = (
            jnp.array(0),
            x0,
            jnp.array(jnp.inf, dtype),
            jnp.array(False),
            jnp.array(False),
        )
        k, x, res, converged, nonfinite = lax.while_loop(cond, body, init)
        return x, _result_code(converged, nonfinite), FixedPointStats(k, res)


def _spd_solve(a: Array, b: Array) -> Array:
    """Solve a small SPD system by an unrolled Cholesky factorisation.

    Unrolled (the size is static and small), so that under `vmap` it is plain vectorised
    arithmetic rather than a batched LAPACK call. A non-positive pivot yields NaN, which
    the caller treats as an ill-conditioned system.
    """
    m = a.shape[0]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        d = a[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(jnp.where(d > 0, d, jnp.nan))
        for i in range(j + 1, m):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    z = []
    for i in range(m):
        z.append((b[i] - sum(low[i][k] * z[k] for k in range(i))) / low[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (z[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return jnp.stack(x)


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
    - `rtol`, `atol`, `max_steps`: as for [`neogrid_jax.Picard`][].
    """

    history: int = 5
    mixing: float = 1.0
    ridge: float = 1e-10
    restart_factor: float = 10.0
    rtol: float = 1e-10
    atol: float = 1e-12
    max_steps: int = 500

    def __check_init__(self):
        if self.history < 1:
            raise ValueError(f"`history` must be at least 1, got {self.history}.")
        if not (0.0 < self.mixing <= 1.0):
            raise ValueError(f"`mixing` must lie in (0, 1], got {self.mixing}.")
        if self.ridge < 0:
            raise ValueError(f"`ridge` must be non-negative, got {self.ridge}.")
        if self.max_steps < 1:
            raise ValueError(f"`max_steps` must be at least 1, got {self.max_steps}.")

    def run(self, fn, x0):
        m = self.history
        n = x0.shape[0]
        dtype = x0.dtype
        eye = jnp.eye(m, dtype=dtype)

        def cond(carry):
            k, *_, converged, nonfinite = carry
            return (k < self.max_steps) & ~converged & ~nonfinite

        def body(carry):
            k, x, xs, fs, valid, best, _, _, _ = carry
            f = fn(x)
            res = _inf_norm(f - x)
            converged = res <= self._tolerance(f)
            nonfinite = ~jnp.isfinite(res)
            slot = k % m
            onehot = jnp.arange(m) == slot
            grew = res > self.restart_factor * best
            valid = jnp.where(grew, onehot, valid | onehot)
            best = jnp.where(grew, res, jnp.minimum(best, res))
            xs = xs.at[slot].set(x)
            fs = fs.at[slot].set(f)
            rs = jnp.where(valid[:, None], fs - xs, 0.0)
            gram = rs @ rs.T
            scale = jnp.maximum(jnp.max(jnp.diag(gram)), jnp.finfo(dtype).tiny)
            mask2 = valid[:, None] & valid[None, :]
            # Invalid slots become identity rows (weight 0 after masking the right side).
            gram = jnp.where(mask2, gram / scale, 0.0) + eye * jnp.where(valid, self.ridge, 1.0)
            # min ||R^T alpha|| s.t. sum(alpha) = 1  <=>  alpha = y / sum(y), G y = 1.
            y = _spd_solve(gram, valid.astype(dtype))
            alpha = jnp.where(valid, y, 0.0) / jnp.sum(jnp.where(valid, y, 0.0))
            ok = jnp.all(jnp.isfinite(alpha)) & (jnp.max(jnp.abs(alpha)) < 1e8)
            safe_alpha = jnp.where(ok, alpha, onehot.astype(dtype))
            mixed = self.mixing * (safe_alpha @ fs) + (1 - self.mixing) * (safe_alpha @ xs)
            valid = jnp.where(ok, valid, onehot)
            x_next = jnp.where(converged, f, mixed)
            return k + 1, x_next, xs, fs, valid, best, res, converged, nonfinite

        init = (
            jnp.array(0),
            x0,
            jnp.zeros((m, n), dtype),
            jnp.zeros((m, n), dtype),
            jnp.zeros((m,), bool),
            jnp.array(jnp.inf, dtype),
            jnp.array(jnp.inf, dtype),
            jnp.array(False),
            jnp.array(False),
        )
        k, x, *_, res, converged, nonfinite = lax.while_loop(cond, body, init)
        return x, _result_code(converged, nonfinite), FixedPointStats(k, res)


def _forward(fn, x0, solver: AbstractFixedPointSolver, throw: bool):
    flat_x0, unravel = ravel_pytree(x0)

    def flat_fn(x):
        return ravel_pytree(fn(unravel(x)))[0]

    value, result, stats = solver.run(flat_fn, flat_x0)
    if throw:
        value = result.error_if(value, result != RESULTS.successful)
    return unravel(value), result, stats


def _adjoint(fn, value, cotangent, solver: AbstractFixedPointSolver):
    """Solve lambda = J^T lambda + cotangent at the fixed point; return the VJP wrt `fn`.

    `fn` is a closure-converted map `x -> fn(x)` whose closed-over arrays are its leaves.
    """
    _, vjp_x = jax.vjp(fn, value)
    flat_g, unravel = ravel_pytree(cotangent)

    def adjoint_map(lam):
        return ravel_pytree(vjp_x(unravel(lam))[0])[0] + flat_g

    lam, result, stats = solver.run(adjoint_map, flat_g)
    lam = unravel(lam)
    _, vjp_params = eqx.filter_vjp(lambda f: f(value), fn)
    (grads,) = vjp_params(lam)
    return grads, FixedPointSolution(lam, result, stats)


@eqx.filter_custom_vjp
def _solve(fn, x0, solver, adjoint_solver, throw):
    return _forward(fn, x0, solver, throw)


@_solve.def_fwd
def _solve_fwd(perturbed, fn, x0, solver, adjoint_solver, throw):
    del perturbed
    out = _forward(fn, x0, solver, throw)
    return out, out[0]


@_solve.def_bwd
def _solve_bwd(residuals, grad_obj, perturbed, fn, x0, solver, adjoint_solver, throw):
    del x0
    value = residuals
    g_value = grad_obj[0]
    g_value = jax.tree.map(
        lambda g, v: jnp.zeros_like(v) if g is None else g,
        g_value,
        value,
        is_leaf=lambda z: z is None,
    )
    grads, adj = _adjoint(fn, value, g_value, adjoint_solver)
    failed = adj.result != RESULTS.successful
    if throw:
        grads = jax.tree.map(
            lambda g: g if g is None else adj.result.error_if(g, failed),
            grads,
            is_leaf=lambda z: z is None,
        )
    else:
        grads = jax.tree.map(
            lambda g: g if g is None else jnp.where(failed, jnp.nan, g),
            grads,
            is_leaf=lambda z: z is None,
        )
    grads = jax.tree.map(
        lambda g, p: g if p else None,
        grads,
        perturbed,
        is_leaf=lambda z: z is None,
    )
    return grads


def _check_structure(fn, x0, args) -> None:
    try:
        out = jax.eval_shape(fn, x0, args)
    except Exception as e:  # pragma: no cover - message passthrough
        raise ValueError(f"`fn(x0, args)` failed to trace: {e}") from e
    in_struct = jax.tree.structure(x0)
    out_struct = jax.tree.structure(out)
    if in_struct != out_struct:
        raise ValueError(
            "`fn(x, args)` must return a pytree with the same structure as `x0`; got "
            f"{out_struct} for `x0` of structure {in_struct}."
        )
    for a, b in zip(jax.tree.leaves(x0), jax.tree.leaves(out)):
        if jnp.shape(a) != b.shape or jnp.result_type(a) != b.dtype:
            raise ValueError(
                "`fn(x, args)` must return arrays of the same shapes and dtypes as `x0`; "
                f"got {b.shape}/{b.dtype} for {jnp.shape(a)}/{jnp.result_type(a)}."
            )
    for a in jax.tree.leaves(x0):
        if not jnp.issubdtype(jnp.result_type(a), jnp.floating):
            raise ValueError(
                f"`x0` must hold real floating-point arrays, got dtype {jnp.result_type(a)}."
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
        if not hasattr(c, "jaxpr"):  # nothing was closed over
            return c.fn(x)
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


def _closure_convert(fn, x0):
    return _Closure(_strip_weak_consts(eqx.filter_closure_convert(fn, x0)))


def fixed_point(
    fn: Callable[[PyTree[Array], Any], PyTree[Array]],
    x0: PyTree[Array],
    args: Any = None,
    *,
    solver: AbstractFixedPointSolver | None = None,
    adjoint_solver: AbstractFixedPointSolver | None = None,
    throw: bool = True,
) -> FixedPointSolution:
    """Solve `x* = fn(x*, args)`, differentiable in `args` by implicit differentiation.

    Gradients never backpropagate through the iterations: the backward pass solves the
    adjoint fixed point `lambda = J^T lambda + g` (J the Jacobian of `fn` in `x` at `x*`,
    applied only through vector-Jacobian products) and returns `lambda^T d fn / d args`,
    also with respect to arrays that `fn` closes over. If the adjoint solve fails, the
    gradient raises (`throw=True`) or is NaN (`throw=False`); it is never a silent number.

    Works under `jax.jit` and `jax.vmap` (per-sample result codes and step counts).

    **Arguments:**

    - `fn`: the map, called as `fn(x, args)`, returning a pytree like `x0`.
    - `x0`: initial guess, a pytree of real floating arrays.
    - `args`: any pytree of extra arguments.
    - `solver`: [`neogrid_jax.Anderson`][] (default) or [`neogrid_jax.Picard`][].
    - `adjoint_solver`: solver of the adjoint fixed point; defaults to `solver`.
    - `throw`: raise a runtime error (through `equinox.error_if`) when the forward solve
        fails. With `throw=False` inspect `solution.result` instead.

    **Returns:**

    A [`neogrid_jax.FixedPointSolution`][].
    """
    if solver is None:
        solver = Anderson()
    if not isinstance(solver, AbstractFixedPointSolver):
        raise ValueError(f"`solver` must be a fixed-point solver, got {type(solver).__name__}.")
    if adjoint_solver is None:
        adjoint_solver = solver
    if not isinstance(adjoint_solver, AbstractFixedPointSolver):
        raise ValueError(
            f"`adjoint_solver` must be a fixed-point solver, got {type(adjoint_solver).__name__}."
        )
    if not callable(fn):
        raise ValueError("`fn` must be callable as `fn(x, args)`.")
    # The fixed point does not depend on the initial guess: no gradient flows to `x0`.
    x0 = jax.lax.stop_gradient(jax.tree.map(jnp.asarray, x0))
    _check_structure(fn, x0, args)
    closed = _closure_convert(lambda x: fn(x, args), x0)
    value, result, stats = _solve(closed, x0, solver, adjoint_solver, throw)
    return FixedPointSolution(value, result, stats)


def fixed_point_vjp(
    fn: Callable[[PyTree[Array], Any], PyTree[Array]],
    value: PyTree[Array],
    args: Any,
    cotangent: PyTree[Array],
    *,
    solver: AbstractFixedPointSolver | None = None,
) -> tuple[Any, FixedPointSolution]:
    """The adjoint solve used by [`neogrid_jax.fixed_point`][]'s backward pass, exposed.

    Use it to inspect the adjoint's convergence (its result code and stats), which a
    `jax.grad` call cannot return.

    **Arguments:**

    - `fn`: the map, as for `fixed_point`.
    - `value`: the fixed point `x*`.
    - `args`: the arguments of `fn`.
    - `cotangent`: `dL/dx*`, a pytree like `value`.
    - `solver`: the adjoint solver (default [`neogrid_jax.Anderson`][]).

    **Returns:**

    `(grad_args, adjoint_solution)`: the gradient with respect to `args`, and the
    [`neogrid_jax.FixedPointSolution`][] of the adjoint vector `lambda`.
    """
    if solver is None:
        solver = Anderson()
    _, vjp_args = eqx.filter_vjp(lambda a: fn(value, a), args)
    flat_lam_fn = eqx.filter_closure_convert(lambda x: fn(x, args), value)
    _, adj = _adjoint(flat_lam_fn, value, cotangent, solver)
    (grads,) = vjp_args(adj.value)
    return grads, adj
