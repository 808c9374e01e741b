"""A VVO answer, its verification against the surrogate, and the checks every solve shares."""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import check_pq, check_var_limits
from .._errors import VVOError, deprecated, renamed
from .._fixed_point import RESULTS, ResultCoded
from .._grids.base import AbstractFeeder

VERIFY_TOL = 1e-6


class VVOSolution(ResultCoded, eqx.Module):
    """One VVO solve.

    **Fields:** `q_g` (MVAr per DER), `v_model` (the surrogate's voltages at `q_g`),
    `objective` (sum |v_model - 1|), `status` (the solver's word: `"optimal"` ...),
    `solve_time` (s, every stage included), `n_binary` (binaries free in the MILP that was
    solved), `gap` (relative MIP gap), `n_binary_interval` (binaries the interval bounds
    alone would leave free), `fallback` (a check of the fast path failed and the plain
    interval-bound MILP gave the answer), `stage_times` (seconds per stage: `incumbent`,
    `tighten`, `milp`), `n_bound_lp` (bound-tightening LPs solved) and `n_dual_settled`
    (units their duals settled).

    **Properties:** `result` ([`neogrid_jax.RESULTS`][]: `successful` for a proven optimum,
    `not_optimal` otherwise) and `converged`, as every solution has.

    Build one with keywords; positional fields are deprecated (kept for one release).
    """

    q_g: np.ndarray
    v_model: np.ndarray
    objective: float
    status: str = eqx.field(static=True)
    solve_time: float
    n_binary: int
    gap: float
    n_binary_interval: int = 0
    fallback: bool = False
    stage_times: dict = eqx.field(default_factory=dict)
    n_bound_lp: int = 0
    n_dual_settled: int = 0

    def __init__(
        self,
        *args,
        q_g=None,
        v_model=None,
        objective=None,
        status=None,
        solve_time=None,
        n_binary=None,
        gap=None,
        n_binary_interval=0,
        fallback=False,
        stage_times=None,
        n_bound_lp=0,
        n_dual_settled=0,
    ):
        given = dict(
            q_g=q_g,
            v_model=v_model,
            objective=objective,
            status=status,
            solve_time=solve_time,
            n_binary=n_binary,
            gap=gap,
            n_binary_interval=n_binary_interval,
            fallback=fallback,
            stage_times=stage_times,
            n_bound_lp=n_bound_lp,
            n_dual_settled=n_dual_settled,
        )
        if args:
            deprecated("VVOSolution(q_g, v_model, ...)", "VVOSolution(q_g=..., v_model=..., ...)")
            if len(args) > len(given):
                raise TypeError(f"VVOSolution takes {len(given)} fields, got {len(args)}.")
            given.update(zip(given, args))
        missing = [
            k
            for k in ("q_g", "v_model", "objective", "status", "solve_time", "n_binary", "gap")
            if given[k] is None
        ]
        if missing:
            raise TypeError(f"VVOSolution needs {missing}.")
        given["stage_times"] = {} if given["stage_times"] is None else given["stage_times"]
        for k, v in given.items():
            setattr(self, k, v)

    @property
    def result(self) -> RESULTS:
        """`successful` for a proven optimum, `not_optimal` otherwise."""
        return RESULTS.successful if self.status == "optimal" else RESULTS.not_optimal


class AbstractVVO(abc.ABC):
    """A VVO method for one feeder: built once, solved per scenario.

    Every method answers one scenario the same way, as optimistix gives every minimiser
    one interface: `solve(p, q, *, load_scale=None, **options)` returns a
    [`neogrid_jax.VVOSolution`][]. A new method is one subclass: what every scenario
    shares is built in `__init__`, the scenario is answered in `solve`, and
    [`neogrid_jax.vvo_method`][] (with [`neogrid_jax.solve_vvo_batch`][]) takes it once
    its model kind is registered. The library's methods: [`neogrid_jax.LinearVVO`][] (an
    LP), [`neogrid_jax.ReluVVO`][] (the big-M MILP) and [`neogrid_jax.ExactVVO`][] (the
    exact-AC optimum).
    """

    feeder: AbstractFeeder

    @abc.abstractmethod
    def solve(self, p, q, *, load_scale=None, **options) -> VVOSolution:
        """The setpoints for one scenario.

        **Arguments:**

        - `p`, `q`: the scenario's net loads (MW / MVAr, `(N,)`).
        - `load_scale`: multipliers of a multiphase feeder's own loads, for methods on
            the exact power flow; a surrogate's method takes per-bus loads only and
            refuses it.
        - `options`: the method's own (a time limit, a start, ...).

        **Returns:**

        A [`neogrid_jax.VVOSolution`][].
        """


def no_load_scale(load_scale) -> None:
    """Refuse `load_scale` where a method sees per-bus net loads only (a surrogate)."""
    if load_scale is not None:
        raise ValueError(
            "`load_scale`: a surrogate's VVO sees the per-bus net loads `p`, `q` "
            "only; put the loads' change into them."
        )


def var_limits(feeder: AbstractFeeder) -> tuple[np.ndarray, np.ndarray]:
    """The feeder's DER var limits `(q_min, q_max)`, checked (the shared var-limit check)."""
    lo, hi, _ = check_var_limits(feeder.q_min, feeder.q_max, feeder.q_hat, feeder.n_der)
    return lo, hi


def check_inputs(model, feeder: AbstractFeeder, p, q):
    """One scenario's net loads as float64 numpy `(N,)`, finite; the model on the feeder."""
    n = feeder.n_bus
    model_n = getattr(model, "n_bus", None)
    if model_n is not None and model_n != n:
        raise ValueError(f"The model has {model_n} buses but the feeder has {n}.")
    return check_pq(p, q, n, batch=False, finite=True, numpy=True)


def verify_vvo(
    model,
    feeder: AbstractFeeder,
    p,
    q,
    sol: VVOSolution,
    atol: float = VERIFY_TOL,
    *,
    slack: float | None = None,
    tol: float | None = None,
) -> None:
    """Re-evaluate the surrogate at `sol.q_g`; raise `VVOError` unless it matches.

    Checks the var limits, that the optimiser's voltages equal the model's at `q_g` (to
    `atol` p.u.), and that the reported objective equals `sum |v - 1|` of the model's
    voltages to `atol` per bus (`N atol` in all: each of the N absolute-value terms may
    sit within the solver's feasibility tolerance). `slack` and `tol` are deprecated old
    names of `atol`.
    """
    atol = renamed(atol, slack, "verify_vvo(slack=...)", "verify_vvo(atol=...)", VERIFY_TOL)
    tol = renamed(atol, tol, "verify_vvo(tol=...)", "verify_vvo(atol=...)", VERIFY_TOL)
    der = np.asarray(feeder.der_buses)
    lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
    if np.any(sol.q_g < lo - tol) or np.any(sol.q_g > hi + tol):
        raise VVOError("Verification failed: the returned q_g violates the var limits.")
    qn = np.asarray(q, dtype=np.float64).copy()
    qn[der] -= sol.q_g
    v = np.asarray(model(jnp.asarray(p), jnp.asarray(qn)))
    err_v = float(np.max(np.abs(v - sol.v_model)))
    err_obj = abs(float(np.sum(np.abs(v - 1))) - sol.objective)
    if err_v > tol or err_obj > tol * max(1, v.size):
        raise VVOError(
            f"Verification failed: at the returned q_g the model gives voltages differing by "
            f"{err_v:.2e} p.u. and an objective differing by {err_obj:.2e} from the solver's "
            + (
                "answer (a wrong 'optimal' from the solver interface?)."
                if sol.status == "optimal"
                else f"answer (solver status {sol.status!r}: it stopped before an optimum, "
                "for example at its time limit)."
            )
        )
