"""Volt-var control: closed-loop equilibria, DEQ / unrolled training, evaluation."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ._checks import check_pq, check_tol
from ._data import Scenarios
from ._errors import SolveError, renamed
from ._fixed_point import (
    RESULTS,
    AbstractFixedPointSolver,
    Anderson,
    ResultCoded,
    fixed_point,
    fixed_point_rows,
    results_where,
)
from ._grids.base import AbstractFeeder
from ._grids.pandapower_control import _absolute_der_controller
from ._metrics import Table, deviation_table
from ._powerflow.base import ExactPowerFlow, exact_power_flow, power_flow_map
from ._profiles import Profiles
from ._progress import progress_bar
from ._rules import (
    DELTA_MAX,
    RAMP_MIN,
    SIGMA_MAX,
    V_REF_BOUNDS,
    VoltVarRule,
    check_rule,
    ieee1547_default,
    project_rule,
    stability_row_sums,
)
from ._sharding import (
    chunked,
    default_chunk,
    feeder_rows,
    resolve_mesh,
    sharded_mean,
    top_level_blocks,
)
from ._surrogates import der_response

CLOSED_LOOP_SOLVER = Anderson(history=3, rtol=1e-10, atol=1e-12, max_steps=300)


class ClosedLoopSolution(ResultCoded, eqx.Module):
    """Closed-loop equilibrium `v* = f(p, q - g(v*)|_D)`.

    **Fields:** `v` (p.u.), `q_g` (DER var injections, MVAr), `result` (a
    [`neogrid_jax.RESULTS`][] code per scenario), `steps` (evaluations of the loop map).
    """

    v: Float[Array, "*batch n"]
    q_g: Float[Array, "*batch d"]
    result: RESULTS
    steps: Int[Array, "*batch"]


def tool_solution(v, q_g, converged, steps) -> ClosedLoopSolution:
    """A [`neogrid_jax.ClosedLoopSolution`][] of an outside tool's control loop (OpenDSS,
    pandapower), from its voltages `v` (p.u.), vars `q_g` (MVAr), `converged` flags and
    iteration counts `steps`, one scenario (`converged` a bool) or a batch (one flag per
    row): `result` `successful` where the tool's loop settled, `max_steps_reached` where
    not."""
    ok = jnp.asarray(np.asarray(converged, bool))

    def code(good):
        return RESULTS.where(good, RESULTS.successful, RESULTS.max_steps_reached)

    result = jax.vmap(code)(ok) if ok.ndim else code(ok)
    return ClosedLoopSolution(
        jnp.asarray(np.asarray(v)),
        jnp.asarray(np.asarray(q_g)),
        result,
        jnp.asarray(np.asarray(steps), jnp.int32),
    )


def _is_exact(model) -> bool:
    if isinstance(model, str):
        if model != "ac":
            raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
        return True
    if isinstance(model, ExactPowerFlow):
        return True
    if not callable(model):
        raise ValueError("`model` must be callable as `model(p, q) -> v`, or 'ac'.")
    return False


def _check_rule_feeder(rule: VoltVarRule, feeder: AbstractFeeder):
    if not isinstance(rule, VoltVarRule):
        raise ValueError(f"`rule` must be a VoltVarRule, got {type(rule).__name__}.")
    if rule.n_der != feeder.n_der:
        raise ValueError(f"The rule has {rule.n_der} DERs but the feeder has {feeder.n_der}.")


class _Loop(NamedTuple):
    """A closed loop's fixed-point map: `args = prepare(rule, p, q, scale)` once per
    scenario, then `fn(x, args)` on the iterate from `start()`; `volts(x, args)` is |V|
    per bus and `check(result, x)` the solve's result there. `ahead` is 1 where
    `volts(x_k, args)` is already the next iterate's voltages (the surrogates'), 0 where it
    is the iterate's own."""

    prepare: Callable
    fn: Callable
    start: Callable
    volts: Callable
    check: Callable
    ahead: int


def _loop(model, feeder: AbstractFeeder) -> _Loop:
    """The closed-loop map of `model` on `feeder`.

    With a surrogate the iterate is the voltage vector at the DER buses and one step
    evaluates the model there (`der_response`: a `d x d` product for the affine models
    instead of the whole `N x N` model); the other buses' voltages follow from the
    equilibrium in one full evaluation. With the exact power flow the iterate is the power
    flow's own (complex voltages as a real vector) and one step is a single power-flow step
    at the rule's current injections (the feeder kind's [`power_flow_map`][]): the loop
    and the power flow converge together, to the same equilibrium as a power flow solved
    to convergence inside every loop step, at a fraction of the cost.
    """
    der = feeder.der_buses
    if _is_exact(model):
        pmap = power_flow_map(feeder)

        def fn(x, args):
            rule, p, q, scale = args
            return pmap.step(x, p, q.at[der].add(-rule(pmap.volts(x)[der])), scale)

        return _Loop(
            lambda *args: args, fn, pmap.start, lambda x, args: pmap.volts(x), pmap.result, 0
        )

    prepare_state, step = der_response(model, der)

    def prepare(rule, p, q, scale):
        return rule, prepare_state(p, q), p, q

    def fn_model(z, args):
        rule, state, _, _ = args
        return step(state, -rule(z))

    def volts(z, args):
        rule, _, p, q = args
        return model(p, q.at[der].add(-rule(z)))

    return _Loop(
        prepare, fn_model, lambda: jnp.ones(der.shape[0]), volts, lambda result, v: result, 1
    )


def _equilibria(
    model, feeder, rule, p, q, solver, throw, chunk_size, scale=None, *, rows: bool = False
):
    """Closed-loop equilibria of `(N,)` or `(B, N)` scenarios, on this device: with `rows`
    the `B` scenarios in one batched solve (`fixed_point`'s `batched`), else in
    chunks of `chunk_size`, each a `vmap` of one scenario's solve."""
    loop = _loop(model, feeder)

    def finish(v, result):
        bad = (result == RESULTS.successful) & ~jnp.all(jnp.isfinite(v), axis=-1)
        return results_where(bad, RESULTS.nonfinite, result)

    def one(p1, q1, s1=None):
        x0 = loop.start().astype(p1.dtype)
        args = loop.prepare(rule, p1, q1, s1)
        sol = fixed_point(loop.fn, x0, args, solver=solver, throw=throw)
        v = loop.volts(sol.value, args)
        return v, finish(v, loop.check(sol.result, sol.value)), sol.stats.steps

    def batch(pb, qb, sb=None):
        args = jax.vmap(loop.prepare, in_axes=(None, 0, 0, None if sb is None else 0))(
            rule, pb, qb, sb
        )
        sol = fixed_point_rows(
            loop.fn, loop.start().astype(pb.dtype), args, solver=solver, throw=throw
        )
        v = jax.vmap(loop.volts)(sol.value, args)
        return v, finish(v, jax.vmap(loop.check)(sol.result, sol.value)), sol.stats.steps

    if p.ndim == 1:
        return one(p, q, scale)
    if rows:
        return batch(p, q, scale)
    batched = (p, q) if scale is None else (p, q, scale)
    return jax.lax.map(lambda xs: one(*xs), batched, batch_size=min(chunk_size, p.shape[0]))


def _check_solver_precision(solver, dtype) -> None:
    """A `ValueError` up front where the solver's relative tolerance cannot be met in
    `dtype` (float32 without `jax_enable_x64`: the default `rtol` of 1e-10 is below its
    resolution, and the loop would run into `max_steps` as if it were no contraction)."""
    rtol = getattr(solver, "rtol", None)
    if isinstance(rtol, int | float) and rtol > 0:
        check_tol(float(rtol), dtype, "solver.rtol")


@top_level_blocks(("p", "q", "load_scale"), feeder_rows(256))
@eqx.filter_jit
def closed_loop(
    model,
    feeder: AbstractFeeder,
    rule: VoltVarRule,
    p: Float[Array, "*batch n"],
    q: Float[Array, "*batch n"],
    *,
    solver: AbstractFixedPointSolver | None = None,
    throw: bool = True,
    chunk_size: int | None = None,
    mesh: Mesh | None = None,
    load_scale: Float[Array, "*batch l"] | None = None,
) -> ClosedLoopSolution:
    """The closed-loop equilibrium of the volt-var rule with model `f`.

    Solves `v* = f(p, q - g(v*)|_D)` with [`neogrid_jax.fixed_point`][] (Anderson by
    default, history 3); differentiable in the rule (and model) parameters by the implicit
    adjoint. With `model="ac"` the exact power flow and the loop are solved as one fixed
    point (one power-flow sweep per step; see the docs' concepts page).

    **Arguments:**

    - `model`: a surrogate `model(p, q) -> v`, or `"ac"` (or an
        [`neogrid_jax.ExactPowerFlow`][]) for the exact AC power flow.
    - `feeder`: the feeder (DER buses).
    - `rule`: the [`neogrid_jax.VoltVarRule`][].
    - `p`, `q`: net loads (MW / MVAr), `(N,)` or `(B, N)`.
    - `solver`: the fixed-point solver.
    - `throw`: raise if an equilibrium is not found; with `throw=False` read `result`.
    - `chunk_size`: scenarios solved together, as the rows of one batched fixed point
        ([`neogrid_jax.fixed_point`][]'s `batched`); each scenario stops on its own test
        and the chunk when all its scenarios are done. Default: 256 per device, fewer on
        feeders of more than 256 buses so that a chunk stays in the CPU caches (65,536
        bus-scenarios, at least 4, per host: `k` CPU devices of this process in the mesh
        each take a `k`-th). The result depends on it only to round-off.
        Called from the top level with concrete `(B, N)` arrays, the batch runs in
        blocks of 16 chunks per device, one compiled call each: a new batch size does
        not compile again.
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device).
    - `load_scale`: with `model="ac"` on a feeder with its own load elements (a
        multiphase feeder: its OpenDSS loads, with their voltage models), one multiplier
        per load element, `(L,)` or `(B, L)` (default 1): a load shape's value at each
        step. `p`, `q` stay the per-port net loads at nominal voltage, the elements'
        change `(scale - 1) S0` counted in them (as in
        [`neogrid_jax.profiles_from_opendss`][]), so that a surrogate sees the same
        vectors.

    **Returns:**

    A [`neogrid_jax.ClosedLoopSolution`][].

    **Raises:**

    `ValueError` for a rule of another size, loads of the wrong shape, an unknown model,
    a solver whose `rtol` the loads' precision cannot resolve (float32 without
    `jax_enable_x64` and the default solver: enable x64, or give a looser solver), or a
    `load_scale` of the wrong shape, with a surrogate, or on a feeder whose loads are `p`,
    `q` themselves.
    """
    exact = _is_exact(model)
    _check_rule_feeder(rule, feeder)
    p, q = check_pq(p, q, feeder.n_bus)
    solver = CLOSED_LOOP_SOLVER if solver is None else solver
    _check_solver_precision(solver, p.dtype)
    if load_scale is not None:
        n_scale = power_flow_map(feeder).n_scale if exact else 0
        if not n_scale:
            raise ValueError(
                "`load_scale` needs model='ac' on a feeder with its own load "
                "elements (a multiphase feeder); here the loads are `p`, `q`."
            )
        load_scale = jnp.asarray(load_scale, p.dtype)
        if load_scale.shape != p.shape[:-1] + (n_scale,):
            raise ValueError(
                f"`load_scale` must have shape {p.shape[:-1] + (n_scale,)} (one "
                f"per load element and scenario), got {load_scale.shape}."
            )

    chunk_size = default_chunk(chunk_size, feeder.n_bus, 256, mesh)

    # The model, feeder and rule enter each device's part as replicated inputs (a model
    # trained on the mesh carries its sharding, which a closure would keep).
    arrays, static = eqx.partition((model, feeder, rule), eqx.is_array)

    def chunk(shared, pp, qq, ss=None):
        m, f, r = eqx.combine(shared, static)
        return _equilibria(m, f, r, pp, qq, solver, throw, chunk_size, ss, rows=True)

    if p.ndim == 2:
        extra = () if load_scale is None else (load_scale,)
        v, result, steps = chunked(chunk, mesh, chunk_size, p, q, *extra, rows=True, shared=arrays)
    else:
        v, result, steps = chunk(arrays, p, q, load_scale)
    return ClosedLoopSolution(v, rule(v[..., feeder.der_buses]), result, steps)


def unrolled_loop(
    model, feeder: AbstractFeeder, rule: VoltVarRule, p, q, steps: int, load_scale=None
):
    """`steps` iterations of the closed loop from a flat start (the RNN-style baseline).

    With `model="ac"` each iteration is one power-flow sweep of the joint iteration that
    [`neogrid_jax.closed_loop`][] solves to convergence (`load_scale` as there).
    """
    if int(steps) != steps or steps < 1:
        raise ValueError(f"`steps` must be a positive integer, got {steps}.")
    loop = _loop(model, feeder)

    def one(p1, q1, s1=None):
        args = loop.prepare(rule, p1, q1, s1)

        def body(x, _):
            return loop.fn(x, args), None

        x0 = loop.start().astype(p1.dtype)
        x, _ = jax.lax.scan(body, x0, None, length=steps - loop.ahead)
        return loop.volts(x, args)

    if jnp.ndim(p) == 2:
        return jax.vmap(one)(p, q) if load_scale is None else jax.vmap(one)(p, q, load_scale)
    return one(p, q, load_scale)


def _scenario_losses(model, feeder, rule, p, q, gradient, unroll_steps, solver, scale=None):
    if gradient == "deq":
        v, _, _ = _equilibria(model, feeder, rule, p, q, solver, True, p.shape[0], scale)
    elif gradient == "unroll":
        v = unrolled_loop(model, feeder, rule, p, q, unroll_steps, scale)
    else:
        raise ValueError(f"`gradient` must be 'deq' or 'unroll', got {gradient!r}.")
    return jnp.sum((v - 1.0) ** 2, axis=-1)


def vvc_loss(
    model,
    feeder,
    rule,
    p,
    q,
    *,
    gradient="deq",
    unroll_steps=50,
    solver=None,
    mesh=None,
    load_scale=None,
    method=None,
):
    """Mean over scenarios of `||v* - 1||^2` (the paper's DEQ loss).

    **Arguments:**

    - `model`, `feeder`, `rule`, `p`, `q`, `solver`: as in [`neogrid_jax.closed_loop`][].
    - `gradient`: how the loss is differentiated: `"deq"` (at the equilibrium, by the
        implicit adjoint) or `"unroll"` (through `unroll_steps` closed-loop iterations
        from a flat start). `method` is its deprecated old name.
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device); per-device sums are all-reduced.

    **Returns:**

    A scalar.
    """
    gradient = renamed(gradient, method, "vvc_loss(method=...)", "vvc_loss(gradient=...)", "deq")
    exact = _is_exact(model)
    p, q = check_pq(p, q, feeder.n_bus)
    solver = CLOSED_LOOP_SOLVER if solver is None else solver
    scale = None if (load_scale is None or not exact) else jnp.asarray(load_scale, p.dtype)
    if p.ndim != 2:
        return jnp.mean(
            _scenario_losses(model, feeder, rule, p, q, gradient, unroll_steps, solver, scale)
        )

    # The model and feeder are replicated parameters with the rule (see `closed_loop`).
    arrays, static = eqx.partition((model, feeder), eqx.is_array)

    def losses(params, pp, qq, ss=None):
        r, shared = params
        m, f = eqx.combine(shared, static)
        return _scenario_losses(m, f, r, pp, qq, gradient, unroll_steps, solver, ss)

    extra = () if scale is None else (scale,)
    return sharded_mean(losses, resolve_mesh(mesh), (rule, arrays), p, q, *extra)


def _scenarios(scenarios):
    """`(p, q, load_scale)` of anything [`neogrid_jax.Scenarios.of`][] takes, checked
    (`load_scale` `None` unless given)."""
    s = Scenarios.of(scenarios)
    p, q, scale = jnp.asarray(s.p), jnp.asarray(s.q), s.load_scale
    if p.ndim != 2 or p.shape != q.shape or p.shape[0] == 0:
        raise ValueError(
            f"`scenarios` must hold (B, N) arrays with B >= 1; got {p.shape}, {q.shape}."
        )
    if not (bool(jnp.all(jnp.isfinite(p))) and bool(jnp.all(jnp.isfinite(q)))):
        raise ValueError("`scenarios` contain NaN or infinite loads.")
    if scale is not None:
        scale = jnp.asarray(scale, p.dtype)
        if scale.ndim != 2 or scale.shape[0] != p.shape[0]:
            raise ValueError(
                f"`scenarios`' load_scale must be (B, L) with B = {p.shape[0]}, got {scale.shape}."
            )
    return p, q, scale


def active_constraints(
    rule: VoltVarRule,
    feeder: AbstractFeeder,
    eps: float = 0.1,
    atol: float = 1e-9,
    *,
    slack: float | None = None,
    tol: float | None = None,
) -> dict[str, int]:
    """How many DERs of `rule` sit on each kind of bound of the feasible set (within
    `atol`; `slack` and `tol` are its deprecated old names).

    **Returns:**

    A dict: `v_ref` (at 0.95 or 1.05), `delta` (at 0 or 0.03), `sigma` (at `delta + 0.02`
    or 0.18), `q_bar` (at 0 or `q_hat`), `stability` (on `q_bar = c_i (sigma - delta)`).
    """
    atol = renamed(
        atol, slack, "active_constraints(slack=...)", "active_constraints(atol=...)", 1e-9
    )
    tol = renamed(atol, tol, "active_constraints(tol=...)", "active_constraints(atol=...)", 1e-9)
    r = jax.tree.map(np.asarray, rule)
    stab = np.asarray(rule.alpha * stability_row_sums(feeder))
    act = dict(
        v_ref=(np.abs(r.v_ref - V_REF_BOUNDS[0]) < tol) | (np.abs(r.v_ref - V_REF_BOUNDS[1]) < tol),
        delta=(r.delta < tol) | (np.abs(r.delta - DELTA_MAX) < tol),
        sigma=(np.abs(r.sigma - r.delta - RAMP_MIN) < tol) | (np.abs(r.sigma - SIGMA_MAX) < tol),
        q_bar=(r.q_bar < tol) | (np.abs(r.q_bar - np.asarray(feeder.q_hat)) < tol),
        stability=np.abs(stab - (1 - eps)) < 1e-7,
    )
    return {k: int(v.sum()) for k, v in act.items()}


# One compiled step for every call with the same shapes and settings: the model, feeder,
# rule, optimiser state, batch and learning rate are arguments, not captured constants (a
# whole grid's affine model is a (N, N) array, which XLA would otherwise fold slices of at
# compile time, and a step defined per call would be traced and compiled per call). The
# projection after the step is a compiled call of its own, which every surrogate kind on
# the feeder shares: inside the step it added about a third to the step's compile time,
# once per kind, for the same numbers (the trained rules are the same to the bit).
@eqx.filter_jit
def _train_step(
    model, feeder, rule, state, p, q, s, learning_rate, *, gradient, unroll_steps, solver, mesh
):
    def loss(r):
        return vvc_loss(
            model,
            feeder,
            r,
            p,
            q,
            gradient=gradient,
            unroll_steps=unroll_steps,
            solver=solver,
            mesh=mesh,
            load_scale=s,
        )

    value, grads = eqx.filter_value_and_grad(loss)(rule)
    updates, state = optax.adam(learning_rate).update(grads, state, rule)
    return eqx.apply_updates(rule, updates), state, value


def train_vvc(
    model,
    feeder: AbstractFeeder,
    scenarios,
    *,
    gradient: str = "deq",
    unroll_steps: int = 50,
    epochs: int = 500,
    batch_size: int = 16,
    learning_rate: float = 1e-3,
    key: PRNGKeyArray,
    init: VoltVarRule | None = None,
    eps: float = 0.1,
    solver: AbstractFixedPointSolver | None = None,
    progress: bool | None = None,
    mesh: Mesh | None = None,
    method: str | None = None,
):
    """Train volt-var rules (the paper's Algorithm 1), projected after every Adam step.

    Mini-batches of scenarios are solved to their closed-loop equilibria (vmapped), the loss
    is the mean `||v* - 1||^2`, and its gradient comes from the implicit adjoint
    (`gradient="deq"`) or from backpropagation through `unroll_steps` closed-loop
    iterations from a flat start (`gradient="unroll"`, the RNN-style baseline).

    **Arguments:**

    - `model`: the surrogate `f`, or the exact power flow ([`neogrid_jax.ExactPowerFlow`][],
        or `"ac"` for short).
    - `feeder`: the feeder.
    - `scenarios`: the training scenarios, [`neogrid_jax.Scenarios`][] or any form
        [`neogrid_jax.Scenarios.of`][] takes (a `Dataset`, `(p, q)`, `(p, q, load_scale)`;
        `load_scale` `(B, L)`: a multiphase feeder's own loads scaled, for `model="ac"`;
        see [`neogrid_jax.closed_loop`][]).
    - `gradient` (`"deq"` or `"unroll"`), `unroll_steps`, `epochs`, `batch_size`,
        `learning_rate`: as in the paper.
    - `key`: shuffles the mini-batches (keyword-only).
    - `init`: the initial rule (default [`neogrid_jax.ieee1547_default`][]).
    - `eps`: stability margin of the projection.
    - `solver`: fixed-point solver for `"deq"`.
    - `progress`: show a progress bar (default: only on a terminal).
    - `mesh`: a `jax.sharding.Mesh` whose devices share each mini-batch of scenarios
        (default: every local device); the rule is replicated, the loss all-reduced.
    - `method`: the deprecated old name of `gradient`.

    **Returns:**

    `(rule, history)`; `history` holds per-epoch `loss`, `active_constraints`, and
    `seconds` (wall time of the whole training).

    **Raises:**

    `ValueError` for an unknown `gradient`, non-positive sizes or learning rate, scenarios
    of the wrong shape or with NaN, or a rule of another size.
    """
    gradient = renamed(gradient, method, "train_vvc(method=...)", "train_vvc(gradient=...)", "deq")
    if gradient not in ("deq", "unroll"):
        raise ValueError(f"`gradient` must be 'deq' or 'unroll', got {gradient!r}.")
    if epochs < 1 or batch_size < 1 or unroll_steps < 1:
        raise ValueError("`epochs`, `batch_size` and `unroll_steps` must be positive.")
    if not (learning_rate > 0):
        raise ValueError(f"`learning_rate` must be positive, got {learning_rate}.")
    _is_exact(model)
    p_all, q_all, s_all = _scenarios(scenarios)
    if p_all.shape[1] != feeder.n_bus:
        raise ValueError(f"`scenarios` have {p_all.shape[1]} buses, the feeder {feeder.n_bus}.")
    mesh = resolve_mesh(mesh)
    rule = ieee1547_default(feeder, eps) if init is None else project_rule(init, feeder, eps)
    _check_rule_feeder(rule, feeder)
    state = optax.adam(learning_rate).init(rule)
    lr = jnp.asarray(learning_rate, dtype=rule.v_ref.dtype)
    static = dict(gradient=gradient, unroll_steps=unroll_steps, solver=solver, mesh=mesh)
    n = p_all.shape[0]
    history = {"loss": [], "active_constraints": []}
    t0 = time.perf_counter()
    bar = progress_bar(range(epochs), progress=progress, desc=f"train_vvc[{gradient}]")
    for _ in bar:
        key, sub = jax.random.split(key)
        perm = np.asarray(jax.random.permutation(sub, n))
        losses = []
        for start in range(0, n, batch_size):
            idx = perm[start : start + batch_size]
            with jax.numpy_dtype_promotion("standard"):  # optax mixes int counters and floats
                rule, state, loss = _train_step(
                    model,
                    feeder,
                    rule,
                    state,
                    p_all[idx],
                    q_all[idx],
                    None if s_all is None else s_all[idx],
                    lr,
                    **static,
                )
            rule = project_rule(rule, feeder, eps)
            losses.append(loss)
        history["loss"].append(float(np.mean(jax.device_get(losses))))
        history["active_constraints"].append(sum(active_constraints(rule, feeder, eps).values()))
        bar.set_postfix(loss=f"{history['loss'][-1]:.4e}")
    history["seconds"] = time.perf_counter() - t0
    return rule, history


def evaluate_vvc(
    feeder: AbstractFeeder,
    rules: dict,
    scenarios,
    *,
    eps: float = 0.1,
    limits: bool = False,
    mesh: Mesh | None = None,
    reduce: Callable[[np.ndarray], Any] | None = None,
    window: int | None = None,
) -> tuple[Table, dict]:
    """Paper Table 3: closed-loop equilibria of each rule on the exact AC power flow.

    **Arguments:**

    - `feeder`: the feeder.
    - `rules`: label -> [`neogrid_jax.VoltVarRule`][] (each must satisfy the IEEE bounds
        and the stability constraint: pass rules through `project_rule`).
    - `scenarios`: the test scenarios, [`neogrid_jax.Scenarios`][] or any form
        [`neogrid_jax.Scenarios.of`][] takes; a [`neogrid_jax.Profiles`][] of a factored
        year has its rows built one `window` at a time.
    - `eps`: the stability margin the rules must meet.
    - `limits`: add max v and the shares of entries above 1.03 / 1.05 and below 0.97 /
        0.95 p.u. to the table.
    - `mesh`: devices sharing the scenarios (default: every local device).
    - `window`: solve at most this many scenarios at a time (default: all at once), so
        that memory holds one window's loads rather than all of them. The windows are of
        one size (one compilation): as even as they can be, the last one padded with
        copies of its last scenario. Each scenario stops on its own test, so the windows
        change the voltages only by round-off. The first window's loads are checked
        before any rule is solved; a later window's when it is built.
    - `reduce`: applied to each row's equilibrium voltages `(B, N)` (a NumPy array) as
        soon as the row's table entries are computed; what it returns is kept in place of
        the voltages (default: keep them whole). On a whole grid's year of scenarios the
        voltages of every row together outgrow the rest of the job (8,736 scenarios of
        5,478 buses: 383 MB a row); `reduce=lambda v: v.max(axis=1)`, say, keeps one row's
        at a time. The table is the same either way.

    **Returns:**

    `(table, voltages)`: the [`neogrid_jax.Table`][] with mean deviation (%) and % of
    entries above 5 % and 7 % (and the limit columns), including a "No correction" row;
    and label -> the exact equilibrium voltages `(B, N)` behind each row (or what `reduce`
    made of them).

    **Raises:**

    `ValueError` for a rule that violates its constraints or bad scenarios;
    [`neogrid_jax.SolveError`][] if an equilibrium or power flow does not converge.
    """
    n = _count(scenarios)
    if window is not None and (
        isinstance(window, bool) or not (isinstance(window, int | np.integer) and window >= 1)
    ):
        raise ValueError(f"`window` must be a positive integer or None, got {window!r}.")
    if reduce is not None and not callable(reduce):
        raise ValueError(f"`reduce` must be a function of (B, N) voltages, got {reduce!r}.")
    size = n if window is None else -(-n // -(-n // int(window)))  # even windows
    starts = range(0, n, size)
    loads = {}  # the one window that fits in memory, kept across the rows if it is all

    def window_loads(start):
        if start not in loads:
            loads.clear()
            stop = min(start + size, n)
            p, q, scale = _scenarios(_rows(scenarios, start, stop))
            if stop - start < size:  # pad to one shape: copies of the last scenario
                pad = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], size - (stop - start), 0)])  # noqa: E731
                p, q, scale = pad(p), pad(q), None if scale is None else pad(scale)
            loads[start] = (p, q, {} if scale is None else {"load_scale": scale}), stop - start
        return loads[start]

    window_loads(0)  # the loads' checks, before any rule's
    for label, rule in rules.items():
        _check_rule_feeder(rule, feeder)
        bad = {k: v for k, v in check_rule(rule, feeder, eps).items() if v}
        if bad:
            raise ValueError(
                f"Rule {label!r} violates the IEEE 1547 / stability constraints {bad}; "
                "project it with `project_rule` first."
            )
    keep = (lambda v: v) if reduce is None else reduce
    title = "VVC on the exact AC power flow"
    rows, voltages = [], {}

    def solve_row(label, solve, failed):  # the row's table entries, then what `reduce` keeps
        v = None
        for start in starts:
            (p, q, extra), m = window_loads(start)
            sol = solve(p, q, extra)
            ok = np.asarray(sol.converged)[:m]
            if not ok.all():
                k = int(np.argmin(ok))
                raise SolveError(failed(start + k, jax.tree.map(lambda r, k=k: r[k], sol.result)))
            out = np.asarray(sol.v)[:m]
            del sol
            if m == n:  # one window: its voltages are the row's
                v = out
                continue
            if v is None:
                v = np.empty((n, *out.shape[1:]), out.dtype)
            v[start : start + m] = out
        rows.append(deviation_table(title, {label: v}, thresholds=(0.05, 0.07), limits=limits))
        voltages[label] = keep(v)

    for label, rule in rules.items():
        solve_row(
            label,
            lambda p, q, extra, rule=rule: closed_loop(
                "ac", feeder, rule, p, q, throw=False, mesh=mesh, **extra
            ),
            lambda k, r, label=label: (
                f"Rule {label!r}: the closed-loop AC equilibrium of "
                f"scenario {k} did not converge: {RESULTS[r]}"
            ),
        )
    solve_row(
        "No correction",
        lambda p, q, extra: exact_power_flow(feeder, p, q, mesh=mesh, **extra),
        lambda k, r: "The uncontrolled AC power flow of a scenario did not converge.",
    )
    table = dataclasses.replace(rows[0], rows=tuple(r for t in rows for r in t.rows))
    return table, voltages


def _count(scenarios) -> int:
    """The number of scenarios (rows) in what `evaluate_vvc` takes."""
    if isinstance(scenarios, Profiles):
        return len(scenarios)
    try:
        shape = np.shape(Scenarios.of(scenarios).p)
    except (TypeError, IndexError, KeyError, ValueError):
        shape = ()
    if len(shape) != 2 or shape[0] == 0:
        _scenarios(scenarios)  # raises the message for what is wrong
        raise ValueError(f"`scenarios` must hold (B, N) arrays with B >= 1; got {shape}.")
    return int(shape[0])


def _rows(scenarios, start: int, stop: int):
    """Rows `start:stop` of what `evaluate_vvc` takes, as `(p, q)` or `(p, q, load_scale)`."""
    if isinstance(scenarios, Profiles):
        rows = scenarios.window(start, stop)  # a factored year builds only these rows
        out = (rows.p, rows.q)
        return out if rows.load_scale is None else (*out, rows.load_scale)
    s = Scenarios.of(scenarios)
    out = (s.p[start:stop], s.q[start:stop])
    return out if s.load_scale is None else (*out, s.load_scale[start:stop])


def __getattr__(name: str):
    # Networks saved with `pandapower.to_json` before the controller moved to
    # `_grids/pandapower_control.py` name it `neogrid_jax._vvc.AbsoluteDERController`:
    # they still load (kept for one release).
    if name == "AbsoluteDERController":
        return _absolute_der_controller()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
