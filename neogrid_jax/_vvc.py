"""Volt-var control: closed-loop equilibria, DEQ / unrolled training, evaluation."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._data import Dataset
from ._feeder import Feeder
from ._fixed_point import RESULTS, AbstractFixedPointSolver, Anderson, fixed_point
from ._metrics import Table, deviation_stats
from ._powerflow import ExactPowerFlow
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
from ._sharding import resolve_mesh, sharded_mean


class ClosedLoopSolution(eqx.Module):
    """Closed-loop equilibrium `v* = f(p, q - g(v*)|_D)`.

    **Fields:** `v` (p.u.), `q_g` (DER var injections, MVAr), `converged`, `steps`.
    """

    v: Float[Array, "*batch n"]
    q_g: Float[Array, "*batch d"]
    converged: Bool[Array, "*batch"]
    steps: Int[Array, "*batch"]


def _resolve_model(model, feeder: Feeder):
    if isinstance(model, str):
        if model != "ac":
            raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
        return ExactPowerFlow(feeder)
    if not callable(model):
        raise ValueError("`model` must be callable as `model(p, q) -> v`.")
    return model


def _loop_map(model, der):
    def fn(v, args):
        rule, p, q = args
        q_g = rule(v[der])
        return model(p, q.at[der].add(-q_g))

    return fn


def _check_rule_feeder(rule: VoltVarRule, feeder: Feeder):
    if not isinstance(rule, VoltVarRule):
        raise ValueError(f"`rule` must be a VoltVarRule, got {type(rule).__name__}.")
    if rule.n_der != feeder.n_der:
        raise ValueError(f"The rule has {rule.n_der} DERs but the feeder has {feeder.n_der}.")


def closed_loop(
    model,
    feeder: Feeder,
    rule: VoltVarRule,
    p: Float[Array, "*batch n"],
    q: Float[Array, "*batch n"],
    *,
    solver: AbstractFixedPointSolver | None = None,
    throw: bool = True,
) -> ClosedLoopSolution:
    """The closed-loop equilibrium of the volt-var rule with model `f`.

    Solves `v* = f(p, q - g(v*)|_D)` with [`neogrid_jax.fixed_point`][] (Anderson by
    default, history 3) from a flat start; differentiable in the rule (and model) parameters by the
    implicit adjoint.

    **Arguments:**

    - `model`: a surrogate `model(p, q) -> v`, or `"ac"` for the exact AC power flow.
    - `feeder`: the feeder (DER buses).
    - `rule`: the [`neogrid_jax.VoltVarRule`][].
    - `p`, `q`: net loads (MW / MVAr), `(N,)` or `(B, N)`.
    - `solver`: the fixed-point solver.
    - `throw`: raise if an equilibrium is not found.

    **Returns:**

    A [`neogrid_jax.ClosedLoopSolution`][].
    """
    model = _resolve_model(model, feeder)
    _check_rule_feeder(rule, feeder)
    p, q = jnp.asarray(p), jnp.asarray(q)
    n = feeder.n_bus
    if p.shape != q.shape or p.shape[-1:] != (n,) or p.ndim > 2:
        raise ValueError(
            f"`p` and `q` must have shape ({n},) or (B, {n}); got {p.shape}, {q.shape}."
        )
    solver = (
        Anderson(history=3, rtol=1e-10, atol=1e-12, max_steps=300) if solver is None else solver
    )
    der = feeder.der_buses
    fn = _loop_map(model, der)

    def one(p1, q1):
        sol = fixed_point(fn, jnp.ones(n, p1.dtype), (rule, p1, q1), solver=solver, throw=throw)
        return sol.value, sol.result == RESULTS.successful, sol.stats.steps

    v, ok, steps = jax.vmap(one)(p, q) if p.ndim == 2 else one(p, q)
    return ClosedLoopSolution(v, rule(v[..., der]), ok & jnp.all(jnp.isfinite(v), -1), steps)


def unrolled_loop(model, feeder: Feeder, rule: VoltVarRule, p, q, steps: int):
    """`steps` iterations of the closed loop from a flat start (the RNN-style baseline)."""
    model = _resolve_model(model, feeder)
    fn = _loop_map(model, feeder.der_buses)

    def one(p1, q1):
        def body(v, _):
            return fn(v, (rule, p1, q1)), None

        v, _ = jax.lax.scan(body, jnp.ones(feeder.n_bus, p1.dtype), None, length=steps)
        return v

    return jax.vmap(one)(p, q) if jnp.ndim(p) == 2 else one(p, q)


def _scenario_losses(model, feeder, rule, p, q, method, unroll_steps, solver):
    if method == "deq":
        v = closed_loop(model, feeder, rule, p, q, solver=solver).v
    elif method == "unroll":
        v = unrolled_loop(model, feeder, rule, p, q, unroll_steps)
    else:
        raise ValueError(f"`method` must be 'deq' or 'unroll', got {method!r}.")
    return jnp.sum((v - 1.0) ** 2, axis=-1)


def vvc_loss(model, feeder, rule, p, q, *, method="deq", unroll_steps=50, solver=None, mesh=None):
    """Mean over scenarios of `||v* - 1||^2` (the paper's DEQ loss).

    **Arguments:**

    - `model`, `feeder`, `rule`, `p`, `q`, `solver`: as in [`neogrid_jax.closed_loop`][].
    - `method`: `"deq"` (equilibrium, implicit adjoint) or `"unroll"` (`unroll_steps`
        closed-loop iterations from a flat start).
    - `mesh`: a `jax.sharding.Mesh` whose devices share a `(B, N)` batch (default: every
        local device); per-device sums are all-reduced.

    **Returns:**

    A scalar.
    """
    if jnp.ndim(p) != 2:
        return jnp.mean(
            _scenario_losses(model, feeder, rule, p, q, method, unroll_steps, solver)
        )  # fmt: skip

    def losses(r, pp, qq):
        return _scenario_losses(model, feeder, r, pp, qq, method, unroll_steps, solver)

    return sharded_mean(losses, resolve_mesh(mesh), rule, jnp.asarray(p), jnp.asarray(q))


def _scenarios(scenarios):
    if isinstance(scenarios, Dataset):
        p, q = scenarios.p, scenarios.q
    else:
        try:
            p, q = scenarios
        except (TypeError, ValueError) as e:
            raise ValueError("`scenarios` must be a Dataset or a (p, q) pair.") from e
    p, q = jnp.asarray(p), jnp.asarray(q)
    if p.ndim != 2 or p.shape != q.shape or p.shape[0] == 0:
        raise ValueError(
            f"`scenarios` must hold (B, N) arrays with B >= 1; got {p.shape}, {q.shape}."
        )
    if not (bool(jnp.all(jnp.isfinite(p))) and bool(jnp.all(jnp.isfinite(q)))):
        raise ValueError("`scenarios` contain NaN or infinite loads.")
    return p, q


def _active_constraints(rule: VoltVarRule, feeder: Feeder, eps: float, tol=1e-9) -> int:
    r = jax.tree.map(np.asarray, rule)
    stab = np.asarray(rule.alpha * stability_row_sums(feeder))
    act = (
        (np.abs(r.v_ref - V_REF_BOUNDS[0]) < tol) | (np.abs(r.v_ref - V_REF_BOUNDS[1]) < tol),
        (r.delta < tol) | (np.abs(r.delta - DELTA_MAX) < tol),
        (np.abs(r.sigma - r.delta - RAMP_MIN) < tol) | (np.abs(r.sigma - SIGMA_MAX) < tol),
        (r.q_bar < tol) | (np.abs(r.q_bar - np.asarray(feeder.q_hat)) < tol),
        np.abs(stab - (1 - eps)) < 1e-7,
    )
    return int(sum(int(a.sum()) for a in act))


def train_vvc(
    model,
    feeder: Feeder,
    scenarios,
    *,
    method: str = "deq",
    unroll_steps: int = 50,
    epochs: int = 500,
    batch_size: int = 16,
    lr: float = 1e-3,
    key: PRNGKeyArray,
    init: VoltVarRule | None = None,
    eps: float = 0.1,
    solver: AbstractFixedPointSolver | None = None,
    progress: bool = True,
    mesh: Mesh | None = None,
):
    """Train volt-var rules (the paper's Algorithm 1), projected after every Adam step.

    Mini-batches of scenarios are solved to their closed-loop equilibria (vmapped), the loss
    is the mean `||v* - 1||^2`, and its gradient comes from the implicit adjoint
    (`method="deq"`) or from backpropagation through `unroll_steps` closed-loop iterations
    from a flat start (`method="unroll"`, the RNN-style baseline).

    **Arguments:**

    - `model`: the surrogate `f` (or `"ac"` for the exact power flow).
    - `feeder`: the feeder.
    - `scenarios`: a [`neogrid_jax.Dataset`][] or a `(p, q)` pair of `(B, N)` arrays.
    - `method`, `unroll_steps`, `epochs`, `batch_size`, `lr`: as in the paper.
    - `key`: shuffles the mini-batches (keyword-only).
    - `init`: the initial rule (default [`neogrid_jax.ieee1547_default`][]).
    - `eps`: stability margin of the projection.
    - `solver`: fixed-point solver for `"deq"`.
    - `progress`: show a progress bar.
    - `mesh`: a `jax.sharding.Mesh` whose devices share each mini-batch of scenarios
        (default: every local device); the rule is replicated, the loss all-reduced.

    **Returns:**

    `(rule, history)`; `history` holds per-epoch `loss`, `active_constraints`, and
    `seconds` (wall time of the whole training).
    """
    if method not in ("deq", "unroll"):
        raise ValueError(f"`method` must be 'deq' or 'unroll', got {method!r}.")
    if epochs < 1 or batch_size < 1 or unroll_steps < 1:
        raise ValueError("`epochs`, `batch_size` and `unroll_steps` must be positive.")
    if not (lr > 0):
        raise ValueError(f"`lr` must be positive, got {lr}.")
    model = _resolve_model(model, feeder)
    p_all, q_all = _scenarios(scenarios)
    if p_all.shape[1] != feeder.n_bus:
        raise ValueError(f"`scenarios` have {p_all.shape[1]} buses, the feeder {feeder.n_bus}.")
    mesh = resolve_mesh(mesh)
    rule = ieee1547_default(feeder, eps) if init is None else project_rule(init, feeder, eps)
    _check_rule_feeder(rule, feeder)
    opt = optax.adam(lr)
    state = opt.init(rule)

    @eqx.filter_jit
    def step(rule, state, p, q):
        loss, grads = eqx.filter_value_and_grad(
            lambda r: vvc_loss(
                model,
                feeder,
                r,
                p,
                q,
                method=method,
                unroll_steps=unroll_steps,
                solver=solver,
                mesh=mesh,
            )  # fmt: skip
        )(rule)
        updates, state = opt.update(grads, state, rule)
        rule = project_rule(eqx.apply_updates(rule, updates), feeder, eps)
        return rule, state, loss

    from tqdm.auto import tqdm

    n = p_all.shape[0]
    history = {"loss": [], "active_constraints": []}
    t0 = time.perf_counter()
    bar = tqdm(range(epochs), desc=f"train_vvc[{method}]", disable=not progress)
    for _ in bar:
        key, sub = jax.random.split(key)
        perm = np.asarray(jax.random.permutation(sub, n))
        losses = []
        for start in range(0, n, batch_size):
            idx = perm[start : start + batch_size]
            with jax.numpy_dtype_promotion("standard"):  # optax mixes int counters and floats
                rule, state, loss = step(rule, state, p_all[idx], q_all[idx])
            losses.append(float(loss))
        history["loss"].append(float(np.mean(losses)))
        history["active_constraints"].append(_active_constraints(rule, feeder, eps))
        bar.set_postfix(loss=f"{history['loss'][-1]:.4e}")
    history["seconds"] = time.perf_counter() - t0
    return rule, history


def evaluate_vvc(feeder: Feeder, rules: dict, scenarios, *, eps: float = 0.1) -> Table:
    """Paper Table 3: closed-loop equilibria of each rule on the exact AC power flow.

    **Arguments:**

    - `feeder`: the feeder.
    - `rules`: label -> [`neogrid_jax.VoltVarRule`][] (each must satisfy the IEEE bounds
        and the stability constraint: pass rules through `project_rule`).
    - `scenarios`: a [`neogrid_jax.Dataset`][] or `(p, q)` of the test scenarios.
    - `eps`: the stability margin the rules must meet.

    **Returns:**

    A [`neogrid_jax.Table`][] with mean deviation (%) and % of entries above 5 % and 7 %,
    including a "No correction" row.
    """
    from ._powerflow import power_flow

    p, q = _scenarios(scenarios)
    rows = []
    for label, rule in rules.items():
        _check_rule_feeder(rule, feeder)
        bad = {k: v for k, v in check_rule(rule, feeder, eps).items() if v}
        if bad:
            raise ValueError(
                f"Rule {label!r} violates the IEEE 1547 / stability constraints {bad}; "
                "project it with `project_rule` first."
            )
        sol = closed_loop("ac", feeder, rule, p, q, throw=False)
        if not bool(jnp.all(sol.converged)):
            raise RuntimeError(f"Rule {label!r}: a closed-loop AC equilibrium did not converge.")
        s = deviation_stats(sol.v, thresholds=(0.05, 0.07))
        rows.append((label, (s["mean_deviation_pct"], s["pct_above_5"], s["pct_above_7"])))
    pf = power_flow(feeder, p, q)
    s = deviation_stats(pf.v, thresholds=(0.05, 0.07))
    rows.append(("No correction", (s["mean_deviation_pct"], s["pct_above_5"], s["pct_above_7"])))
    return Table("VVC on the exact AC power flow", ("mean |v-1| (%)", "> 5 % (%)", "> 7 % (%)"),
                 tuple(rows), (".2f", ".2f", ".2f"))  # fmt: skip


def pandapower_closed_loop(net, feeder: Feeder, rule: VoltVarRule, p, q, *,
                           damping: float = 1.5, max_iter: int = 300) -> np.ndarray:  # fmt: skip
    """The same closed loop run by pandapower's own `DERController` with a `QVCurve`.

    An independent cross-check of [`neogrid_jax.closed_loop`][] with `model="ac"`: DERs
    become static generators (p = 0, sn_mva = 1 so curve values are MVAr) at the feeder's
    DER buses, loads one per feeder bus, and pandapower iterates its controllers with
    Newton power flows (tolerance 1e-10 MVA) to convergence.

    **Arguments:**

    - `net`: the pandapower network the feeder was built from.
    - `feeder`, `rule`: as for `closed_loop`.
    - `p`, `q`: one scenario's net loads (MW / MVAr), shape `(N,)`.
    - `damping`, `max_iter`: pandapower's controller damping and iteration limit.

    **Returns:**

    The equilibrium voltage magnitudes in feeder order.
    """
    import copy
    import warnings

    import pandapower as pp
    from pandapower.control import DERController
    from pandapower.control.controller.DERController import QModelQVCurve, QVCurve

    _check_rule_feeder(rule, feeder)
    net = copy.deepcopy(net)
    net.load.drop(net.load.index, inplace=True)
    net.sgen.drop(net.sgen.index, inplace=True)
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    for i, b in enumerate(feeder.bus_names):
        pp.create_load(net, bus=b, p_mw=float(p[i]), q_mvar=float(q[i]))
    vp, qp = (np.asarray(a) for a in rule.curve())
    for k, i in enumerate(np.asarray(feeder.der_buses)):
        sg = pp.create_sgen(net, bus=feeder.bus_names[int(i)], p_mw=0.0, q_mvar=0.0, sn_mva=1.0)
        curve = QVCurve(vm_points_pu=list(vp[k]), q_points_pu=list(qp[k]))
        DERController(net, [sg], q_model=QModelQVCurve(curve), damping_coef=damping,
                      max_q_error=1e-10, max_p_error=1e-10)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, init="flat", max_iteration=50,
                 run_control=True, max_iter=max_iter)  # fmt: skip
    return net.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy()
