"""LPs solved directly in HiGHS (highspy), without a banner or solver chatter.

The VVO pipeline uses these for its cheap stages (the incumbent's region LPs, the
bound-tightening LPs and the exact-AC reference's trust-region LPs); the MILP itself goes
through cvxpy.
"""

from __future__ import annotations

import contextlib
import os
import sys

import highspy
import numpy as np
import scipy.sparse as sp

INF = highspy.kHighsInf  # HiGHS's infinity, for row and column bounds

_QUIET = {"done": False}


@contextlib.contextmanager
def _stdout_to_devnull():
    """Silence file descriptor 1 (HiGHS's C++ banner bypasses Python's `sys.stdout`)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def silence_highs_banner() -> None:
    """Print HiGHS's once-per-process banner to /dev/null, so that no solve shows it."""
    if _QUIET["done"]:
        return

    try:
        with _stdout_to_devnull():
            highspy.Highs()
    except OSError:  # no file descriptor 1 (an embedded interpreter): let it print
        highspy.Highs()
    _QUIET["done"] = True


def new_highs():
    """A `highspy.Highs` with all output off."""
    silence_highs_banner()
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    return h


class HighsLP:
    """`min / max  c x  s.t.  row_lo <= A x <= row_hi,  col_lo <= x <= col_hi` in HiGHS.

    `A` dense or `scipy.sparse` (only its nonzeros are passed). Built once; re-solved for
    new objectives with a warm start from the last basis.
    """

    def __init__(self, a, row_lo, row_hi, col_lo, col_hi):
        a = sp.csc_matrix(a, dtype=np.float64)
        a.eliminate_zeros()
        a.sort_indices()
        self.n_col = a.shape[1]
        self.highs = new_highs()
        inf = highspy.kHighsInf
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = a.shape[1], a.shape[0]
        lp.col_cost_ = np.zeros(a.shape[1])
        lp.col_lower_ = np.where(np.isfinite(col_lo), col_lo, -inf)
        lp.col_upper_ = np.where(np.isfinite(col_hi), col_hi, inf)
        lp.row_lower_ = np.where(np.isfinite(row_lo), row_lo, -inf)
        lp.row_upper_ = np.where(np.isfinite(row_hi), row_hi, inf)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = a.indptr.astype(np.int32)
        lp.a_matrix_.index_ = a.indices.astype(np.int32)
        lp.a_matrix_.value_ = a.data
        self.highs.passModel(lp)
        self._all = np.arange(self.n_col, dtype=np.int32)

    def solve(self, cost, *, maximise: bool = False):
        """`(x, objective)` at the optimum, or `None` if the LP has no optimum.

        A warm start that ends without a verdict (HiGHS's status `Unknown`: a numerical
        failure from the previous basis, seen once on SimBench MV) is retried once from
        scratch.
        """

        h = self.highs
        h.changeObjectiveSense(
            highspy.ObjSense.kMaximize if maximise else highspy.ObjSense.kMinimize
        )
        h.changeColsCost(self.n_col, self._all, np.asarray(cost, dtype=np.float64))
        h.run()
        status = h.getModelStatus()
        verdicts = (
            highspy.HighsModelStatus.kOptimal,
            highspy.HighsModelStatus.kInfeasible,
            highspy.HighsModelStatus.kUnbounded,
        )
        if status not in verdicts:
            h.clearSolver()  # drop the basis and factorisation, keep the model
            h.run()
            status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            return None
        self.last_solution = h.getSolution()  # with the duals
        return np.asarray(self.last_solution.col_value), float(h.getInfo().objective_function_value)
