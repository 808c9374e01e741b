"""Volt-var optimisation: the surrogate embedded in an LP / big-M MILP (cvxpy + HiGHS).

    min_{q_g}  sum_i |v_i - 1|   s.t.  v = f(p, q - q_g|_D),  q_min <= q_g <= q_max

For LinDistFlow and least squares `f` is affine in `q_g` (an LP). For the one-hidden-layer
ReLU network each hidden unit `h = relu(z)`, `z` affine in `q_g`, gets exact pre-activation
bounds `[L, U]` over the `q_g` box (interval arithmetic is exact for one layer); units with
`L >= 0` or `U <= 0` are linear there and get no binary, the others the big-M constraints
`h >= z, h >= 0, h <= z - L (1 - b), h <= U b`. The objective is `sum (t+ + t-)` with
`v - 1 = t+ - t-`, `t+, t- >= 0`. Each problem is built once with cvxpy Parameters (DPP)
and re-solved per scenario; every answer is verified against the surrogate itself.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._feeder import Feeder
from ._highs import DenseLP, silence_highs_banner
from ._metrics import SolveError, Table, deviation_table
from ._multiphase import MultiphaseLinear, exact_voltages
from ._progress import progress_bar
from ._surrogates import MLP, LeastSquares, LinDistFlow

VERIFY_TOL = 1e-6
BOUND_MARGIN = 1e-7  # slack on LP-derived bounds and cutoffs (HiGHS's tolerances are 1e-7)
MIP_ABS_GAP = 1e-10
REFERENCE_RTOL = 1e-6  # how far the exact-AC reference's two starts may disagree


@dataclasses.dataclass(frozen=True)
class VVOSolution:
    """One VVO solve.

    **Fields:** `q_g` (MVAr per DER), `v_model` (the surrogate's voltages at `q_g`),
    `objective` (sum |v_model - 1|), `status`, `solve_time` (s, every stage included),
    `n_binary` (binaries free in the MILP that was solved), `gap` (relative MIP gap),
    `n_binary_interval` (binaries the interval bounds alone would leave free), `fallback`
    (a check of the fast path failed and the plain interval-bound MILP gave the answer),
    `stage_times` (seconds per stage: `incumbent`, `tighten`, `milp`), `n_bound_lp`
    (bound-tightening LPs solved) and `n_dual_settled` (units their duals settled).
    """

    q_g: np.ndarray
    v_model: np.ndarray
    objective: float
    status: str
    solve_time: float
    n_binary: int
    gap: float
    n_binary_interval: int = 0
    fallback: bool = False
    stage_times: dict = dataclasses.field(default_factory=dict)
    n_bound_lp: int = 0
    n_dual_settled: int = 0


@contextlib.contextmanager
def _quiet_cvxpy():
    """cvxpy 1.8 finds a sum's shape by summing `np.empty(shape)`, whose garbage may hold
    NaNs: a spurious "invalid value encountered in reduce". Silence that one warning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "invalid value encountered in reduce", RuntimeWarning)
        yield


class VVOError(SolveError):
    """A VVO solve failed: infeasible, no incumbent, solver error, or failed verification."""


class _FastPathError(Exception):
    """A check of the incumbent / bound-tightening stages failed (never leaves this module)."""


def _affine_in_qg(model, feeder: Feeder):
    """(v = c(p, q) + G q_g): returns (c function, G) for affine models."""
    der = np.asarray(feeder.der_buses)
    n = feeder.n_bus
    if isinstance(model, LinDistFlow | MultiphaseLinear):
        g = np.asarray(model.X)[:, der]
    elif isinstance(model, LeastSquares):
        g = -np.asarray(model.W)[:, n + der]
    else:
        return None

    def c(p, q):
        return np.asarray(model(jnp.asarray(p), jnp.asarray(q)))

    return c, g


def _check_inputs(model, feeder, p, q):
    n = feeder.n_bus
    model_n = getattr(model, "n_bus", None)
    if model_n is not None and model_n != n:
        raise ValueError(f"The model has {model_n} buses but the feeder has {n}.")
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.shape != (n,) or q.shape != (n,):
        raise ValueError(f"`p` and `q` must have shape ({n},); got {p.shape} and {q.shape}.")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("`p` and `q` must be finite.")
    return p, q


def _var_limits(feeder) -> tuple[np.ndarray, np.ndarray]:
    """The feeder's DER var limits `(q_min, q_max)`, checked."""
    lo = np.asarray(feeder.q_min, dtype=np.float64)
    hi = np.asarray(feeder.q_max, dtype=np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("The feeder's var limits `q_min`, `q_max` must be finite.")
    if np.any(lo > hi):
        raise ValueError("The feeder's var limits are inverted (`q_min` > `q_max`).")
    return lo, hi


class _ReluNet:
    """The one-hidden-layer network as VVO sees it: `z = z0 + A q_g`, `v = W2 relu(z) + b2`."""

    def __init__(self, model: MLP, feeder: Feeder):
        w1, b1, w2, b2 = (np.asarray(a, dtype=np.float64) for a in model.affine_relu())
        n = feeder.n_bus
        der = np.asarray(feeder.der_buses)
        self.w1, self.b1, self.w2, self.b2 = w1, b1, w2, b2
        self.a = -w1[:, n + der]  # z = z0 + A q_g (the DERs' injections lower the net q)
        self.k, self.n, self.d = w1.shape[0], n, der.size

    def z0(self, p, q) -> np.ndarray:
        return self.w1 @ np.concatenate([p, q]) + self.b1

    def interval_bounds(self, z0, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Exact pre-activation bounds over the q_g box (one layer: interval arithmetic)."""
        a = self.a
        return z0 + np.minimum(a * lo, a * hi).sum(1), z0 + np.maximum(a * lo, a * hi).sum(1)

    def objective(self, z0, qg) -> float:
        v = self.w2 @ np.maximum(z0 + self.a @ qg, 0.0) + self.b2
        return float(np.sum(np.abs(v - 1)))


class _Relaxation(DenseLP):
    """The LP relaxation, with units fixed in place as bound tightening proves them.

    It keeps its own copy of the rows and bounds, with finite bounds on every column that
    hold at every feasible point (`h_j <= max(U_j, 0)`, `t_i <= cutoff`), for Lagrangian
    bounds from any LP's duals (`lagrangian_bounds`).
    """

    unit_row: dict
    h_col: int
    t_col: int
    a: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    col_lo: np.ndarray
    col_hi: np.ndarray  # finite: implied bounds where the LP's own are infinite

    def fix_active(self, j: int, z0_j: float) -> None:
        """`h_j = z_j`: the unit's row `h_j - A_j q >= z0_j` becomes an equality."""
        r = self.unit_row[j]
        self.highs.changeRowBounds(r, z0_j, z0_j)
        self.row_lo[r] = self.row_hi[r] = z0_j

    def set_cutoff(self, cutoff: float) -> None:
        """`sum t <= cutoff` (the last row); the basis stays primal feasible if the last
        optimum meets it."""
        import highspy

        self.highs.changeRowBounds(self.row_lo.size - 1, -highspy.kHighsInf, cutoff)
        self.row_hi[-1] = cutoff
        self.col_hi[self.t_col :] = cutoff  # 0 <= t_i <= sum t

    def set_triangle(self, j: int, a_j: np.ndarray, z0_j: float, low_j: float, up_j: float) -> None:
        """Rewrite unit `j`'s upper triangle row for new bounds `[low_j, up_j]` (in place: the
        basis is kept)."""
        r = self.tri_row[j]
        s = up_j / (up_j - low_j)
        d = a_j.size
        for c in range(d):
            self.highs.changeCoeff(r, c, -s * a_j[c])
        self.a[r, :d] = -s * a_j
        rhs = s * (z0_j - low_j)
        self.highs.changeRowBounds(r, -np.inf, rhs)
        self.row_hi[r] = rhs
        self.col_hi[self.h_col + j] = min(
            self.col_hi[self.h_col + j], up_j + BOUND_MARGIN * (1 + abs(up_j))
        )
        self.tri_bounds[j] = (low_j, up_j)

    def fix_inactive(self, j: int) -> None:
        """`h_j = 0`."""
        self.highs.changeColBounds(self.h_col + j, 0.0, 0.0)
        self.col_lo[self.h_col + j] = self.col_hi[self.h_col + j] = 0.0

    def lagrangian_bounds(self, costs: np.ndarray, y: np.ndarray, cols=None, *,
                          scale: bool = True) -> np.ndarray:  # fmt: skip
        """Lower bounds on `min c x` over the LP, one per row `c` of `costs`, from row
        multipliers `y` (any: they are clipped to the signs the row bounds allow).

        `costs` holds the objectives' entries on the columns `cols` (default: all); the
        other entries are zero. Weak duality: for feasible `x`,
        `c x = (c - A^T y) x + y A x`, and each term is bounded below by the column and row
        bounds. Valid whatever `y` is; tight when `y` is the optimal dual of a similar
        objective. With `scale`, each bound is the best over the multipliers `beta y`,
        `beta >= 0`: the bound is concave and piecewise linear in `beta`, with breakpoints
        where a column's reduced cost `c_k - beta (A^T y)_k` changes sign, so its maximum is
        at the breakpoint where the slope turns negative. That adapts one objective's dual
        to an objective of another scale or direction.
        """
        y = np.where(np.isfinite(self.row_lo), y, np.minimum(y, 0.0))
        y = np.where(np.isfinite(self.row_hi), y, np.maximum(y, 0.0))
        with np.errstate(invalid="ignore"):  # 0 * inf: a zero multiplier on an open side
            rows = np.where(y > 0, y * self.row_lo, np.where(y < 0, y * self.row_hi, 0.0))
        g = self.a.T @ y
        used = np.zeros(g.size, dtype=bool)
        used[slice(None) if cols is None else cols] = True
        lo, hi = self.col_lo, self.col_hi
        # The bound at beta: beta * slope + sum over the used columns (linear elsewhere).
        slope = rows.sum() + np.minimum(-g[~used] * lo[~used], -g[~used] * hi[~used]).sum()
        gu, lu, hu = g[used], lo[used], hi[used]

        def at(beta):
            r = costs - beta[:, None] * gu
            return beta * slope + np.minimum(r * lu, r * hu).sum(axis=1)

        best = at(np.ones(costs.shape[0]))
        if not scale:
            return best
        with np.errstate(divide="ignore", invalid="ignore"):
            beta = costs / gu  # column k's breakpoint (units, columns)
        beta = np.where(np.isfinite(beta) & (beta > 0), beta, np.inf)
        # The slope just above beta = 0, and its drop at each breakpoint (concavity).
        d0 = slope - np.where((costs > 0) | ((costs == 0) & (gu < 0)), lu, hu) @ gu
        order = np.argsort(beta, axis=1)
        rows_i = np.arange(costs.shape[0])[:, None]
        drop = np.where(np.isfinite(beta), np.abs(gu) * (hu - lu), 0.0)[rows_i, order]
        k = np.argmax(d0[:, None] - np.cumsum(drop, axis=1) <= 0, axis=1)  # slope <= 0 there
        b_star = np.where(d0 > 0, beta[rows_i[:, 0], order[rows_i[:, 0], k]], 0.0)
        return np.maximum(best, at(np.where(np.isfinite(b_star), b_star, 1.0)))


class _FastPath:
    """The stages before the MILP: a cheap incumbent and bound tightening under its cutoff.

    All LPs are dense and small and are solved directly in HiGHS. The relaxation is the
    big-M MILP with binaries relaxed (per free unit the triangle `h >= 0, h >= z,
    h <= U (z - L) / (U - L)`), over variables `[q_g, h, t+, t-]` with `v - 1 = t+ - t-`
    (one dense row per bus: with `t >= v - 1, t >= 1 - v` instead, each bound LP takes about
    40 % more simplex iterations); a region LP fixes an activation pattern and optimises
    over that linear piece of the network, over `[q_g, t+, t-]`.
    """

    def __init__(self, net: _ReluNet, lo, hi, *, rounds: int, max_moves: int = 20,
                 lagrangian: bool = True):  # fmt: skip
        self.net, self.lo, self.hi = net, lo, hi
        self.rounds, self.max_moves, self.lagrangian = rounds, max_moves, lagrangian
        self._warm = None  # (relaxation LP, low, up) of the last incumbent search

    # ---- the relaxation -------------------------------------------------------------------
    def relaxation(self, z0, low, up, cutoff) -> DenseLP:
        net = self.net
        k, n, d = net.k, net.n, net.d
        active, inactive = low >= 0, up <= 0
        free = ~(active | inactive)
        rows, rlo, rhi = [], [], []
        eye_k = np.eye(k)
        for j in np.nonzero(~inactive)[0]:  # h_j - A_j q >= z0_j (= for active units)
            rows.append(np.concatenate([-net.a[j], eye_k[j], np.zeros(2 * n)]))
            rlo.append(z0[j])
            rhi.append(z0[j] if active[j] else np.inf)
        for j in np.nonzero(free)[0]:  # h_j - s A_j q <= s (z0_j - L_j), s = U / (U - L)
            s = up[j] / (up[j] - low[j])
            rows.append(np.concatenate([-s * net.a[j], eye_k[j], np.zeros(2 * n)]))
            rlo.append(-np.inf)
            rhi.append(s * (z0[j] - low[j]))
        eye_n = np.eye(n)
        rows += list(np.hstack([np.zeros((n, d)), net.w2, -eye_n, eye_n]))  # v - 1 = t+ - t-
        rlo += list(1 - net.b2)
        rhi += list(1 - net.b2)
        rows.append(np.concatenate([np.zeros(d + k), np.ones(2 * n)]))  # sum t <= cutoff
        rlo.append(-np.inf)
        rhi.append(cutoff)
        h_hi = np.where(inactive, 0.0, np.inf)
        col_lo = np.concatenate([self.lo, np.zeros(k), np.zeros(2 * n)])
        col_hi = np.concatenate([self.hi, h_hi, np.full(2 * n, np.inf)])
        a, rlo, rhi = np.asarray(rows), np.asarray(rlo), np.asarray(rhi)
        lp = _Relaxation(a, rlo, rhi, col_lo, col_hi)
        lp.unit_row = {int(j): r for r, j in enumerate(np.nonzero(~inactive)[0])}
        n_unit = len(lp.unit_row)
        lp.tri_row = {int(j): n_unit + r for r, j in enumerate(np.nonzero(free)[0])}
        lp.tri_bounds = {int(j): (low[j], up[j]) for j in np.nonzero(free)[0]}
        lp.h_col, lp.t_col = d, d + k
        lp.a, lp.row_lo, lp.row_hi = a, rlo.copy(), rhi.copy()
        h_max = np.maximum(up, 0.0) + BOUND_MARGIN * (1 + np.abs(up))  # h_j <= z_j^+ <= U_j^+
        t_max = cutoff if np.isfinite(cutoff) else np.inf  # 0 <= t_i <= sum t <= cutoff
        lp.col_lo = col_lo.copy()
        lp.col_hi = np.concatenate([self.hi, np.where(inactive, 0.0, h_max), np.full(2 * n, t_max)])
        return lp

    # ---- the incumbent -------------------------------------------------------------------
    def region_lp(self, z0, pattern, free):
        """min sum |v - 1| over the linear piece where the free units follow `pattern`."""
        net = self.net
        n, d = net.n, net.d
        s = pattern.astype(np.float64)
        c = net.w2 @ (s * z0) + net.b2
        g = net.w2 @ (s[:, None] * net.a)
        fr = np.nonzero(free)[0]
        sign = np.where(pattern[fr], 1.0, -1.0)  # active: A q >= -z0; inactive: -A q >= z0
        eye_n = np.eye(n)
        a = np.vstack([
            np.hstack([g, -eye_n, eye_n]),  # v - 1 = t+ - t-
            np.hstack([sign[:, None] * net.a[fr], np.zeros((fr.size, 2 * n))]),
        ])  # fmt: skip
        rlo = np.concatenate([1 - c, -sign * z0[fr]])
        rhi = np.concatenate([1 - c, np.full(fr.size, np.inf)])
        lp = DenseLP(a, rlo, rhi, np.concatenate([self.lo, np.zeros(2 * n)]),
                     np.concatenate([self.hi, np.full(2 * n, np.inf)]))  # fmt: skip
        lp.highs.setOptionValue("presolve", "off")  # small and dense: presolve costs more
        out = lp.solve(np.concatenate([np.zeros(d), np.ones(2 * n)]))
        return None if out is None else (out[0][:d], out[1])

    def incumbent(self, z0, low, up):
        """A feasible point, its objective, and the relaxation's optimum (a known point of the
        relaxation for bound tightening): a walk over linear pieces of the network.

        Starts in the piece of the relaxation's optimum; then, while a unit sits on the
        boundary of the current piece (`z_j = 0`), tries the neighbouring piece with that
        unit flipped and moves if it is better.
        """
        net = self.net
        free = (low < 0) & (up > 0)
        lp = self.relaxation(z0, low, up, np.inf)
        relaxed = lp.solve(np.concatenate([np.zeros(net.d + net.k), np.ones(2 * net.n)]))
        self._warm = (lp, low.copy(), up.copy())  # the first tightening round goes on from it
        if relaxed is None:
            raise _FastPathError("the LP relaxation has no optimum")
        q = relaxed[0][: net.d]
        pattern = (z0 + net.a @ q) > 0
        best = self.region_lp(z0, pattern, free)
        if best is None:
            raise _FastPathError("the region LP of the relaxation's optimum failed")
        for _ in range(self.max_moves):
            z = z0 + net.a @ best[0]
            tol = 1e-7 * (1 + np.abs(z0))
            moved = False
            for j in np.nonzero(free & (np.abs(z) <= tol))[0]:
                flipped = pattern.copy()
                flipped[j] = ~flipped[j]
                cand = self.region_lp(z0, flipped, free)
                if cand is not None and cand[1] < best[1] - 1e-12 * (1 + best[1]):
                    pattern, best, moved = flipped, cand, True
                    break
            if not moved:
                break
        q_inc = np.clip(best[0], self.lo, self.hi)
        return q_inc, net.objective(z0, q_inc), q

    # ---- bound tightening ------------------------------------------------------------------
    @staticmethod
    def _bound(lp, j, objective, z0, low, up, want_active) -> bool:
        """Record a lower bound `objective` on unit `j`'s LP (`min z_j - z0_j` if the
        incumbent has it active, else `min z0_j - z_j`); fix the unit if it settles it."""
        sign = 1.0 if want_active[j] else -1.0
        val = sign * (objective + sign * z0[j])  # a lower bound on z_j, or an upper one
        margin = BOUND_MARGIN * (1 + abs(val))
        if want_active[j]:
            low[j] = max(low[j], val - margin)
            if low[j] >= 0:
                lp.fix_active(j, z0[j])
                return True
        else:
            up[j] = min(up[j], val + margin)
            if up[j] <= 0:
                lp.fix_inactive(j)
                return True
        return False

    def _settle(self, lp, todo, sign, z0, low, up, want_active, y=None) -> tuple[list, int]:
        """Bound the LPs of the units in `todo` from row multipliers `y` (default: the last
        LP's duals) by Lagrangian bounds; fix those the bounds settle. Returns the units left
        and the number fixed."""
        net = self.net
        rest = np.asarray(todo)
        costs = sign[rest, None] * net.a[rest]  # on the q columns
        if y is None:
            y = np.asarray(lp.last_solution.row_dual)
        lb = lp.lagrangian_bounds(costs, y, slice(0, net.d))
        settled = {int(i) for i, b in zip(rest, lb, strict=True)
                   if self._bound(lp, int(i), b, z0, low, up, want_active)}  # fmt: skip
        return [i for i in todo if int(i) not in settled], len(settled)

    def tighten(self, z0, low, up, q_inc, q_relax, cutoff):
        """Optimisation-based bounds over `{relaxation, sum t <= cutoff}`, `rounds` times.

        Per free unit only the LP that could fix it is solved: the minimum of `z_j` if the
        incumbent has `z_j > 0` (it may prove the unit active), else the maximum. A unit
        that some known point of the relaxation (the incumbent, the relaxation's optimum
        `q_relax`, or an earlier LP's optimum) shows on the other side cannot be fixed, so
        its LP is skipped. With `lagrangian`, each LP's duals give valid lower bounds on
        every remaining unit's LP (weak duality; see `_Relaxation.lagrangian_bounds`), and
        a unit they settle is fixed without its own LP. Each fixed unit is fixed in the LP
        at once (warm starts are kept), and the LPs run in an order that keeps consecutive
        objectives alike. The bounds hold for every point at least as good as the cutoff,
        so no optimum is lost (a skipped LP only leaves a bound loose).
        """
        net = self.net
        low, up = low.copy(), up.copy()
        z_inc = z0 + net.a @ q_inc
        want_active = z_inc >= 0  # the side the incumbent is on
        z_relax = z0 + net.a @ q_relax  # a point of the first round's relaxation only
        n_lp = n_settled = 0
        for rnd in range(self.rounds):
            free = (low < 0) & (up > 0)
            if not free.any():
                break
            if rnd == 0:
                lp = warm_duals = None
                if self._warm is not None:
                    warm, low0, up0 = self._warm
                    if np.array_equal(low0, low) and np.array_equal(up0, up):
                        lp = warm  # the incumbent's relaxation, at its optimal basis
                        warm_duals = np.array(lp.last_solution.row_dual)
                        lp.set_cutoff(cutoff)
                self._warm = None
                if lp is None:
                    lp = self.relaxation(z0, low, up, cutoff)
            else:  # the last round's LP with the free units' triangles tightened
                for j in np.nonzero(free)[0]:
                    if lp.tri_bounds[int(j)] != (low[j], up[j]):
                        lp.set_triangle(int(j), net.a[j], z0[j], low[j], up[j])
            lp.highs.setOptionValue("presolve", "off")
            lp.highs.setOptionValue("simplex_strategy", 4)  # primal: the basis stays feasible
            seen_pos, seen_neg = z_inc > 0, z_inc < 0
            if rnd == 0:
                seen_pos, seen_neg = seen_pos | (z_relax > 0), seen_neg | (z_relax < 0)
            sign = np.where(want_active, 1.0, -1.0)
            direction = sign[:, None] * net.a
            direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
            todo = list(np.nonzero(free)[0])
            last = None
            changed = False
            if self.lagrangian and warm_duals is not None and rnd == 0:
                # The relaxation's duals, less one on the cutoff row: their reduced costs
                # `r` give `r (x - x*) <= cutoff - relaxation optimum`, a budget that
                # already settles a few units before any LP.
                y = warm_duals.copy()
                y[-1] -= 1.0
                todo, k = self._settle(lp, todo, sign, z0, low, up, want_active, y)
                changed, n_settled = changed or k > 0, n_settled + k
            while todo:
                if last is None:
                    j = todo.pop(int(np.argmax(np.abs(z_inc[todo]))))
                else:
                    j = todo.pop(int(np.argmax(direction[todo] @ direction[last])))
                if seen_neg[j] if want_active[j] else seen_pos[j]:
                    continue  # a known point of the relaxation is on the other side
                cost = np.concatenate([sign[j] * net.a[j], np.zeros(net.k + 2 * net.n)])
                out = lp.solve(cost)
                if out is None:
                    raise _FastPathError(f"a bound-tightening LP of unit {j} failed")
                n_lp += 1
                last = j
                z_seen = z0 + net.a @ out[0][: net.d]
                seen_pos |= z_seen > 0
                seen_neg |= z_seen < 0
                changed |= self._bound(lp, j, out[1], z0, low, up, want_active)
                if self.lagrangian and todo:
                    # This LP's duals bound every other unit's LP: those they settle are
                    # fixed without an LP of their own.
                    todo, k = self._settle(lp, todo, sign, z0, low, up, want_active)
                    changed, n_settled = changed or k > 0, n_settled + k
            if not changed:
                break
        return low, up, (n_lp, n_settled)


class VVOProblem:
    """A VVO problem for one model and feeder, built once and re-solved per scenario.

    For the ReLU network the solve has three stages, each of which can be switched off:

    1. `incumbent`: a feasible point from a walk over the network's linear pieces (a few
       region LPs in HiGHS); its objective becomes HiGHS's `objective_bound`, a cutoff of the
       MILP.
    2. `tighten_rounds`: rounds of bound tightening: each free unit's pre-activation is
       minimised or maximised over the LP relaxation with the cutoff, which fixes most
       units (no binary) and shrinks the big-M of the rest. The bounds are valid for every
       point at least as good as the incumbent, so no optimum is lost.
    3. the big-M MILP through cvxpy + HiGHS with those bounds; with `heuristics=False`
       (the default when an incumbent is known) HiGHS's primal heuristics (RENS, RINS,
       root reduced cost, feasibility jump, ZI round, shifting) are off, since the
       incumbent already is the best point they could find.

    Checks: the incumbent's objective is recomputed from the network, the incumbent must
    satisfy the tightened bounds, the MILP's objective may not exceed the incumbent's, and
    the answer is verified against the surrogate. If any fails, the scenario is re-solved
    as the plain interval-bound MILP and the solution is marked `fallback=True`.

    **Arguments:**

    - `model`: `LinDistFlow`, `LeastSquares` or a one-hidden-layer `MLP`.
    - `feeder`: the feeder (DER buses and var limits).
    - `big_m`: `None` for exact per-scenario bounds (default), or a number for a naive
        uniform big-M with a binary on every hidden unit (for comparison; no fast path).
    - `incumbent`: run stage 1 (the MLP only).
    - `tighten_rounds`: rounds of stage 2 (0 switches it off; it needs the incumbent).
    - `dual_bounds`: in stage 2, bound the other units from each LP's duals, and first
        from the relaxation's reduced costs under the cutoff (Lagrangian bounds at the
        best scaling of the duals, after Gleixner et al. 2017), and fix those they settle
        without an LP of their own (on IEEE 33, 33 bound LPs per scenario instead of 56).
    - `heuristics`: HiGHS's MIP heuristics on or off (`None`: off when an incumbent is
        known).
    """

    def __init__(self, model, feeder: Feeder, *, big_m: float | None = None,
                 incumbent: bool = True, tighten_rounds: int = 2, dual_bounds: bool = True,
                 heuristics: bool | None = None):  # fmt: skip
        import cvxpy as cp

        t0 = time.perf_counter()
        model_n = getattr(model, "n_bus", None)
        if model_n is not None and model_n != feeder.n_bus:
            raise ValueError(f"The model has {model_n} buses but the feeder has {feeder.n_bus}.")
        if int(tighten_rounds) != tighten_rounds or tighten_rounds < 0:
            raise ValueError(
                f"`tighten_rounds` must be a non-negative integer, got {tighten_rounds}."
            )
        if tighten_rounds and not incumbent:
            raise ValueError("Bound tightening needs the incumbent's cutoff: set `incumbent=True`.")
        self.model, self.feeder, self.big_m = model, feeder, big_m
        der = np.asarray(feeder.der_buses)
        n, d = feeder.n_bus, der.size
        self.lo, self.hi = _var_limits(feeder)
        self.qg = cp.Variable(d, name="q_g", bounds=[self.lo, self.hi])  # column bounds
        t_up = cp.Variable(n, nonneg=True, name="t_up")
        t_dn = cp.Variable(n, nonneg=True, name="t_dn")
        cons = []
        affine = _affine_in_qg(model, feeder)
        self.fast = None
        if affine is not None:
            self.kind = "lp"
            self._c_fn, g = affine
            self.c = cp.Parameter(n, name="c")
            v = self.c + g @ self.qg
        elif isinstance(model, MLP):
            if len(model.weights) != 2:
                raise ValueError(
                    f"The VVO MILP supports a ReLU MLP with exactly one hidden layer; got "
                    f"hidden={model.hidden}."
                )
            self.kind = "milp"
            self.net = net = _ReluNet(model, feeder)
            k = net.k
            if incumbent and big_m is None:
                self.fast = _FastPath(net, self.lo, self.hi, rounds=int(tighten_rounds),
                                      lagrangian=bool(dual_bounds))  # fmt: skip
            self.z0 = cp.Parameter(k, name="z0")
            self.lpar = cp.Parameter(k, name="L", nonpos=True)
            self.upar = cp.Parameter(k, name="U", nonneg=True)
            self.blo = cp.Parameter(k, name="b_lo")
            self.bhi = cp.Parameter(k, name="b_hi")
            h = cp.Variable(k, nonneg=True, name="h")
            b = cp.Variable(k, boolean=True, name="b")
            z = self.z0 + net.a @ self.qg
            cons += [
                h >= z, h <= z - self.lpar + cp.multiply(self.lpar, b),
                h <= cp.multiply(self.upar, b), b >= self.blo, b <= self.bhi,
            ]  # fmt: skip
            v = net.w2 @ h + net.b2
        else:
            raise ValueError(
                f"solve_vvo supports LinDistFlow, LeastSquares and one-hidden-layer ReLU MLP "
                f"models; got {type(model).__name__}."
            )
        self.heuristics = (self.fast is None) if heuristics is None else bool(heuristics)
        cons += [v - 1 == t_up - t_dn]
        self.v = v
        with _quiet_cvxpy():
            self.problem = cp.Problem(cp.Minimize(cp.sum(t_up) + cp.sum(t_dn)), cons)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - construction guarantees it
            raise RuntimeError("internal error: the VVO problem is not DPP")
        self.build_time = time.perf_counter() - t0

    def _set_bounds(self, z0, low, up) -> int:
        """Set the MILP's parameters; returns the number of free binaries."""
        if self.big_m is not None:
            low = np.minimum(low, -self.big_m)
            up = np.maximum(up, self.big_m)
            free = np.ones_like(low, dtype=bool)
            self.blo.value = np.zeros_like(low)
            self.bhi.value = np.ones_like(low)
        else:
            active, inactive = low >= 0, up <= 0
            free = ~(active | inactive)
            self.blo.value = active.astype(float)
            self.bhi.value = (~inactive).astype(float)
        self.z0.value = z0
        self.lpar.value = np.minimum(low, 0.0)
        self.upar.value = np.maximum(up, 0.0)
        return int(free.sum())

    def _options(self, solver: str, time_limit, mip_gap, heuristics: bool, cutoff=None) -> dict:
        opts = {}
        if solver == "HIGHS":
            if time_limit is not None:
                opts["time_limit"] = float(time_limit)
            if self.kind == "milp":
                # HiGHS also stops at an absolute gap (default 1e-6, i.e. 5e-5 relative on
                # IEEE 33's objectives of about 0.02): keep it below the relative one.
                opts.update(mip_rel_gap=float(mip_gap), mip_abs_gap=MIP_ABS_GAP)
                if cutoff is not None:  # prune every node worse than the incumbent
                    opts["objective_bound"] = float(cutoff)
                if not heuristics:  # every primal heuristic: the incumbent is known
                    opts.update(mip_heuristic_run_rens=False, mip_heuristic_run_rins=False,
                                mip_heuristic_run_root_reduced_cost=False,
                                mip_heuristic_run_feasibility_jump=False,
                                mip_heuristic_run_zi_round=False,
                                mip_heuristic_run_shifting=False)  # fmt: skip
        elif solver == "SCIP":
            params = {"limits/gap": float(mip_gap)}
            if time_limit is not None:
                params["limits/time"] = float(time_limit)
            opts["scip_params"] = params
        return opts

    def _run(self, solver, opts) -> tuple[np.ndarray, np.ndarray, float, str, float]:
        import cvxpy as cp

        if solver == "HIGHS":
            silence_highs_banner()
        try:
            with _quiet_cvxpy():
                # No warm start: cvxpy would hand HiGHS the previous scenario's solution.
                self.problem.solve(solver=solver, warm_start=False, **opts)
        except cp.error.SolverError as e:
            raise VVOError(f"The solver {solver} failed: {e}") from e
        status = self.problem.status
        if status in ("infeasible", "infeasible_inaccurate", "unbounded"):
            raise VVOError(f"The VVO problem is {status}.")
        if self.qg.value is None:
            raise VVOError(f"The solver returned no solution (status {status!r}).")
        gap = 0.0
        extra = getattr(getattr(self.problem, "solver_stats", None), "extra_stats", None)
        if self.kind == "milp" and extra is not None:
            raw = (
                extra.get("mip_gap", 0.0)
                if isinstance(extra, dict)
                else getattr(extra, "mip_gap", 0.0)
            )
            gap = float(raw or 0.0)
        q_g = np.asarray(self.qg.value, dtype=np.float64)
        v = np.asarray(self.v.value, dtype=np.float64).reshape(-1)
        return q_g, v, float(self.problem.value), status, gap

    def _fast_bounds(self, z0, low, up, times):
        """Stages 1 and 2: the incumbent's objective (cutoff) and the tightened bounds."""
        t0 = time.perf_counter()
        q_inc, ub, q_relax = self.fast.incumbent(z0, low, up)
        cutoff = ub + BOUND_MARGIN * (1 + ub)
        times["incumbent"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        low, up, counts = self.fast.tighten(z0, low, up, q_inc, q_relax, cutoff)
        times["tighten"] = time.perf_counter() - t0
        z_inc = z0 + self.net.a @ q_inc
        slack = BOUND_MARGIN * (1 + np.abs(z_inc))
        if np.any(z_inc < low - slack) or np.any(z_inc > up + slack):
            raise _FastPathError("the incumbent violates the tightened bounds")
        return low, up, ub, cutoff, counts

    def solve(self, p, q, *, solver: str = "HIGHS", time_limit: float | None = None,
              mip_gap: float = 1e-7, verify: bool = True) -> VVOSolution:  # fmt: skip
        """Solve for one scenario; see [`neogrid_jax.solve_vvo`][]."""
        p, q = _check_inputs(self.model, self.feeder, p, q)
        solver = solver.upper()
        t0 = time.perf_counter()
        if self.kind == "lp":
            self.c.value = self._c_fn(p, q)
            q_g, v, obj, status, gap = self._run(solver, self._options(solver, time_limit, 0, True))
            sol = VVOSolution(q_g, v, obj, status, time.perf_counter() - t0, 0, gap)
            if verify:
                verify_vvo(self.model, self.feeder, p, q, sol)
            return sol
        z0 = self.net.z0(p, q)
        low, up = self.net.interval_bounds(z0, self.lo, self.hi)
        n_interval = int(np.sum((low < 0) & (up > 0)))
        times: dict = {}
        if self.fast is not None:
            try:
                return self._solve_fast(p, q, z0, low, up, solver, time_limit, mip_gap, verify,
                                        t0, n_interval, times)  # fmt: skip
            except (_FastPathError, VVOError):
                pass  # fall back to the plain interval-bound MILP below
        t1 = time.perf_counter()
        n_bin = self._set_bounds(z0, low, up)
        q_g, v, obj, status, gap = self._run(
            solver,
            self._options(solver, time_limit, mip_gap, self.heuristics or self.fast is not None),
        )
        times["milp"] = time.perf_counter() - t1
        sol = VVOSolution(q_g, v, obj, status, time.perf_counter() - t0, n_bin, gap, n_interval,
                          self.fast is not None, times)  # fmt: skip
        if verify:
            verify_vvo(self.model, self.feeder, p, q, sol)
        return sol

    def _solve_fast(self, p, q, z0, low, up, solver, time_limit, mip_gap, verify, t0, n_interval,
                    times) -> VVOSolution:  # fmt: skip
        low, up, ub, cutoff, counts = self._fast_bounds(z0, low, up, times)
        t1 = time.perf_counter()
        n_bin = self._set_bounds(z0, low, up)
        q_g, v, obj, status, gap = self._run(
            solver, self._options(solver, time_limit, mip_gap, self.heuristics, cutoff)
        )
        times["milp"] = time.perf_counter() - t1
        if status != "optimal":
            raise _FastPathError(f"the MILP ended {status!r}")
        if obj > ub + VERIFY_TOL * max(1, self.feeder.n_bus):
            raise _FastPathError("the MILP's objective exceeds the incumbent's")
        sol = VVOSolution(q_g, v, obj, status, time.perf_counter() - t0, n_bin, gap, n_interval,
                          False, times, *counts)  # fmt: skip
        if verify:
            verify_vvo(self.model, self.feeder, p, q, sol)
        return sol


def verify_vvo(model, feeder: Feeder, p, q, sol: VVOSolution, tol: float = VERIFY_TOL) -> None:
    """Re-evaluate the surrogate at `sol.q_g`; raise `VVOError` unless it matches.

    Checks the var limits, that the optimiser's voltages equal the model's at `q_g` (to
    `tol` p.u.), and that the reported objective equals `sum |v - 1|` of the model's
    voltages to `tol` per bus (`N tol` in all: each of the N absolute-value terms may sit
    within the solver's feasibility tolerance).
    """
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
            "answer (a wrong 'optimal' from the solver interface?)."
        )


def solve_vvo(model, feeder: Feeder, p, q, *, solver: str = "HIGHS",
              time_limit: float | None = None, mip_gap: float = 1e-7) -> VVOSolution:  # fmt: skip
    """Solve the VVO problem for one scenario with the surrogate embedded.

    For many scenarios build a [`neogrid_jax.VVOProblem`][] once and call its `solve`.

    **Arguments:**

    - `model`: `LinDistFlow`, `LeastSquares` (an LP) or a one-hidden-layer ReLU `MLP`
        (a big-M MILP with exact bounds).
    - `feeder`: DER buses and var limits.
    - `p`, `q`: the scenario's net loads (MW / MVAr), shape `(N,)`.
    - `solver`: a cvxpy solver name (`"HIGHS"`; `"SCIP"` if pyscipopt is installed).
    - `time_limit`: seconds; `mip_gap`: relative MIP gap.

    **Returns:**

    A verified [`neogrid_jax.VVOSolution`][]. Raises `VVOError` if infeasible, without an
    incumbent, on solver errors, or if the answer fails verification.
    """
    return VVOProblem(model, feeder).solve(p, q, solver=solver, time_limit=time_limit,
                                           mip_gap=mip_gap)  # fmt: skip


class ExactVVO:
    """The VVO optimum on the exact AC power flow, built once per feeder.

    Sequential LPs with a trust region: each step linearises the exact voltages `v(q_g)`
    (the Jacobian of the differentiable power flow, jitted once), solves the l1 LP within
    the var limits and a box trust region in HiGHS, accepts the step if the exact
    objective decreases (else shrinks the region), and stops when the region is below
    `tol` or the predicted decrease below 1e-13. A second run from a start mirrored through
    the box's centre checks the optimum: the better of the two is returned, and if they
    differ by more than 1e-6 relative, `VVOError`.

    **Arguments:**

    - `feeder`: the feeder (DER buses, var limits).
    - `max_steps`: LP steps per run; `tol`: the final trust-region radius (MVAr).
    """

    def __init__(self, feeder: Feeder, *, max_steps: int = 200, tol: float = 1e-10):
        der = jnp.asarray(feeder.der_buses)
        self.feeder, self.max_steps, self.tol = feeder, int(max_steps), float(tol)
        self.lo, self.hi = _var_limits(feeder)

        def volts(qg, p, q):
            return exact_voltages(feeder, p, q.at[der].add(-qg))[0]

        self._volts = jax.jit(volts)
        self._jac = jax.jit(jax.jacrev(volts))  # reverse mode: the power flow is a custom VJP

    def _objective(self, qg, p, q):
        v = np.asarray(self._volts(jnp.asarray(qg), p, q))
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

    def _run(self, start, p, q):
        lo, hi = self.lo, self.hi
        qg = np.clip(start, lo, hi)
        f, v = self._objective(qg, p, q)
        if not np.isfinite(f):
            raise VVOError("The AC power flow at the reference's start did not converge.")
        radius = 0.1 * float(np.max(hi - lo))
        for _ in range(self.max_steps):
            jac = np.asarray(self._jac(jnp.asarray(qg), p, q))
            dq, lp_value = self._step_lp(v, jac, qg, radius)
            cand = np.clip(qg + dq, lo, hi)
            fc, vc = self._objective(cand, p, q)
            predicted = f - lp_value
            if fc < f - 1e-14:
                ratio = (f - fc) / max(predicted, 1e-300)
                qg, f, v = cand, fc, vc
                if ratio > 0.75 and np.max(np.abs(dq)) > 0.9 * radius:
                    radius *= 2.0
            else:
                radius *= 0.25
            if radius < self.tol or predicted < 1e-13:
                break
        return qg, f, v

    def solve(self, p, q, *, q0=None) -> VVOSolution:
        """The exact-AC optimum for one scenario (net loads `(N,)`), from `q0` (default 0).

        **Returns:**

        A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage; `status`
        is "optimal" and `gap` the difference of the two runs' objectives (at most 1e-6
        relative).
        """
        p, q = _check_inputs(None, self.feeder, p, q)
        t0 = time.perf_counter()
        pj, qj = jnp.asarray(p), jnp.asarray(q)
        start = np.zeros(self.lo.size) if q0 is None else np.asarray(q0, dtype=np.float64)
        qg, f, v = self._run(start, pj, qj)
        mid = 0.5 * (self.lo + self.hi)
        qg2, f2, v2 = self._run(mid - 0.25 * (qg - mid), pj, qj)
        if abs(f2 - f) > REFERENCE_RTOL * max(1.0, f):
            raise VVOError(
                f"The exact-AC reference is not reproducible: two starts found {f:.9f} and "
                f"{f2:.9f}."
            )
        if f2 < f:
            qg, f, v, f2 = qg2, f2, v2, f
        return VVOSolution(qg, v, f, "optimal", time.perf_counter() - t0, 0, abs(f2 - f))


def vvo_reference(feeder: Feeder, p, q, *, q0=None, max_steps: int = 200,
                  tol: float = 1e-10) -> VVOSolution:  # fmt: skip
    """The VVO optimum on the exact AC power flow for one scenario.

    For many scenarios build an [`neogrid_jax.ExactVVO`][] once and call its `solve`.

    **Arguments:**

    - `feeder`: the feeder; `p`, `q`: net loads `(N,)` (MW / MVAr).
    - `q0`: the starting setpoints (default 0).
    - `max_steps`, `tol`: as for [`neogrid_jax.ExactVVO`][].

    **Returns:**

    A [`neogrid_jax.VVOSolution`][] whose `v_model` is the exact AC voltage.
    """
    return ExactVVO(feeder, max_steps=max_steps, tol=tol).solve(p, q, q0=q0)


class _BatchSolver:
    """What one process solves scenarios with: a VVO problem, or the exact-AC reference."""

    def __init__(self, model, feeder: Feeder, options: dict):
        self.options = options
        self.problem = ExactVVO(feeder) if isinstance(model, str) else VVOProblem(model, feeder)

    def __call__(self, scenario) -> VVOSolution:
        p, q, q0 = scenario
        if isinstance(self.problem, ExactVVO):
            return self.problem.solve(p, q, q0=q0)
        return self.problem.solve(p, q, **self.options)


_worker_solver: _BatchSolver | None = None  # the solver of a worker process (see below)


def _worker_init(kind: str, feeder_fields: dict, model_path: str | None, options: dict) -> None:
    global _worker_solver
    jax.config.update("jax_enable_x64", True)
    silence_highs_banner()
    from ._opendss import MultiphaseFeeder
    from ._serialise import load_model

    fields = {
        k: jnp.asarray(v) if isinstance(v, np.ndarray) else v for k, v in feeder_fields.items()
    }
    feeder = (MultiphaseFeeder if kind == "multiphase" else Feeder)(**fields)
    model = "ac" if model_path is None else load_model(model_path)
    _worker_solver = _BatchSolver(model, feeder, options)


def _worker_solve(scenario) -> VVOSolution:
    assert _worker_solver is not None, "internal error: a VVO worker without its solver"
    return _worker_solver(scenario)


def solve_vvo_batch(model, feeder: Feeder, p, q, *, workers: int = 1, solver: str = "HIGHS",
                    time_limit: float | None = None, mip_gap: float = 1e-7, q0=None,
                    progress: bool | None = None) -> list[VVOSolution]:  # fmt: skip
    """Solve (and verify) the VVO problem for every scenario, optionally in parallel.

    One problem is built per process and re-solved for every scenario.

    **Arguments:**

    - `model`: a surrogate as for [`neogrid_jax.solve_vvo`][], or `"ac"` for the exact-AC
        optimum ([`neogrid_jax.ExactVVO`][]).
    - `feeder`: the feeder; `p`, `q`: `(B, N)` scenarios.
    - `workers`: number of worker processes (spawned; each loads the model from a
        temporary `.npz` written by `save_model`, so no model object is pickled).
    - `solver`, `time_limit`, `mip_gap`: as for `solve_vvo`.
    - `q0`: `(B, d)` starting setpoints of the exact-AC reference (default 0).
    - `progress`: show a progress bar (default: only on a terminal).

    **Returns:**

    One [`neogrid_jax.VVOSolution`][] per scenario, in order.

    **Raises:**

    `ValueError` for scenarios of the wrong shape or a bad `workers`; `VVOError` unless
    every solve is optimal and verified.
    """
    import concurrent.futures as cf
    import dataclasses as dc
    import multiprocessing as mp
    import tempfile

    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape != q.shape or p.shape[1] != feeder.n_bus:
        raise ValueError(f"`p` and `q` must have shape (B, {feeder.n_bus}).")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"`workers` must be a positive integer, got {workers}.")
    if isinstance(model, str) and model != "ac":
        raise ValueError(f"`model` must be a surrogate or 'ac', got {model!r}.")
    if q0 is not None and np.shape(q0) != (p.shape[0], feeder.n_der):
        raise ValueError(f"`q0` must have shape ({p.shape[0]}, {feeder.n_der}).")
    options = dict(solver=solver, time_limit=time_limit, mip_gap=mip_gap)
    starts = [None] * p.shape[0] if q0 is None else list(np.asarray(q0, dtype=np.float64))
    scenarios = list(zip(p, q, starts))
    bar = progress_bar(total=len(scenarios), progress=progress,
                       desc=f"solve_vvo[{'ac' if isinstance(model, str) else type(model).__name__}]")  # fmt: skip
    sols = []
    if workers == 1:
        solve = _BatchSolver(model, feeder, options)
        for scenario in scenarios:
            sols.append(solve(scenario))
            bar.update()
    else:
        from ._opendss import MultiphaseFeeder
        from ._serialise import save_model

        kind = "multiphase" if isinstance(feeder, MultiphaseFeeder) else "radial"
        fields = {f.name: getattr(feeder, f.name) for f in dc.fields(feeder)}
        fields = {k: np.asarray(v) if isinstance(v, jax.Array) else v for k, v in fields.items()}
        with tempfile.TemporaryDirectory() as tmp:
            path = None
            if not isinstance(model, str):
                path = f"{tmp}/model.npz"
                save_model(path, model)
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                        initargs=(kind, fields, path, options)) as pool:  # fmt: skip
                for sol in pool.map(_worker_solve, scenarios):
                    sols.append(sol)
                    bar.update()
    bar.close()
    for k, sol in enumerate(sols):
        if sol.status != "optimal":
            raise VVOError(f"Scenario {k} ended with status {sol.status!r}.")
    return sols


AC_REFERENCE = "Exact AC (reference)"


def evaluate_vvo(feeder: Feeder, models: dict, p, q, *, reference: bool = True,
                 workers: int = 1, limits: bool = False,
                 progress: bool | None = None) -> tuple[Table, dict]:  # fmt: skip
    """Paper Table 2: exact AC voltages at each method's VVO setpoints.

    **Arguments:**

    - `feeder`: the feeder.
    - `models`: label -> surrogate (`LinDistFlow`, `LeastSquares`, one-hidden-layer `MLP`).
    - `p`, `q`: the test scenarios, `(B, N)`.
    - `reference`: add the exact-AC optimum row (started from the last model's setpoints).
    - `workers`: worker processes for the solves (see [`neogrid_jax.solve_vvo_batch`][]).
    - `limits`: add max v and the shares above 1.03 / 1.05 and below 0.97 / 0.95 p.u.
    - `progress`: show progress bars (default: only on a terminal).

    **Returns:**

    `(table, details)`: the [`neogrid_jax.Table`][] (mean deviation %, % of entries above
    1 %, 3 %, 5 %, the limit columns, median and max solve time per scenario), and per
    label the setpoints `q_g`, exact voltages `v`, objectives, solve times, free binaries
    and `fallbacks` (MILPs answered by the plain interval-bound MILP).

    **Raises:**

    `ValueError` for scenarios of the wrong shape; [`neogrid_jax.VVOError`][] (a
    [`neogrid_jax.SolveError`][]) if a solve or a power flow at its setpoints fails.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape != q.shape or p.shape[1] != feeder.n_bus:
        raise ValueError(f"`p` and `q` must have shape (B, {feeder.n_bus}).")
    der = np.asarray(feeder.der_buses)
    details = {}
    runs = list(models.items()) + ([(AC_REFERENCE, "ac")] if reference else [])
    q0 = None
    for label, model in runs:
        sols = solve_vvo_batch(model, feeder, p, q, workers=workers, progress=progress,
                               q0=q0 if isinstance(model, str) else None)  # fmt: skip
        qg = np.stack([s.q_g for s in sols])
        q0 = qg
        qn = q.copy()
        qn[:, der] -= qg
        v_exact, ok = exact_voltages(feeder, jnp.asarray(p), jnp.asarray(qn))
        if not bool(jnp.all(ok)):
            raise VVOError(f"{label}: the AC power flow at the VVO setpoints did not converge.")
        details[label] = dict(q_g=qg, v=np.asarray(v_exact), objective=[s.objective for s in sols],
                              solve_time=[s.solve_time for s in sols],
                              n_binary=[s.n_binary for s in sols],
                              n_binary_interval=[s.n_binary_interval for s in sols],
                              fallbacks=int(sum(s.fallback for s in sols)))  # fmt: skip
    v0, ok0 = exact_voltages(feeder, jnp.asarray(p), jnp.asarray(q))
    if not bool(jnp.all(ok0)):
        raise VVOError("The uncontrolled AC power flow of a scenario did not converge.")
    details["No correction"] = dict(q_g=np.zeros((p.shape[0], der.size)), v=np.asarray(v0),
                                    solve_time=[0.0], fallbacks=0)  # fmt: skip
    times = {label: (float(np.median(d["solve_time"])), float(np.max(d["solve_time"])))
             for label, d in details.items()}  # fmt: skip
    table = deviation_table(
        "VVO on the exact AC power flow", {label: d["v"] for label, d in details.items()},
        thresholds=(0.01, 0.03, 0.05), limits=limits,
        extra=(("median solve (s)", "max solve (s)"), (".3f", ".3f"), times),
    )  # fmt: skip
    return table, details
