"""The VVO optimum on the exact AC power flow (the reference row of Table 2)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import VVOError, renamed
from .._grids.base import AbstractFeeder
from .._highs import DenseLP
from .._powerflow.base import exact_power_flow
from .solution import VVOSolution, check_inputs, var_limits

REFERENCE_RTOL = 1e-6  # how far the exact-AC reference's two starts may disagree


class ExactVVO:
    """The VVO optimum on the exact AC power flow, built once per feeder.

    Sequential LPs with a trust region: each step linearises the exact voltages `v(q_g)`
    (the Jacobian of the differentiable power flow, jitted once), solves the l1 LP within
    the var limits and a box trust region in HiGHS, accepts the step if the exact
    objective decreases (else shrinks the region), and stops when the region is below
    `radius_tol` or the predicted decrease below 1e-13. A second run from a start mirrored through
    the box's centre checks the optimum: the better of the two is returned, and if they
    differ by more than 1e-6 relative, `VVOError`.

    **Arguments:**

    - `feeder`: the feeder (DER buses, var limits).
    - `max_steps`: LP steps per run; `radius_tol`: the final trust-region radius (MVAr).
    - `tol`: the deprecated old name of `radius_tol`.
    """

    def __init__(self, feeder: AbstractFeeder, *, max_steps: int = 200, radius_tol: float = 1e-10,
                 tol: float | None = None):  # fmt: skip
        der = jnp.asarray(feeder.der_buses)
        radius_tol = renamed(radius_tol, tol, "ExactVVO(tol=...)", "ExactVVO(radius_tol=...)",
                             1e-10)  # fmt: skip
        self.feeder, self.max_steps, self.radius_tol = feeder, int(max_steps), float(radius_tol)
        self.lo, self.hi = var_limits(feeder)

        def volts(qg, p, q, scale):
            return exact_power_flow(feeder, p, q.at[der].add(-qg), load_scale=scale).v

        self._volts = jax.jit(volts)
        self._jac = jax.jit(jax.jacrev(volts))  # reverse mode: the power flow is a custom VJP

    def _objective(self, qg, p, q, scale):
        v = np.asarray(self._volts(jnp.asarray(qg), p, q, scale))
        if not np.all(np.isfinite(v)):
            return np.inf, v
        return float(np.sum(np.abs(v - 1))), v

    def _step_lp(self, v, jac, qg, radius):
        """min sum t, t >= |v + J dq - 1|, dq in the box and the trust region."""
        n, d = jac.shape
        a = np.vstack([np.hstack([-jac, np.eye(n)]), np.hstack([jac, np.eye(n)])])
        rlo = np.concatenate([v - 1, 1 - v])
        col_lo = np.concatenate([np.maximum(self.lo - qg, -radius), np.zeros(n)])
        col_hi = np.concatenate([np.minimum(self.hi - qg, radius), np.full(n, np.inf)])
        lp = DenseLP(a, rlo, np.full(2 * n, np.inf), col_lo, col_hi)
        out = lp.solve(np.concatenate([np.zeros(d), np.ones(n)]))
        if out is None:
            raise VVOError("A trust-region LP of the exact-AC reference has no optimum.")
        return out[0][:d], out[1]

    def _run(self, start, p, q, scale):
        lo, hi = self.lo, self.hi
        qg = np.clip(start, lo, hi)
        f, v = self._objective(qg, p, q, scale)
        if not np.isfinite(f):
            raise VVOError("The AC power flow at the reference's start did not converge.")
        radius = 0.1 * float(np.max(hi - lo))
        for _ in range(self.max_steps):
            jac = np.asarray(self._jac(jnp.asarray(qg), p, q, scale))
            dq, lp_value = self._step_lp(v, jac, qg, radius)
            cand = np.clip(qg + dq, lo, hi)
            fc, vc = self._objective(cand, p, q, scale)
            predicted = f - lp_value
            if fc < f - 1e-14:
                ratio = (f - fc) / max(predicted, 1e-300)
                qg, f, v = cand, fc, vc
                if ratio > 0.75 and np.max(np.abs(dq)) > 0.9 * radius:
                    radius *= 2.0
            else:
                radius *= 0.25
            if radius < self.radius_tol or predicted < 1e-13:
                break
        return qg, f, v

    def solve(self, p, q, *, q0=None, load_scale=None) -> VVOSolution:
        """The exact-AC optimum for one scenario (net loads `(N,)`), from `q0` (default 0);
        `load_scale` scales a multiphase feeder's own loads (see
        [`neogrid_jax.exact_power_flow`][]).

        **Returns:**

        A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage; `status`
        is "optimal" and `gap` the difference of the two runs' objectives (at most 1e-6
        relative).
        """
        p, q = check_inputs(None, self.feeder, p, q)
        t0 = time.perf_counter()
        pj, qj = jnp.asarray(p), jnp.asarray(q)
        sj = None if load_scale is None else jnp.asarray(load_scale, pj.dtype)
        start = np.zeros(self.lo.size) if q0 is None else np.asarray(q0, dtype=np.float64)
        qg, f, v = self._run(start, pj, qj, sj)
        mid = 0.5 * (self.lo + self.hi)
        qg2, f2, v2 = self._run(mid - 0.25 * (qg - mid), pj, qj, sj)
        if abs(f2 - f) > REFERENCE_RTOL * max(1.0, f):
            raise VVOError(
                f"The exact-AC reference is not reproducible: two starts found {f:.9f} and "
                f"{f2:.9f}."
            )
        if f2 < f:
            qg, f, v, f2 = qg2, f2, v2, f
        return VVOSolution(qg, v, f, "optimal", time.perf_counter() - t0, 0, abs(f2 - f))


def vvo_reference(feeder: AbstractFeeder, p, q, *, q0=None, max_steps: int = 200,
                  radius_tol: float = 1e-10, tol: float | None = None) -> VVOSolution:  # fmt: skip
    """The VVO optimum on the exact AC power flow for one scenario.

    For many scenarios build an [`neogrid_jax.ExactVVO`][] once and call its `solve`.

    **Arguments:**

    - `feeder`: the feeder; `p`, `q`: net loads `(N,)` (MW / MVAr).
    - `q0`: the starting setpoints (default 0).
    - `max_steps`, `radius_tol`: as for [`neogrid_jax.ExactVVO`][]; `tol` the deprecated
        old name of `radius_tol`.

    **Returns:**

    A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage.
    """
    radius_tol = renamed(radius_tol, tol, "vvo_reference(tol=...)",
                         "vvo_reference(radius_tol=...)", 1e-10)  # fmt: skip
    return ExactVVO(feeder, max_steps=max_steps, radius_tol=radius_tol).solve(p, q, q0=q0)
