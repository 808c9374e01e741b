"""The stages before VVO's MILP: an incumbent, and bound tightening under its cutoff.

All LPs are solved directly in HiGHS (`highspy`), sparse: the output layer's rows
`v = W2 h + b2` keep the network's factored form, never the dense `N x d` product
`W2 diag(s) A` (5,478 x 956 on SimBench MV+LV rural). The relaxation
is the big-M MILP with binaries relaxed; a region LP fixes an activation pattern and
optimises over that linear piece of the network, over `[q_g, t+, t-]`. The incumbent's
objective is the MILP's cutoff, and tightening each free unit's pre-activation bounds under
it fixes most units (no binary) and shrinks the big-M of the rest; the bounds hold for every
point at least as good as the incumbent, so no optimum is lost.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp

from .._highs import INF, HighsLP
from .relu import ReluNet

BOUND_MARGIN = 1e-7  # slack on LP-derived bounds and cutoffs (HiGHS's tolerances are 1e-7)
# Whole grids: a network with more outputs (voltage rows) than this solves its relaxation and
# region LPs by HiGHS's primal simplex (the region LPs with presolve), and where bound
# tightening leaves at most ENUMERATE_MAX_FREE units free, the MILP's optimum is the best of
# their region LPs (`IncumbentSearch.best_region`). On SimBench MV+LV rural (5,478 rows, 64
# units) a region LP took 0.8 s by primal simplex against 3.5 s by dual simplex, and the
# relaxation 0.8 s against 2.1 s. Each region LP there is the relaxation with the free units
# fixed, re-solved warm (`_RegionSolver`; REGIONS_FROM_RELAXATION off builds each one alone):
# the NN MILP's median 1.36 s against 2.82 s on that grid's Table 2 quarter-hours. The
# smaller grids keep the settings their tables came from.
LARGE_ROWS = 2048
ENUMERATE_MAX_FREE = 3
REGIONS_FROM_RELAXATION = True
REGION_TOL = 1e-10


def deviation_cost(net: ReluNet) -> np.ndarray:
    """The objective `sum (t+ + t-) = sum |v - 1|` over the columns `[q_g, h or y, t+, t-]`
    of the relaxation and region LPs."""
    return np.concatenate([np.zeros(net.d + net.k), np.ones(2 * net.n)])


def whole_grid(n_rows: int) -> bool:
    """Whether a VVO problem of `n_rows` voltage rows takes the whole-grid settings (more
    than `LARGE_ROWS`): these above, and the least-squares LP's dual (`milp.DenseDualLP`)."""
    return n_rows > LARGE_ROWS


class FastPathError(Exception):
    """A check of the incumbent / bound-tightening stages failed (never leaves `_vvo`)."""


class _Relaxation(HighsLP):
    """The LP relaxation, with units fixed in place as bound tightening proves them.

    It keeps its own copy of the rows and bounds, with finite bounds on every column that
    hold at every feasible point (`h_j <= max(U_j, 0)`, `t_i <= cutoff`), for Lagrangian
    bounds from any LP's duals (`lagrangian_bounds`).
    """

    unit_row: dict
    h_col: int
    t_col: int
    a: sp.csr_matrix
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
        self.highs.changeRowBounds(self.row_lo.size - 1, -INF, cutoff)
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
        span = slice(self.a.indptr[r], self.a.indptr[r + 1])
        cols = self.a.indices[span]
        on_q = cols < d  # the row's q entries (its sparsity is a_j's, scaled)
        self.a.data[span][on_q] = -s * a_j[cols[on_q]]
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

    def lagrangian_bounds(
        self, costs: np.ndarray, y: np.ndarray, cols=None, *, scale: bool = True
    ) -> np.ndarray:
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


def _linear_block(net: ReluNet) -> sp.csr_matrix:
    """The voltage rows' `q_g` columns: the network's linear term `G` (empty for the dense
    network)."""
    if net.g is None:
        return sp.csr_matrix((net.n, net.d))
    return sp.csr_matrix(net.g)


def relaxation(net: ReluNet, lo, hi, z0, low, up, cutoff) -> _Relaxation:
    """The big-M MILP with its binaries relaxed (per free unit the triangle `h >= 0, h >= z,
    h <= U (z - L) / (U - L)`), over `[q_g, h, t+, t-]` with `v - 1 = t+ - t-` (one dense
    row per bus: with `t >= v - 1, t >= 1 - v` instead, each bound LP takes about 40 % more
    simplex iterations) and `sum t <= cutoff`."""
    k, n, d = net.k, net.n, net.d
    active, inactive = low >= 0, up <= 0
    free = ~(active | inactive)
    on, fr = np.nonzero(~inactive)[0], np.nonzero(free)[0]
    s = up[fr] / (up[fr] - low[fr])
    eye_k = sp.eye(k, format="csr")
    zeros = lambda r, c: sp.csr_matrix((r, c))  # noqa: E731
    a = sp.vstack(
        [
            sp.hstack(
                [sp.csr_matrix(-net.a[on]), eye_k[on], zeros(on.size, 2 * n)]
            ),  # h - A q >= z0
            # h_j - s A_j q <= s (z0_j - L_j), s = U / (U - L)
            sp.hstack([sp.csr_matrix(-s[:, None] * net.a[fr]), eye_k[fr], zeros(fr.size, 2 * n)]),
            sp.hstack(
                [_linear_block(net), sp.csr_matrix(net.w2), -sp.eye(n), sp.eye(n)]
            ),  # v - 1 = t+ - t-
            sp.hstack([zeros(1, d + k), np.ones((1, 2 * n))]),  # sum t <= cutoff
        ],
        format="csr",
    )
    rlo = np.concatenate([z0[on], np.full(fr.size, -np.inf), 1 - net.b2, [-np.inf]])
    rhi = np.concatenate(
        [np.where(active[on], z0[on], np.inf), s * (z0[fr] - low[fr]), 1 - net.b2, [cutoff]]
    )
    h_hi = np.where(inactive, 0.0, np.inf)
    col_lo = np.concatenate([lo, np.zeros(k), np.zeros(2 * n)])
    col_hi = np.concatenate([hi, h_hi, np.full(2 * n, np.inf)])
    lp = _Relaxation(a, rlo, rhi, col_lo, col_hi)
    if whole_grid(net.n):
        lp.highs.setOptionValue("simplex_strategy", 4)  # primal simplex
    lp.unit_row = {int(j): r for r, j in enumerate(np.nonzero(~inactive)[0])}
    n_unit = len(lp.unit_row)
    lp.tri_row = {int(j): n_unit + r for r, j in enumerate(np.nonzero(free)[0])}
    lp.tri_bounds = {int(j): (low[j], up[j]) for j in np.nonzero(free)[0]}
    lp.h_col, lp.t_col = d, d + k
    lp.a, lp.row_lo, lp.row_hi = a, rlo.copy(), rhi.copy()
    h_max = np.maximum(up, 0.0) + BOUND_MARGIN * (1 + np.abs(up))  # h_j <= z_j^+ <= U_j^+
    t_max = cutoff if np.isfinite(cutoff) else np.inf  # 0 <= t_i <= sum t <= cutoff
    lp.col_lo = col_lo.copy()
    lp.col_hi = np.concatenate([hi, np.where(inactive, 0.0, h_max), np.full(2 * n, t_max)])
    return lp


class _RegionSolver:
    """The region LPs of one scenario on a whole grid, as the LP relaxation with every
    interval-free unit fixed to its pattern (active: `h_j = z_j`, so `z_j >= 0`; inactive:
    `h_j = 0`, so the unit's row gives `z_j <= 0`).

    The same piece as `IncumbentSearch.region_lp` (the triangle rows hold on it, the
    bounds `L, U` being valid over the box), so the same optimum. Each LP differs from the
    last by a few bounds, so it is solved by the dual simplex from the last optimal basis,
    the first from the relaxation's.
    """

    def __init__(self, net: ReluNet, lo, hi, z0, low, up, free, basis):
        self.lp = relaxation(net, lo, hi, z0, low, up, np.inf)
        self.lp.highs.setOptionValue("simplex_strategy", 1)  # dual: only bounds change
        self.lp.highs.setOptionValue("presolve", "off")  # warm from a basis
        # An inactive unit's `z_j <= 0` is a row here (a column bound in the region LP):
        # HiGHS's default 1e-7 row tolerance left `z_j` up to 1e-7 above 0 on whole grids.
        self.lp.highs.setOptionValue("primal_feasibility_tolerance", REGION_TOL)
        self.lp.highs.setBasis(basis)
        self.z0 = z0
        self.free = np.nonzero(free)[0]
        self.fixed: dict[int, bool] = {}  # each free unit's side in the last LP
        self.cost = deviation_cost(net)

    def solve(self, pattern):
        h, lp = self.lp.highs, self.lp
        for j in self.free:
            side = bool(pattern[j])
            if self.fixed.get(int(j)) is side:
                continue
            row, col, z = lp.unit_row[int(j)], lp.h_col + int(j), float(self.z0[j])
            h.changeColBounds(col, 0.0, INF if side else 0.0)
            h.changeRowBounds(row, z, z if side else INF)
            self.fixed[int(j)] = side
        out = lp.solve(self.cost)
        return None if out is None else (out[0][: lp.h_col], out[1])


class Incumbent:
    """A feasible point `q` and its `objective`, the relaxation's optimum `q_relax`, and
    that relaxation at its optimal basis, which the first tightening round takes over
    once (`take_warm`)."""

    def __init__(self, q, objective, q_relax, warm, regions=None, free=None, solver=None):
        self.q, self.objective, self.q_relax, self._warm = q, objective, q_relax, warm
        # the region LPs solved on the way, by pattern, the interval-free units they
        # constrain, and (whole grids) their warm solver (`IncumbentSearch.best_region`
        # reuses them)
        self.regions = {} if regions is None else regions
        self.free = free
        self.solver = solver

    def take_warm(self):
        warm, self._warm = self._warm, None
        return warm


class IncumbentSearch:
    """A cheap feasible point: a walk over the network's linear pieces (region LPs)."""

    def __init__(self, net: ReluNet, lo, hi, *, max_moves: int = 20):
        self.net, self.lo, self.hi, self.max_moves = net, lo, hi, max_moves

    def region_lp(self, z0, pattern, free):
        """min sum |v - 1| over the linear piece where the free units follow `pattern`."""
        net = self.net
        n, d, k = net.n, net.d, net.k
        s = pattern.astype(np.float64)
        # over [q, y, t+, t-] with y = A q: v = W2 (s (z0 + y)) + G q + b2, and the piece's
        # inequalities s_j (z0_j + y_j) >= 0 (active) or <= 0 (inactive) as bounds on y
        c = net.w2 @ (s * z0) + net.b2
        a = sp.vstack(
            [
                sp.hstack([sp.csr_matrix(-net.a), sp.eye(k), sp.csr_matrix((k, 2 * n))]),
                sp.hstack([_linear_block(net), sp.csr_matrix(net.w2 * s), -sp.eye(n), sp.eye(n)]),
            ],
            format="csc",
        )
        rows = np.concatenate([np.zeros(k), 1 - c])
        y_lo = np.where(free & pattern, -z0, -np.inf)
        y_hi = np.where(free & ~pattern, -z0, np.inf)
        lp = HighsLP(
            a,
            rows,
            rows,
            np.concatenate([self.lo, y_lo, np.zeros(2 * n)]),
            np.concatenate([self.hi, y_hi, np.full(2 * n, np.inf)]),
        )
        if whole_grid(net.n):
            lp.highs.setOptionValue("simplex_strategy", 4)  # primal simplex, presolve on
        else:
            lp.highs.setOptionValue("presolve", "off")  # small and dense: presolve costs more
        out = lp.solve(deviation_cost(net))
        return None if out is None else (out[0][:d], out[1])

    def _region(self, z0, pattern, free, regions, solver=None):
        key = pattern.tobytes()
        if key not in regions:
            regions[key] = (
                self.region_lp(z0, pattern, free) if solver is None else solver.solve(pattern)
            )
        return regions[key]

    def best_region(self, z0, low, up, incumbent: Incumbent):
        """The MILP's optimum under the tightened bounds `low, up`, by enumeration: the best
        `(q_g, objective)` over the region LPs of every pattern of the units they leave free
        (the others at the sign their bounds fix), or `None` if none has an optimum.

        Exact: the tightened bounds hold for every point at least as good as the incumbent,
        so the optimum lies in one of these pieces; and each piece's points are feasible for
        the network itself (a region LP constrains every unit the box leaves free), so
        none is better than the optimum. The objective is the network's own at the clipped
        `q_g`.
        """
        free_now = np.nonzero((low < 0) & (up > 0))[0]
        base = low >= 0
        best = None
        for bits in itertools.product((False, True), repeat=free_now.size):
            pattern = base.copy()
            pattern[free_now] = bits
            out = self._region(z0, pattern, incumbent.free, incumbent.regions, incumbent.solver)
            if out is None:
                continue
            q = np.clip(out[0], self.lo, self.hi)
            f = self.net.objective(z0, q)
            if best is None or f < best[1]:
                best = (q, f)
        return best

    def find(self, z0, low, up) -> Incumbent:
        """A feasible point, its objective, and the relaxation's optimum (a known point of the
        relaxation for bound tightening): a walk over linear pieces of the network.

        Starts in the piece of the relaxation's optimum; then, while a unit sits on the
        boundary of the current piece (`z_j = 0`), tries the neighbouring piece with that
        unit flipped and moves if it is better.
        """
        net = self.net
        free = (low < 0) & (up > 0)
        lp = relaxation(net, self.lo, self.hi, z0, low, up, np.inf)
        relaxed = lp.solve(deviation_cost(net))
        if relaxed is None:
            raise FastPathError("the LP relaxation has no optimum")
        q = relaxed[0][: net.d]
        pattern = (z0 + net.a @ q) > 0
        regions: dict = {}
        solver = None
        if whole_grid(net.n) and REGIONS_FROM_RELAXATION:
            solver = _RegionSolver(net, self.lo, self.hi, z0, low, up, free, lp.highs.getBasis())
        best = self._region(z0, pattern, free, regions, solver)
        if best is None:
            raise FastPathError("the region LP of the relaxation's optimum failed")
        for _ in range(self.max_moves):
            z = z0 + net.a @ best[0]
            tol = 1e-7 * (1 + np.abs(z0))
            moved = False
            for j in np.nonzero(free & (np.abs(z) <= tol))[0]:
                flipped = pattern.copy()
                flipped[j] = ~flipped[j]
                cand = self._region(z0, flipped, free, regions, solver)
                if cand is not None and cand[1] < best[1] - 1e-12 * (1 + best[1]):
                    pattern, best, moved = flipped, cand, True
                    break
            if not moved:
                break
        q_inc = np.clip(best[0], self.lo, self.hi)
        # the first tightening round goes on from the relaxation, at its optimal basis
        return Incumbent(
            q_inc, net.objective(z0, q_inc), q, (lp, low.copy(), up.copy()), regions, free, solver
        )


class BoundTightening:
    """Optimisation-based bounds on the free units' pre-activations under a cutoff."""

    def __init__(self, net: ReluNet, lo, hi, *, rounds: int, lagrangian: bool = True):
        self.net, self.lo, self.hi = net, lo, hi
        self.rounds, self.lagrangian = rounds, lagrangian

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
        settled = {
            int(i)
            for i, b in zip(rest, lb, strict=True)
            if self._bound(lp, int(i), b, z0, low, up, want_active)
        }
        return [i for i in todo if int(i) not in settled], len(settled)

    def tighten(self, z0, low, up, incumbent: Incumbent, cutoff):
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
        q_inc, q_relax, warm = incumbent.q, incumbent.q_relax, incumbent.take_warm()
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
                if warm is not None:
                    warm_lp, low0, up0 = warm
                    if np.array_equal(low0, low) and np.array_equal(up0, up):
                        lp = warm_lp  # the incumbent's relaxation, at its optimal basis
                        warm_duals = np.array(lp.last_solution.row_dual)
                        lp.set_cutoff(cutoff)
                if lp is None:
                    lp = relaxation(net, self.lo, self.hi, z0, low, up, cutoff)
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
                    raise FastPathError(f"a bound-tightening LP of unit {j} failed")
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
