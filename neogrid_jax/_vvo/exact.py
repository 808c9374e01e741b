"""The VVO optimum on the exact AC power flow (the reference row of Table 2)."""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .._errors import VVOError, renamed
from .._grids.base import AbstractFeeder
from .._grids.radial import Feeder
from .._highs import HighsLP
from .._powerflow.base import exact_power_flow
from .._powerflow.radial import DENSE_MAX_BUSES
from .solution import AbstractVVO, VVOSolution, check_inputs, var_limits

REFERENCE_RTOL = 1e-6  # how far the exact-AC reference's two starts may disagree
METHODS = ("auto", "dense", "sparse")
LP_TOL = 1e-10  # HiGHS's primal and dual feasibility tolerances in the sparse step LPs


class _RadialLinearisation:
    """The exact power flow of a radial feeder linearised at a solution, as sparse rows.

    At a solution `V` of `Y V + Y_s V_s + conj(s) / conj(V) = 0` (`s = (p + j q) / base`,
    net load positive), the DERs' vars `dq` (injection positive, so `ds = -j dq / base`)
    move the voltages by `dV = a + j b` with

        Y dV - conj(s) conj(dV) / conj(V)^2 + j dq / (base conj(V)) = 0,

    `2 N` real rows with the tree's sparsity, and the magnitudes by
    `dv = (Re V a + Im V b) / |V|`. That is the Jacobian `J dq` of the dense method without
    forming `J` (`N x d`: 5,478 x 956 on SimBench MV+LV rural, and `N` adjoint solves).
    """

    def __init__(self, feeder: Feeder):
        n = feeder.n_bus
        par = np.asarray(feeder.parent_static)
        rows = np.nonzero(par >= 0)[0]
        i = np.concatenate([np.arange(n), rows, par[rows]])
        j = np.concatenate([np.arange(n), par[rows], rows])
        y = np.concatenate(
            [
                np.asarray(feeder.y_diag),
                np.asarray(feeder.y_up)[rows],
                np.asarray(feeder.y_down)[rows],
            ]
        )
        self.g = sp.csr_matrix((y.real, (i, j)), shape=(n, n))
        self.b = sp.csr_matrix((y.imag, (i, j)), shape=(n, n))
        self.der = np.asarray(feeder.der_buses)
        self.n, self.base = n, feeder.base_mva

    def rows(self, volts: np.ndarray, p: np.ndarray, q: np.ndarray):
        """`(A_eq, A_v)`: the equalities over `[dq, a, b]` and `dv = A_v [dq, a, b]`."""
        n, d = self.n, self.der.size
        s = (p + 1j * q) / self.base
        c = -np.conj(s) / np.conj(volts) ** 2
        e = 1j / (self.base * np.conj(volts[self.der]))
        pick = sp.csr_matrix((np.ones(d), (self.der, np.arange(d))), shape=(n, d))
        cr, ci = sp.diags(c.real), sp.diags(c.imag)
        eq = sp.bmat(
            [
                [pick @ sp.diags(e.real), self.g + cr, -self.b + ci],
                [pick @ sp.diags(e.imag), self.b + ci, self.g - cr],
            ],
            format="csr",
        )
        mag = np.abs(volts)
        dv = sp.hstack(
            [sp.csr_matrix((n, d)), sp.diags(volts.real / mag), sp.diags(volts.imag / mag)],
            format="csr",
        )
        return eq, dv


@functools.singledispatch
def sparse_linearisation(feeder: AbstractFeeder):
    """The feeder kind's sparse linearisation of its exact power flow, or `None` (then
    the reference forms the Jacobian densely)."""
    return None


sparse_linearisation.register(Feeder, _RadialLinearisation)


class ExactVVO(AbstractVVO):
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
    - `linearisation`: how each step linearises the power flow: `"dense"` (the Jacobian of the
        differentiable power flow, one adjoint solve per bus), `"sparse"` (the power flow
        equations linearised at the current solution, as sparse LP rows: radial feeders)
        or `"auto"` (sparse for radial feeders of more than 128 buses). Both give the
        same LP.
    - `tol`: the deprecated old name of `radius_tol`; `method` of `linearisation`.
    """

    def __init__(
        self,
        feeder: AbstractFeeder,
        *,
        max_steps: int = 200,
        radius_tol: float = 1e-10,
        linearisation: str = "auto",
        tol: float | None = None,
        method: str | None = None,
    ):
        der = jnp.asarray(feeder.der_buses)
        radius_tol = renamed(
            radius_tol, tol, "ExactVVO(tol=...)", "ExactVVO(radius_tol=...)", 1e-10
        )
        method = renamed(
            linearisation, method, "ExactVVO(method=...)", "ExactVVO(linearisation=...)", "auto"
        )
        if method not in METHODS:
            raise ValueError(
                f"`linearisation` must be one of {', '.join(METHODS)}; got {method!r}."
            )
        self.feeder, self.max_steps, self.radius_tol = feeder, int(max_steps), float(radius_tol)
        self.lo, self.hi = var_limits(feeder)
        self._linear = None
        if method != "dense" and (method == "sparse" or feeder.n_bus > DENSE_MAX_BUSES):
            self._linear = sparse_linearisation(feeder)
            if self._linear is None and method == "sparse":
                raise ValueError(
                    f"`linearisation='sparse'` needs a radial feeder; got {type(feeder).__name__}."
                )

        def solution(qg, p, q, scale):
            return exact_power_flow(feeder, p, q.at[der].add(-qg), load_scale=scale)

        def volts(qg, p, q, scale):
            return solution(qg, p, q, scale).v

        self._volts = jax.jit(volts)
        self._phasors = jax.jit(lambda *a: _phasors(solution(*a)))
        self._jac = jax.jit(jax.jacrev(volts))  # reverse mode: the power flow is a custom VJP

    def _objective(self, qg, p, q, scale):
        v = np.asarray(self._volts(jnp.asarray(qg), p, q, scale))
        if not np.all(np.isfinite(v)):
            return np.inf, v
        return float(np.sum(np.abs(v - 1))), v

    def _sparse_step_lp(self, qg, p, q, radius, basis):
        """The step LP of `_step_lp` over `[dq, a, b, t+, t-]`, with the power flow's
        linearisation at `qg` as sparse rows (`v + dv - 1 = t+ - t-`).

        The first LP of a run is solved by HiGHS's interior point method (with crossover,
        for a basis); each later one by the dual simplex from the last optimal basis
        (consecutive LPs differ a little), with Devex pricing: dual steepest-edge weights
        cost one solve per row to set up, far more than the few pivots left to do.
        Returns `(dq, LP optimum, basis)`.
        """
        lin = self._linear
        volts = np.asarray(self._phasors(jnp.asarray(qg), p, q, None))
        qn = np.asarray(q).copy()
        qn[lin.der] -= qg
        eq, dv = lin.rows(volts, np.asarray(p), qn)
        n, d = lin.n, lin.der.size
        eye = sp.eye(n, format="csr")
        a = sp.vstack(
            [sp.hstack([eq, sp.csr_matrix((2 * n, 2 * n))]), sp.hstack([dv, -eye, eye])],
            format="csc",
        )
        v = np.abs(volts)
        rhs = np.concatenate([np.zeros(2 * n), 1 - v])
        col_lo = np.concatenate(
            [np.maximum(self.lo - qg, -radius), np.full(2 * n, -np.inf), np.zeros(2 * n)]
        )
        col_hi = np.concatenate([np.minimum(self.hi - qg, radius), np.full(4 * n, np.inf)])
        lp = HighsLP(a, rhs, rhs, col_lo, col_hi)
        # HiGHS's default tolerances (1e-7 per row) would blur the LP optimum by up to
        # N * 1e-7 (5e-4 on 5,478 buses), the size of the steps left near the optimum
        lp.highs.setOptionValue("primal_feasibility_tolerance", LP_TOL)
        lp.highs.setOptionValue("dual_feasibility_tolerance", LP_TOL)
        if basis is None:
            lp.highs.setOptionValue("solver", "ipm")
        else:
            lp.highs.setBasis(basis)
            lp.highs.setOptionValue("presolve", "off")
            lp.highs.setOptionValue("simplex_dual_edge_weight_strategy", 1)  # Devex
        out = lp.solve(np.concatenate([np.zeros(d + 2 * n), np.ones(2 * n)]))
        if out is None:
            raise VVOError("A trust-region LP of the exact-AC reference has no optimum.")
        return out[0][:d], out[1], lp.highs.getBasis()

    def _step_lp(self, v, jac, qg, radius):
        """min sum t, t >= |v + J dq - 1|, dq in the box and the trust region."""
        n, d = jac.shape
        a = np.vstack([np.hstack([-jac, np.eye(n)]), np.hstack([jac, np.eye(n)])])
        rlo = np.concatenate([v - 1, 1 - v])
        col_lo = np.concatenate([np.maximum(self.lo - qg, -radius), np.zeros(n)])
        col_hi = np.concatenate([np.minimum(self.hi - qg, radius), np.full(n, np.inf)])
        lp = HighsLP(a, rlo, np.full(2 * n, np.inf), col_lo, col_hi)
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
        basis = None
        for _ in range(self.max_steps):
            if self._linear is not None:
                dq, lp_value, basis = self._sparse_step_lp(qg, p, q, radius, basis)
            else:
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

    def solve(
        self,
        p,
        q,
        *,
        q0=None,
        load_scale=None,
        require_agreement: bool = True,
        throw: bool | None = None,
    ) -> VVOSolution:
        """The exact-AC optimum for one scenario (net loads `(N,)`), from `q0` (default 0);
        `load_scale` scales a multiphase feeder's own loads (see
        [`neogrid_jax.exact_power_flow`][]).

        With `require_agreement=False` two runs that disagree do not raise: the better one
        is returned with `status` "not_reproducible" (a local optimum, not a proven
        reference). `throw` is its deprecated old name (`throw` means a failed solve
        everywhere else).

        **Returns:**

        A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage; `status`
        is "optimal" and `gap` the difference of the two runs' objectives (at most 1e-6
        relative), or "not_reproducible" (only with `require_agreement=False`) with the
        larger gap.

        **Raises:**

        [`neogrid_jax.VVOError`][] if a power flow or step LP fails, or (with
        `require_agreement=True`) the two runs disagree.
        """
        require_agreement = renamed(
            require_agreement,
            throw,
            "ExactVVO.solve(throw=...)",
            "ExactVVO.solve(require_agreement=...)",
            True,
        )
        p, q = check_inputs(None, self.feeder, p, q)
        t0 = time.perf_counter()
        pj, qj = jnp.asarray(p), jnp.asarray(q)
        sj = None if load_scale is None else jnp.asarray(load_scale, pj.dtype)
        start = np.zeros(self.lo.size) if q0 is None else np.asarray(q0, dtype=np.float64)
        qg, f, v = self._run(start, pj, qj, sj)
        mid = 0.5 * (self.lo + self.hi)
        qg2, f2, v2 = self._run(mid - 0.25 * (qg - mid), pj, qj, sj)
        agree = abs(f2 - f) <= REFERENCE_RTOL * max(1.0, f)
        if not agree and require_agreement:
            raise VVOError(
                f"The exact-AC reference is not reproducible: two starts found {f:.9f} and "
                f"{f2:.9f} (more than {REFERENCE_RTOL:g} relative apart); `require_agreement=False` "
                "keeps the better one."
            )
        if f2 < f:
            qg, f, v, f2 = qg2, f2, v2, f
        status = "optimal" if agree else "not_reproducible"
        return VVOSolution(
            q_g=qg,
            v_model=v,
            objective=f,
            status=status,
            solve_time=time.perf_counter() - t0,
            n_binary=0,
            gap=abs(f2 - f),
        )


def _phasors(sol):
    """The complex bus voltages of a radial power flow solution."""
    return jax.lax.complex(sol.v * jnp.cos(sol.angle), sol.v * jnp.sin(sol.angle))


def vvo_reference(
    feeder: AbstractFeeder,
    p,
    q,
    *,
    q0=None,
    max_steps: int = 200,
    radius_tol: float = 1e-10,
    tol: float | None = None,
) -> VVOSolution:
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
    radius_tol = renamed(
        radius_tol, tol, "vvo_reference(tol=...)", "vvo_reference(radius_tol=...)", 1e-10
    )
    return ExactVVO(feeder, max_steps=max_steps, radius_tol=radius_tol).solve(p, q, q0=q0)
