"""VVO under forecast error: one set of setpoints for many scenarios.

The setpoints `q_g` are chosen before the loads are known, against `S` scenarios of them
(a forecast plus training-week errors, [`neogrid_jax.Forecast.scenarios`][]):

- **sample average** ([`StochasticVVO`][] with `epsilon=None`):

      min_{q_g}  (1/S) sum_s sum_i |v_{s,i}(q_g) - 1|,   q_min <= q_g <= q_max

  the surrogate written once per scenario with `q_g` shared: an LP for the linear models
  and a big-M MILP for the one-hidden-layer ReLU networks. Each scenario's units get
  their exact interval bounds over the `q_g` box; units fixed on or off there are folded
  into the rows (no variable, no binary), which keeps the MILP to the free units.
- **chance-constrained** (`epsilon=eps`): the same objective, subject to
  `P(v_min <= v_s <= v_max at every bus) >= 1 - eps` over the scenarios: a binary `y_s`
  per scenario relaxes its voltage rows by their exact big-M, with
  `sum_s y_s <= floor(eps S)` (the sample approximation of a joint chance constraint,
  Luedtke and Ahmed 2008). The guarantee is in-sample: at most `floor(eps S)` of the `S`
  scenarios leave the band at the returned `q_g`, on the surrogate. Out of sample it
  holds as far as the scenarios resemble what comes; the uncertainty benchmark measures
  that on held-out weeks. Where no `q_g` keeps enough scenarios in the band, the problem
  is solved with the fewest violating scenarios any `q_g` allows (`relaxed=True`).
- **exact AC** ([`ExactStochasticVVO`][]): the sample-average problem on the exact power
  flow, by sequential LPs with a trust region (each step the scenarios' Jacobians), as
  the exact-AC reference of [`neogrid_jax.ExactVVO`][] solves one scenario.

Every answer is verified against the model: the objective is recomputed at `q_g` from
the model's voltages in every scenario, and the chance constraint's count of violating
scenarios.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import highspy
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .._checks import check_pq
from .._errors import VVOError
from .._fixed_point import RESULTS, ResultCoded
from .._grids.base import AbstractFeeder
from .._highs import new_highs
from .._powerflow.base import exact_power_flow
from .._powerflow.linear import LinearModel
from .._surrogates import MLP, LeastSquares
from .._tree_mlp import TreeMLP
from .fast_path import BOUND_MARGIN
from .milp import model_voltages
from .relu import ReluNet
from .solution import VERIFY_TOL, var_limits

V_MIN, V_MAX = 0.95, 1.05


class StochasticSolution(ResultCoded, eqx.Module):
    """One schedule for `S` scenarios.

    **Fields:** `q_g` (MVAr per DER), `v_model` (the model's voltages at `q_g` in every
    scenario, `(S, N)`), `objective` (the mean over scenarios of `sum_i |v - 1|`),
    `status` (`"optimal"` or the solver's word), `solve_time` (s), `n_binary`, `n_rows`
    and `n_cols` (the problem's size), `gap` (relative MIP gap), `epsilon` (`None`
    without a chance constraint), `n_violating` (scenarios leaving `[v_min, v_max]` at
    `q_g` on the model), `allowed` (how many may: `floor(epsilon S)`, or more where
    `relaxed`) and `relaxed` (no `q_g` met the chance constraint; the fewest violating
    scenarios were allowed instead), `n_steps` (sequential LPs, exact AC only).
    """

    q_g: np.ndarray
    v_model: np.ndarray
    objective: float
    status: str = eqx.field(static=True)
    solve_time: float
    n_binary: int = 0
    n_rows: int = 0
    n_cols: int = 0
    gap: float = 0.0
    epsilon: float | None = None
    n_violating: int = 0
    allowed: int = 0
    relaxed: bool = False
    n_steps: int = 0
    stage_times: dict = eqx.field(default_factory=dict)

    @property
    def result(self) -> RESULTS:
        """`successful` for a proven optimum, `not_optimal` otherwise."""
        return RESULTS.successful if self.status == "optimal" else RESULTS.not_optimal


def check_epsilon(epsilon) -> float | None:
    """`epsilon` checked: `None`, or a number in (0, 1)."""
    if epsilon is None:
        return None
    if not (isinstance(epsilon, int | float | np.floating) and 0 < float(epsilon) < 1):
        raise ValueError(
            f"`epsilon` must lie in (0, 1) (the allowed violation probability), got {epsilon!r}."
        )
    return float(epsilon)


def check_scenarios(p, q, n_bus: int):
    """`(S, N)` scenarios as float64 numpy, finite, with `S >= 1`."""
    if np.ndim(p) == 2 and np.shape(p)[0] < 1:
        raise ValueError("`p`, `q` must hold at least one scenario (S >= 1).")
    return check_pq(p, q, n_bus, batch=True, finite=True, numpy=True)


class _Pieces:
    """Per scenario `v_s = c_s + M_s q_g + W_s h_s` with `h_s` the free units' outputs and
    their big-M rows; `W_s` is `None` for an affine model."""

    def __init__(self):
        self.c, self.m, self.w, self.units = [], [], [], []

    def add(self, c, m, w=None, unit=None):
        self.c.append(c)
        self.m.append(m)
        self.w.append(w)
        self.units.append(unit)  # (a_F, z0_F, L_F, U_F) or None


class StackedNet(ReluNet):
    """`S` copies of a one-hidden-layer ReLU surrogate sharing `q_g`, as one network: its
    hidden units and outputs are the scenarios' in turn (`W2` block diagonal), so that the
    sample-average objective is the stacked network's `sum |v - 1|` over `S`, and the
    single-scenario VVO's incumbent search and bound tightening apply to it unchanged."""

    def __init__(self, net: ReluNet, s: int):  # no super().__init__: built from `net`
        self.base, self.s = net, int(s)
        self.n, self.d, self.k = s * net.n, net.d, s * net.k
        self.a = np.tile(net.a, (s, 1))
        self.w2 = np.kron(np.eye(s), net.w2)
        self.g = None if net.g is None else np.tile(net.g, (s, 1))
        self.b2 = np.tile(net.b2, s)

    def z0(self, p, q) -> np.ndarray:
        """The stacked pre-activations at `q_g = 0` for `(S, N)` scenarios (and `b2`)."""
        z, b2 = [], []
        for ps, qs in zip(p, q):
            z.append(self.base.z0(ps, qs))
            b2.append(np.broadcast_to(self.base.b2, (self.base.n,)).copy())
        self.b2 = np.concatenate(b2)
        return np.concatenate(z)


def _affine_g(model, feeder: AbstractFeeder) -> np.ndarray:
    der = np.asarray(feeder.der_buses)
    if isinstance(model, LeastSquares):
        return -np.asarray(model.W)[:, feeder.n_bus + der]
    return np.asarray(model.X)[:, der]


class _Problem:
    """The stacked LP / MILP of `_Pieces`, solved in HiGHS (`highspy`) directly."""

    def __init__(self, pieces: _Pieces, lo, hi, epsilon, v_min, v_max):
        s, d = len(pieces.c), lo.size
        n = pieces.c[0].size
        self.s, self.n, self.d = s, n, d
        blocks, col_lo, col_hi, cost, integer = [], [list(lo)], [list(hi)], [np.zeros(d)], []
        r_lo, r_hi = [], []
        ncol = d
        unit_cols = []
        for k in range(s):  # the free units' h and b columns
            u = pieces.units[k]
            f = 0 if u is None else u[0].shape[0]
            unit_cols.append((ncol, f))
            col_lo.append(np.zeros(2 * f))
            col_hi.append(np.concatenate([np.maximum(u[3], 0.0), np.ones(f)]) if f else [])
            cost.append(np.zeros(2 * f))
            integer.append(np.arange(ncol + f, ncol + 2 * f))
            ncol += 2 * f
        t0 = ncol  # t+ then t-, (S, N) each
        ncol += 2 * s * n
        col_lo.append(np.zeros(2 * s * n))
        col_hi.append(np.full(2 * s * n, np.inf))
        cost.append(np.full(2 * s * n, 1.0 / s))
        y0 = ncol
        if epsilon is not None:
            ncol += s
            col_lo.append(np.zeros(s))
            col_hi.append(np.ones(s))
            cost.append(np.zeros(s))
            integer.append(np.arange(y0, y0 + s))
        self.ncol, self.t0, self.y0 = ncol, t0, y0
        self.pieces, self.unit_cols = pieces, unit_cols
        r = 0

        def block(mat, row0, col0):
            mat = sp.coo_matrix(mat)
            blocks.append((mat.row + row0, mat.col + col0, mat.data))

        eye = sp.eye(n, format="coo")
        vhi_all, vlo_all = [], []
        for k in range(s):
            c, m, w, u = pieces.c[k], pieces.m[k], pieces.w[k], pieces.units[k]
            h0, f = unit_cols[k]
            # the voltage rows: M q + W h - t+ + t- = 1 - c
            block(m, r, 0)
            if f:
                block(w, r, h0)
            block(-eye, r, t0 + k * n)
            block(eye, r, t0 + (s + k) * n)
            r_lo.append(1 - c)
            r_hi.append(1 - c)
            r += n
            mq_hi = np.maximum(m * lo, m * hi).sum(1)
            mq_lo = np.minimum(m * lo, m * hi).sum(1)
            vhi, vlo = c + mq_hi, c + mq_lo
            if f:
                a, z0, low, up = u
                wu = w * np.maximum(up, 0.0)
                vhi, vlo = vhi + np.maximum(wu, 0).sum(1), vlo + np.minimum(wu, 0).sum(1)
                fe = sp.eye(f, format="coo")
                # h - a q >= z0 ; h - a q - L b <= z0 - L ; h - U b <= 0
                block(-a, r, 0)
                block(fe, r, h0)
                r_lo.append(z0)
                r_hi.append(np.full(f, np.inf))
                r += f
                block(-a, r, 0)
                block(fe, r, h0)
                block(sp.diags(-low), r, h0 + f)
                r_lo.append(np.full(f, -np.inf))
                r_hi.append(z0 - low)
                r += f
                block(fe, r, h0)
                block(sp.diags(-up), r, h0 + f)
                r_lo.append(np.full(f, -np.inf))
                r_hi.append(np.zeros(f))
                r += f
            vhi_all.append(vhi)
            vlo_all.append(vlo)
        self.allowed = None
        self.v_min, self.v_max = v_min, v_max
        if epsilon is not None:
            for k in range(s):
                for sign, bound, reach in ((1.0, v_max, vhi_all[k]), (-1.0, v_min, vlo_all[k])):
                    # sign (t+ - t-) - M y <= sign (bound - 1), on the buses that can leave
                    big = sign * (reach - bound)
                    need = np.nonzero(big > 0)[0]
                    if need.size == 0:
                        continue
                    g = need.size
                    ri = r + np.arange(g)
                    blocks.append((ri, t0 + k * n + need, np.full(g, sign)))
                    blocks.append((ri, t0 + (s + k) * n + need, np.full(g, -sign)))
                    blocks.append((ri, np.full(g, y0 + k), -big[need]))
                    r_lo.append(np.full(g, -np.inf))
                    r_hi.append(np.full(g, sign * (bound - 1)))
                    r += g
            self.allowed = int(math.floor(epsilon * s + 1e-12))
            blocks.append((np.full(s, r), y0 + np.arange(s), np.ones(s)))
            r_lo.append([-np.inf])
            r_hi.append([float(self.allowed)])
            self.budget_row = r
            r += 1
        i, j, v = (np.concatenate(x) for x in zip(*blocks))
        self.a = sp.csc_matrix((v, (i, j)), shape=(r, ncol))
        self.row_lo, self.row_hi = np.concatenate(r_lo), np.concatenate(r_hi)
        self.col_lo, self.col_hi = np.concatenate(col_lo), np.concatenate(col_hi)
        self.cost = np.concatenate(cost)
        self.integer = (
            np.concatenate([np.asarray(x, dtype=np.int64) for x in integer])
            if integer
            else np.zeros(0, dtype=np.int64)
        )
        self.n_rows = r

    def point(self, q: np.ndarray) -> np.ndarray:
        """The problem's columns at the schedule `q` (a MIP start): each free unit's output
        and side, the deviations, and (with a chance constraint) the violating scenarios."""
        x = np.zeros(self.ncol)
        x[: self.d] = q
        pc = self.pieces
        for k in range(self.s):
            v = pc.c[k] + pc.m[k] @ q
            h0, f = self.unit_cols[k]
            if f:
                a, z0, _, _ = pc.units[k]
                z = z0 + a @ q
                h = np.maximum(z, 0.0)
                x[h0 : h0 + f], x[h0 + f : h0 + 2 * f] = h, z > 0
                v = v + pc.w[k] @ h
            x[self.t0 + k * self.n : self.t0 + (k + 1) * self.n] = np.maximum(v - 1, 0.0)
            x[self.t0 + (self.s + k) * self.n : self.t0 + (self.s + k + 1) * self.n] = np.maximum(
                1 - v, 0.0
            )
            if self.allowed is not None:
                x[self.y0 + k] = float(np.any((v > self.v_max) | (v < self.v_min)))
        return x

    def solve(
        self,
        cost=None,
        *,
        time_limit=None,
        mip_gap=1e-7,
        budget=None,
        start=None,
        cutoff=None,
        basis=None,
    ):
        """`(x, objective, status, gap)`; `status` "optimal", "infeasible" or HiGHS's word.
        `start`: a schedule `q` to start the MIP from; `cutoff`: HiGHS's `objective_bound`;
        `basis`: an LP's starting basis (the last one is kept in `last_basis`)."""
        h = new_highs()
        lp = highspy.HighsLp()
        a = self.a
        lp.num_col_, lp.num_row_ = a.shape[1], a.shape[0]
        lp.col_cost_ = self.cost if cost is None else cost
        inf = highspy.kHighsInf
        fin = lambda x: np.clip(x, -inf, inf)  # noqa: E731
        lp.col_lower_, lp.col_upper_ = fin(self.col_lo), fin(self.col_hi)
        row_hi = self.row_hi.copy()
        if budget is not None:
            row_hi[self.budget_row] = float(budget)
        lp.row_lower_, lp.row_upper_ = fin(self.row_lo), fin(row_hi)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = a.indptr.astype(np.int32)
        lp.a_matrix_.index_ = a.indices.astype(np.int32)
        lp.a_matrix_.value_ = a.data
        if self.integer.size:
            kinds = [highspy.HighsVarType.kContinuous] * a.shape[1]
            for j in self.integer:
                kinds[int(j)] = highspy.HighsVarType.kInteger
            lp.integrality_ = kinds
        h.passModel(lp)
        if not self.integer.size:
            # an LP: primal simplex without presolve (0.18 s against 0.36 s for the
            # 1,920-row sample average of 1-MV-rural's 20 scenarios), from `basis` if given
            h.setOptionValue("simplex_strategy", 4)
            h.setOptionValue("presolve", "off")
            if basis is not None:
                h.setBasis(basis)
        if start is not None and self.integer.size:
            warm = highspy.HighsSolution()
            warm.col_value = list(self.point(start))
            warm.value_valid = True
            h.setSolution(warm)
        if cutoff is not None:
            h.setOptionValue("objective_bound", float(cutoff))
        h.setOptionValue("mip_rel_gap", float(mip_gap))
        h.setOptionValue("mip_abs_gap", 1e-10)
        if time_limit is not None:
            h.setOptionValue("time_limit", float(time_limit))
        h.run()
        status = h.getModelStatus()
        info = h.getInfo()
        if status == highspy.HighsModelStatus.kInfeasible:
            return None, np.inf, "infeasible", 0.0
        word = (
            "optimal"
            if status == highspy.HighsModelStatus.kOptimal
            else h.modelStatusToString(status)
        )
        if word != "optimal" and info.primal_solution_status != 2:  # no feasible point
            return None, np.inf, word, 0.0
        x = np.asarray(h.getSolution().col_value, dtype=np.float64)
        if not self.integer.size:
            self.last_basis = h.getBasis()
        gap = float(getattr(info, "mip_gap", 0.0)) if self.integer.size else 0.0
        return x, float(info.objective_function_value), word, gap if np.isfinite(gap) else 0.0


class StochasticVVO:
    """Sample-average or chance-constrained VVO on a surrogate (see the module's text).

    **Arguments:**

    - `model`: `LinDistFlow`, `MultiphaseLinear`, `LeastSquares` (an LP) or a
        one-hidden-layer ReLU `MLP` or `TreeMLP` (a MILP).
    - `feeder`: the feeder (DER buses and var limits).
    - `epsilon`: the allowed violation probability of the chance constraint, in (0, 1),
        or `None` for the sample-average problem alone.
    - `v_min`, `v_max`: the band of the chance constraint (p.u.).

    **Raises:**

    `ValueError` for a model of another kind or size, or `epsilon` outside (0, 1).
    """

    def __init__(
        self,
        model,
        feeder: AbstractFeeder,
        *,
        epsilon: float | None = None,
        v_min: float = V_MIN,
        v_max: float = V_MAX,
    ):
        self.epsilon = check_epsilon(epsilon)
        if not (0 < v_min < v_max):
            raise ValueError(f"`v_min` < `v_max` must hold, got {v_min}, {v_max}.")
        model_n = getattr(model, "n_bus", None)
        if model_n is not None and model_n != feeder.n_bus:
            raise ValueError(f"The model has {model_n} buses but the feeder has {feeder.n_bus}.")
        self.model, self.feeder, self.v_min, self.v_max = model, feeder, v_min, v_max
        self.lo, self.hi = var_limits(feeder)
        if isinstance(model, LinearModel | LeastSquares):
            self.net, self.g, self._c = None, _affine_g(model, feeder), model_voltages(model)
        elif isinstance(model, MLP | TreeMLP):
            if isinstance(model, MLP) and len(model.weights) != 2:
                raise ValueError(
                    f"`model`: the MILP supports one hidden layer; got hidden={model.hidden}."
                )
            self.net = ReluNet(model, feeder)
        else:
            raise ValueError(
                f"`model` must be LinDistFlow, MultiphaseLinear, LeastSquares or a "
                f"one-hidden-layer ReLU network; got {type(model).__name__}."
            )

    def _pieces(self, p, q, bounds=None) -> _Pieces:
        """Each scenario's affine piece; for a ReLU network its free units under `bounds`
        (`(low, up)`, `(S, k)`; default the exact interval bounds over the `q_g` box)."""
        out = _Pieces()
        for i, (ps, qs) in enumerate(zip(p, q)):
            if self.net is None:
                out.add(self._c(ps, qs), self.g)
                continue
            net = self.net
            z0 = net.z0(ps, qs)
            if bounds is None:
                low, up = net.interval_bounds(z0, self.lo, self.hi)
            else:
                low, up = bounds[0][i], bounds[1][i]
            act, free = low >= 0, (low < 0) & (up > 0)
            w2 = net.w2
            c = w2[:, act] @ z0[act] + net.b2
            m = w2[:, act] @ net.a[act] + (0.0 if net.g is None else net.g)
            unit = (net.a[free], z0[free], low[free], up[free])
            out.add(c, np.asarray(m), w2[:, free], unit if free.any() else None)
        return out

    def _local(self, p, q, stacked: StackedNet, z0, start, deadline=None):
        """A local optimum of the sample average on the network: sequential LPs, each on
        the linear pieces the scenarios are in at the current `q_g` (see `trust_region`)."""

        def objective(qg):
            v = stacked.voltages(z0, qg).reshape(p.shape[0], -1)
            return float(np.mean(np.abs(v - 1).sum(1))), v

        def linearise(qg, v):
            on = (z0 + stacked.a @ qg > 0).reshape(p.shape[0], -1)
            return self._pieces(p, q, (np.where(on, 0.0, -1.0), np.where(on, 1.0, 0.0)))

        return trust_region(objective, linearise, self.lo, self.hi, start, deadline=deadline)

    def voltages(self, p, q, q_g) -> np.ndarray:
        """The model's voltages `(S, N)` at `q_g` in every scenario."""
        der = np.asarray(self.feeder.der_buses)
        qn = np.asarray(q, dtype=np.float64).copy()
        qn[:, der] -= q_g
        f = jax.vmap(self.model)
        return np.asarray(f(jnp.asarray(p), jnp.asarray(qn)), dtype=np.float64)

    def solve(
        self,
        p,
        q,
        *,
        time_limit: float | None = None,
        mip_gap: float = 1e-7,
        verify: bool = True,
        sample_average: StochasticSolution | None = None,
    ) -> StochasticSolution:
        """One schedule `q_g` for the scenarios `p`, `q` (`(S, N)`, MW / MVAr).

        **Returns:**

        A verified [`neogrid_jax.StochasticSolution`][].

        **Raises:**

        `ValueError` for scenarios of the wrong shape or `S < 1`; `VVOError` if HiGHS
        ends without a schedule or the answer fails verification.
        """
        p, q = check_scenarios(p, q, self.feeder.n_bus)
        t0 = time.perf_counter()
        if self.epsilon is None:
            return self._sample_average(p, q, t0, time_limit, mip_gap, verify)
        # The sample average's schedule first: where it keeps enough scenarios in the band
        # it solves the chance-constrained problem too (same objective, a larger set).
        base = sample_average
        if base is None:
            # the same problem without the constraint (its binaries and rows)
            base = self._sample_average(p, q, t0, time_limit, mip_gap, verify)
        elif base.epsilon is not None or np.shape(base.v_model) != p.shape:
            raise ValueError(
                "`sample_average` must be the sample-average solution of these scenarios."
            )
        else:  # checked: it must be the sample average's answer for these scenarios
            v = self.voltages(p, q, base.q_g)
            if np.max(np.abs(v - base.v_model)) > VERIFY_TOL:
                raise ValueError("`sample_average` was solved for other scenarios.")
        allowed = int(math.floor(self.epsilon * p.shape[0] + 1e-12))
        times = {"sample_average": base.solve_time}
        if base.n_violating <= allowed:
            return dataclasses.replace(
                base,
                epsilon=self.epsilon,
                allowed=allowed,
                solve_time=time.perf_counter() - t0,
                stage_times=times,
            )
        t1 = time.perf_counter()
        prob = _Problem(self._pieces(p, q), self.lo, self.hi, self.epsilon, self.v_min, self.v_max)
        left = _left(time_limit, t0)
        x, obj, status, gap = prob.solve(time_limit=left, mip_gap=mip_gap)
        relaxed = False
        if status == "infeasible":
            # the fewest violating scenarios any q_g allows, then the best schedule there
            few = np.zeros(prob.ncol)
            few[prob.y0 : prob.y0 + prob.s] = 1.0
            xf, kf, st, _ = prob.solve(
                few, time_limit=_left(time_limit, t0), mip_gap=0.0, budget=float(prob.s)
            )
            if xf is None:
                raise VVOError(f"The chance-constrained VVO found no schedule ({st}).")
            allowed, relaxed = int(round(kf)), True
            x, obj, status, gap = prob.solve(
                time_limit=_left(time_limit, t0),
                mip_gap=mip_gap,
                budget=allowed,
                start=xf[: prob.d],
            )
        times["chance_milp"] = time.perf_counter() - t1
        if x is None:  # out of time before any schedule in the budget: the sample average's
            return dataclasses.replace(
                base,
                epsilon=self.epsilon,
                allowed=base.n_violating,
                relaxed=True,
                status=status,
                solve_time=time.perf_counter() - t0,
                stage_times=times,
            )
        return self._finish(
            p, q, prob, x, obj, status, gap, t0, times, verify, allowed=allowed, relaxed=relaxed
        )

    def _sample_average(self, p, q, t0, time_limit, mip_gap, verify) -> StochasticSolution:
        start = cutoff = None
        n_steps, times = 0, {}
        if self.net is not None:
            # a local optimum first (sequential LPs on the network's pieces): the MILP's start
            # and cutoff
            stacked = StackedNet(self.net, p.shape[0])
            z0 = stacked.z0(p, q)
            # the local stage takes at most half the time limit
            deadline = None if time_limit is None else t0 + 0.5 * time_limit
            start, f_loc, _, n_steps = self._local(
                p, q, stacked, z0, np.zeros(self.lo.size), deadline
            )
            cutoff = f_loc + BOUND_MARGIN * (1 + f_loc)
            times["local"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        prob = _Problem(self._pieces(p, q), self.lo, self.hi, None, self.v_min, self.v_max)
        x, obj, status, gap = prob.solve(
            time_limit=_left(time_limit, t0), mip_gap=mip_gap, start=start, cutoff=cutoff
        )
        times["milp" if self.net is not None else "lp"] = time.perf_counter() - t1
        if x is None and start is not None and status != "infeasible":
            # out of time before the MILP improved on the local optimum: keep that, no bound
            x, obj, gap = prob.point(start), f_loc, float("nan")
        if x is None:
            raise VVOError(f"The stochastic VVO problem ended {status!r} without a schedule.")
        return self._finish(
            p, q, prob, x, obj, status, gap, t0, times, verify, n_steps=n_steps, epsilon=None
        )

    def _finish(
        self,
        p,
        q,
        prob,
        x,
        obj,
        status,
        gap,
        t0,
        times,
        verify,
        *,
        allowed=0,
        relaxed=False,
        n_steps=0,
        epsilon="own",
    ) -> StochasticSolution:
        """The verified solution at `x`; `epsilon` its chance constraint (the problem's own,
        or `None` for the sample average a chance-constrained solve starts from)."""
        epsilon = self.epsilon if epsilon == "own" else epsilon
        q_g = np.clip(x[: prob.d], self.lo, self.hi)
        v = self.voltages(p, q, q_g)
        sol = StochasticSolution(
            q_g,
            v,
            float(np.mean(np.abs(v - 1).sum(1))),
            status,
            time.perf_counter() - t0,
            int(prob.integer.size),
            prob.n_rows,
            prob.ncol,
            gap,
            epsilon,
            n_violating(v, self.v_min, self.v_max),
            allowed,
            relaxed,
            n_steps,
            times,
        )
        if verify:
            self._verify(sol, obj, prob.s)
        return sol

    def _verify(self, sol: StochasticSolution, solver_objective: float, s: int) -> None:
        tol = VERIFY_TOL * max(1, self.feeder.n_bus)
        if sol.status == "optimal" and abs(sol.objective - solver_objective) > tol:
            raise VVOError(
                f"Verification failed: at the returned q_g the model's mean deviation is "
                f"{sol.objective:.9g}, the solver's {solver_objective:.9g} (a wrong 'optimal'?)."
            )
        if sol.epsilon is not None and sol.status == "optimal":
            loose = n_violating(sol.v_model, self.v_min - VERIFY_TOL, self.v_max + VERIFY_TOL)
            if loose > sol.allowed:
                raise VVOError(
                    f"Verification failed: {loose} of {s} scenarios leave the band at "
                    f"the returned q_g, {sol.allowed} allowed."
                )


def _left(time_limit, t0):
    """The seconds left of `time_limit` since `t0` (at least 0.1), or `None`."""
    return None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 0.1)


def n_violating(v, v_min: float = V_MIN, v_max: float = V_MAX) -> int:
    """How many rows of `v` `(S, N)` leave `[v_min, v_max]` at some bus."""
    v = np.asarray(v)
    return int(np.sum(np.any((v > v_max) | (v < v_min), axis=1)))


class ExactStochasticVVO:
    """The sample-average VVO on the exact AC power flow: sequential LPs with a trust region.

    Each step linearises every scenario's exact voltages at the current `q_g` (their
    Jacobians, from the differentiable power flow), solves the sample-average LP within
    the var limits and a box trust region, and accepts the step if the exact mean
    deviation falls (else the region shrinks), until the region is below `radius_tol` or
    the predicted decrease below 1e-13. A local method, as [`neogrid_jax.ExactVVO`][].

    **Arguments:**

    - `feeder`: the feeder; `max_steps`: LP steps; `radius_tol`: the final radius (MVAr).
    """

    def __init__(self, feeder: AbstractFeeder, *, max_steps: int = 100, radius_tol: float = 1e-8):
        self.feeder, self.max_steps, self.radius_tol = feeder, int(max_steps), float(radius_tol)
        self.lo, self.hi = var_limits(feeder)
        der = jnp.asarray(feeder.der_buses)

        def volts(qg, p, q):
            return exact_power_flow(feeder, p, q.at[der].add(-qg)).v

        self._volts = jax.jit(jax.vmap(volts, in_axes=(None, 0, 0)))
        self._jac = jax.jit(jax.vmap(jax.jacrev(volts), in_axes=(None, 0, 0)))

    def _objective(self, qg, p, q):
        v = np.asarray(self._volts(jnp.asarray(qg), p, q))
        if not np.all(np.isfinite(v)):
            return np.inf, v
        return float(np.mean(np.abs(v - 1).sum(1))), v

    def solve(self, p, q, *, q0=None) -> StochasticSolution:
        """The exact-AC sample-average schedule for `(S, N)` scenarios, from `q0` (default 0).

        **Raises:**

        `ValueError` for scenarios of the wrong shape or a bad `q0`; `VVOError` if a power
        flow or step LP fails.
        """
        p, q = check_scenarios(p, q, self.feeder.n_bus)
        t0 = time.perf_counter()
        pj, qj = jnp.asarray(p), jnp.asarray(q)
        start = np.zeros(self.lo.size) if q0 is None else np.asarray(q0, dtype=np.float64)
        if start.shape != self.lo.shape or not np.all(np.isfinite(start)):
            raise ValueError(
                f"`q0` must be finite, of shape ({self.lo.size},) (one setpoint per "
                f"DER); got shape {start.shape}."
            )

        def objective(qg):
            return self._objective(qg, pj, qj)

        def linearise(qg, v):
            jac = np.asarray(self._jac(jnp.asarray(qg), pj, qj))
            pieces = _Pieces()
            for k in range(p.shape[0]):
                pieces.add(v[k] - jac[k] @ qg, jac[k])
            return pieces

        qg, f, v, steps = trust_region(
            objective, linearise, self.lo, self.hi, start, self.max_steps, self.radius_tol
        )
        return StochasticSolution(
            qg, v, f, "optimal", time.perf_counter() - t0, n_violating=n_violating(v), n_steps=steps
        )


def trust_region(
    objective,
    linearise,
    lo,
    hi,
    start,
    max_steps: int = 100,
    radius_tol: float = 1e-8,
    deadline: float | None = None,
):
    """Sequential LPs with a box trust region for a sample-average VVO.

    `objective(q) -> (mean deviation, v (S, N))`; `linearise(q, v) -> _Pieces` affine
    pieces valid near `q`. Each step solves the pieces' sample-average LP within the var
    limits and the region, accepts the step if the objective falls (the region doubles
    after a good full step) and else quarters the region, until it is below `radius_tol`
    or the predicted decrease below 1e-13, or `time.perf_counter()` passes `deadline`.
    Returns `(q, objective, v, steps)`.

    **Raises:**

    `VVOError` if the objective is not finite at the start or a step LP fails.
    """
    qg = np.clip(start, lo, hi)
    f, v = objective(qg)
    if not np.isfinite(f):
        raise VVOError(
            "The objective at the sequential LPs' start is not finite (a power flow "
            "that did not converge?)."
        )
    radius = 0.1 * float(np.max(hi - lo))
    steps, basis = 0, None
    while steps < max_steps:
        steps += 1
        box_lo, box_hi = np.maximum(lo, qg - radius), np.minimum(hi, qg + radius)
        step_lp = _Problem(linearise(qg, v), box_lo, box_hi, None, V_MIN, V_MAX)
        x, lp_value, status, _ = step_lp.solve(basis=basis)  # from the last step's basis
        if x is None and basis is not None:  # once more from scratch
            x, lp_value, status, _ = step_lp.solve()
        basis = getattr(step_lp, "last_basis", None)
        if x is None:
            raise VVOError(f"A trust-region LP of the sequential LPs ended {status!r}.")
        cand = np.clip(x[: lo.size], lo, hi)
        fc, vc = objective(cand)
        predicted = f - lp_value
        if fc < f - 1e-14:
            ratio = (f - fc) / max(predicted, 1e-300)
            full = np.max(np.abs(cand - qg)) > 0.9 * radius
            qg, f, v = cand, fc, vc
            if ratio > 0.75 and full:
                radius *= 2.0
        else:
            radius *= 0.25
        if radius < radius_tol or predicted < 1e-13:
            break
        if deadline is not None and time.perf_counter() > deadline:
            break
    return qg, f, v, steps
