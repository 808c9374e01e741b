"""Forecasts of a year's held-out weeks, and forecast-error scenarios from its training weeks.

[`neogrid_jax.forecast`][] forecasts every held-out row of a [`neogrid_jax.Profiles`][]
`horizon` steps ahead, from data at or before `t - horizon` only, and measures the same
method's errors on the training weeks, with only training-week data, so that error
scenarios ([`neogrid_jax.Forecast.scenarios`][]) never come from the weeks they are judged
on. Every method is linear in the data and runs on the profiles' columns: per-bus `p` and
`q` of dense profiles, the relative profiles of a factored year (then the forecast keeps
the factored form), and each element's load multiplier and DER output where the profiles
carry them.
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float, Int

from ._profiles import WEEK_SECONDS, ProfileFactors, Profiles

METHODS = ("seasonal-naive", "regression")
DAY_SECONDS = 24 * 3600
NAIVE_DAYS = 3  # the seasonal-naive forecast averages this many earlier days of the same kind
LOOKBACK_DAYS = 21  # ... found among at most this many days before the forecast origin
HARMONICS = 2  # the regression's daily Fourier terms
RIDGE = 1e-9  # the regression's ridge, relative to its normal matrix's mean diagonal


class Forecast(eqx.Module):
    """Point forecasts of held-out rows, the values that came, and the training weeks' errors.

    **Fields:**

    - `predicted`: a [`neogrid_jax.Profiles`][] of the forecasts of the held-out rows, each
        made `horizon` steps before its row (factored where the year is).
    - `realised`: the same rows as they came (a subset of the year).
    - `error`: the method's errors (realised minus forecast) on the training weeks,
        `(E, C)`, in the profiles' columns (see `columns`); only training-week data enter
        them.
    - `error_step`: the step of each error row, `(E,)`.
    - `horizon`: steps between a forecast's origin and its row; `method`: the method.
    - `columns`: the column layout `(n_core, n_scale, n_der)`: the core columns (`p`
        then `q` of each bus, or a factored year's relative profiles), then the load
        multipliers and DER outputs where the profiles carry them.
    """

    predicted: Profiles
    realised: Profiles
    error: Float[Array, "e c"]
    error_step: Int[Array, " e"]
    horizon: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    columns: tuple[int, int, int] = eqx.field(static=True)

    def __len__(self) -> int:
        return len(self.realised)

    def scenarios(self, n: int, *, seed: int, rows=None, window: int = 4) -> Profiles:
        """Error scenarios around the forecasts: `forecast + e` with `e` a training-week error.

        For each selected row, `n` training-week error rows are drawn (numpy
        `default_rng(seed)`, with replacement) among those whose time of day lies within
        `window` steps of the row's, and added whole, so that every scenario keeps the
        errors' correlation across buses. Load multipliers are kept non-negative.

        **Arguments:**

        - `n`: scenarios per row (at least 1).
        - `seed`: the numpy seed.
        - `rows`: indices into the forecast's rows (default: every row).
        - `window`: the time-of-day window, in steps, on either side.

        **Returns:**

        A dense [`neogrid_jax.Profiles`][] of `R * n` rows, row `r * n + s` the `s`-th
        scenario of the `r`-th selected row (its `step`); `p.reshape(R, n, N)` groups them.

        **Raises:**

        `ValueError` for `n < 1`, a bad `window`, or rows out of range.
        """
        if int(n) != n or n < 1:
            raise ValueError(f"`n` (scenarios per row) must be a positive integer, got {n}.")
        if int(window) != window or window < 0:
            raise ValueError(f"`window` must be a non-negative integer, got {window}.")
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or rows.size == 0 or rows.min() < 0 or rows.max() >= len(self):
            raise ValueError(f"`rows` must be indices into the forecast's {len(self)} rows.")
        per_day = DAY_SECONDS // int(self.realised.step_seconds)
        tod_e = np.asarray(self.error_step) % per_day
        steps = np.asarray(self.predicted.step)[rows]
        rng = np.random.default_rng(seed)
        picks = np.empty((rows.size, int(n)), dtype=np.int64)
        for i, t in enumerate(steps % per_day):
            gap = np.abs(tod_e - t)
            near = np.nonzero(np.minimum(gap, per_day - gap) <= window)[0]
            if near.size == 0:  # pragma: no cover - every forecast has training errors
                near = np.arange(tod_e.size)
            picks[i] = rng.choice(near, int(n), replace=True)
        x = _series(self.predicted.subset(rows))
        err = np.asarray(self.error)[picks]  # (R, n, C)
        draws = (x[:, None, :] + err).reshape(rows.size * int(n), -1)
        return _profiles_from(
            draws, self.predicted, np.repeat(steps, int(n)), self.columns, dense=True
        )


def _layout(profiles: Profiles) -> tuple[int, int, int]:
    core = (
        int(np.shape(profiles.factors.basis)[1])
        if profiles.factors is not None
        else 2 * profiles.n_bus
    )
    n_scale = 0 if profiles.load_scale is None else int(np.shape(profiles.load_scale)[1])
    n_der = 0 if profiles.der_p is None else int(np.shape(profiles.der_p)[1])
    return core, n_scale, n_der


def _series(profiles: Profiles) -> np.ndarray:
    """The profiles' columns `(T, C)` (see [`Forecast`][]'s `columns`), float64."""
    if profiles.factors is not None:
        parts = [np.asarray(profiles.factors.basis)]
    else:
        parts = [np.asarray(profiles.p), np.asarray(profiles.q)]
    parts += [np.asarray(a) for a in (profiles.load_scale, profiles.der_p) if a is not None]
    return np.concatenate(parts, axis=1).astype(np.float64)


def _profiles_from(x: np.ndarray, like: Profiles, step, columns, *, dense: bool = False):
    """A `Profiles` like `like` (its feeder, start, factors' weights) with columns `x`."""
    core, n_scale, n_der = columns
    main, scale, der = np.split(x, [core, core + n_scale], axis=1)
    scale = None if n_scale == 0 else np.maximum(scale, 0.0)
    der = None if n_der == 0 else der
    step = np.asarray(step, dtype=np.int64)
    if like.factors is not None:
        f = like.factors
        factors = ProfileFactors(main, np.asarray(f.p_weights), np.asarray(f.q_weights))
        if not dense:
            return Profiles(
                None,
                None,
                step,
                like.step_seconds,
                like.start,
                like.feeder_name,
                like.feeder_hash,
                scale,
                factors,
                der,
            )
        p, q = main @ np.asarray(f.p_weights), main @ np.asarray(f.q_weights)
    else:
        n = like.n_bus
        p, q = main[:, :n], main[:, n:]
    return Profiles(
        p,
        q,
        step,
        like.step_seconds,
        like.start,
        like.feeder_name,
        like.feeder_hash,
        scale,
        None,
        der,
    )


def _check(profiles, horizon: int, method: str, every: int, offset: int):
    if not isinstance(profiles, Profiles):
        raise ValueError(f"`profiles` must be a Profiles, got {type(profiles).__name__}.")
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {', '.join(METHODS)}; got {method!r}.")
    step = np.asarray(profiles.step)
    if len(profiles) < 2 or np.any(np.diff(step) != 1):
        raise ValueError(
            "`profiles` must hold consecutive steps (an unbroken time axis) to be forecast."
        )
    secs = int(profiles.step_seconds)
    if DAY_SECONDS % secs:
        raise ValueError(f"`profiles`' step ({secs} s) must divide a day to be forecast.")
    weeks = np.unique(profiles.week())
    if weeks.size < 2:
        raise ValueError(
            f"`profiles` span {weeks.size} week: forecasts need training weeks and "
            "held-out weeks, so at least two weeks."
        )
    block = (int(every) - 1) * WEEK_SECONDS // secs  # steps in one run of training weeks
    if int(horizon) != horizon or not (1 <= horizon < block):
        raise ValueError(
            f"`horizon` must be an integer of 1 to {block - 1} steps (shorter than "
            f"the {every - 1} training weeks between two held-out ones), got "
            f"{horizon}."
        )


def _naive(x, kind, visible, rows, horizon, per_day):
    """The seasonal-naive forecast of `rows`: the mean of the last `NAIVE_DAYS` values at the
    same time of day on visible days of the same kind, at least `horizon` steps back.
    Returns `(forecast (R, C), ok (R,))`; `ok` is false where no such day exists."""
    k0 = math.ceil(horizon / per_day)
    back = rows[:, None] - per_day * (k0 + np.arange(LOOKBACK_DAYS))[None, :]  # (R, K)
    safe = np.clip(back, 0, None)
    valid = (back >= 0) & visible[safe] & (kind[safe] == kind[rows][:, None])
    take = valid & (np.cumsum(valid, axis=1) <= NAIVE_DAYS)
    count = take.sum(axis=1)
    out = np.zeros((rows.size, x.shape[1]))
    for j in range(LOOKBACK_DAYS):  # a weighted sum, one lag at a time (no (R, K, C) array)
        w = take[:, j] / np.maximum(count, 1)
        if w.any():
            out += w[:, None] * x[safe[:, j]]
    return out, count > 0


def _features(x, kind, visible, rows, horizon, per_day):
    """The regression's features `(R, C, F)` and where they exist `(R,)`: a constant, the
    last value seen (`horizon` steps back), the seasonal-naive forecast, and daily Fourier
    terms."""
    naive, ok = _naive(x, kind, visible, rows, horizon, per_day)
    last = rows - horizon
    ok &= (last >= 0) & visible[np.clip(last, 0, None)]
    r, c = rows.size, x.shape[1]
    phase = 2 * np.pi * (rows % per_day) / per_day
    fourier = [f(m * phase) for m in range(1, HARMONICS + 1) for f in (np.sin, np.cos)]
    cols = [np.ones((r, c)), x[np.clip(last, 0, None)], naive]
    cols += [np.broadcast_to(f[:, None], (r, c)) for f in fourier]
    return np.stack(cols, axis=-1), ok


def _fit(phi, y):
    """Per-column least squares `y[:, c] ~ phi[:, c, :] beta_c` with a small ridge: `(C, F)`."""
    gram = np.einsum("rcf,rcg->cfg", phi, phi)
    rhs = np.einsum("rcf,rc->cf", phi, y)
    scale = np.trace(gram, axis1=1, axis2=2) / gram.shape[1]
    gram += (RIDGE * np.maximum(scale, 1e-300))[:, None, None] * np.eye(gram.shape[1])
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def _predict(method, x, kind, visible, rows, horizon, per_day, beta=None):
    if method == "seasonal-naive":
        return _naive(x, kind, visible, rows, horizon, per_day)
    phi, ok = _features(x, kind, visible, rows, horizon, per_day)
    return np.einsum("rcf,cf->rc", phi, beta), ok


def forecast(
    profiles: Profiles,
    *,
    horizon: int = 96,
    method: str = "seasonal-naive",
    every: int = 4,
    offset: int = 3,
) -> Forecast:
    """Forecast every held-out row of a year, and measure the forecast errors on its
    training weeks.

    The weeks are split as [`neogrid_jax.Profiles.split_weeks`][] splits them (week `w` is
    held out when `w % every == offset`). A row `t` is forecast at its origin
    `t - horizon` from values at or before the origin only; the held-out rows may use
    earlier held-out rows (an operator has seen them by then). The errors are the same
    method's on the training weeks with every held-out value hidden, so no error and no
    fitted coefficient depends on a held-out value.

    Methods (each linear in the data, applied to every column alone):

    - `"seasonal-naive"`: the mean of the same time of day on the last 3 days of the same
        kind (weekday or weekend) at least `horizon` steps back, within 21 days.
    - `"regression"`: per column, least squares on a constant, the last value seen, the
        seasonal-naive forecast and two daily harmonics, fitted on the training weeks;
        its training errors are cross-fitted (the coefficients of alternate runs of
        training weeks forecast each other), so that they are out-of-sample errors.

    **Arguments:**

    - `profiles`: a [`neogrid_jax.Profiles`][] with consecutive steps over at least two
        weeks (SimBench years, pandapower profile tables, OpenDSS load shapes).
    - `horizon`: steps ahead (default 96: a day ahead at quarter-hours); shorter than a run
        of training weeks.
    - `method`: `"seasonal-naive"` or `"regression"`.
    - `every`, `offset`: the held-out weeks, as for `split_weeks`.

    **Returns:**

    A [`neogrid_jax.Forecast`][] of the held-out rows that have a forecast (the first days
    of the year may not).

    **Raises:**

    `ValueError` naming the argument: not a `Profiles`, broken time axis, a single week, a
    bad `method`, `horizon` out of range, or no row left to forecast or to learn errors
    from.
    """
    _check(profiles, horizon, method, every, offset)
    horizon = int(horizon)
    train_rows, test_rows = (np.nonzero(mask)[0] for mask in _held(profiles, every, offset))
    secs = int(profiles.step_seconds)
    per_day = DAY_SECONDS // secs
    x = _series(profiles)
    weekday = (np.asarray(profiles.times()).astype("datetime64[D]").astype(np.int64) + 3) % 7
    kind = (weekday >= 5).astype(np.int64)  # 0 Monday-Friday, 1 Saturday-Sunday
    train = np.zeros(len(profiles), dtype=bool)
    train[train_rows] = True
    everything = np.ones_like(train)
    week = profiles.week()

    beta = None
    if method == "regression":
        folds = (week[train_rows] // every) % 2  # alternate runs of training weeks
        betas, err_rows, err = [], [], []
        for fold in (0, 1, None):
            fit_rows = train_rows if fold is None else train_rows[folds == fold]
            phi, ok = _features(x, kind, train, fit_rows, horizon, per_day)
            if not ok.any():
                raise ValueError(f"`horizon` {horizon} leaves no training row with features.")
            betas.append(_fit(phi[ok], x[fit_rows[ok]]))
        beta = betas[2]
        for fold in (0, 1):  # the errors of fold f from the coefficients fitted on the other
            rows = train_rows[folds == fold]
            if rows.size == 0:
                continue
            pred, ok = _predict(method, x, kind, train, rows, horizon, per_day, betas[1 - fold])
            err_rows.append(rows[ok])
            err.append(x[rows[ok]] - pred[ok])
        e_rows, e = np.concatenate(err_rows), np.concatenate(err)
    else:
        pred, ok = _predict(method, x, kind, train, train_rows, horizon, per_day)
        e_rows, e = train_rows[ok], x[train_rows[ok]] - pred[ok]
    if e_rows.size == 0:
        raise ValueError(
            f"`horizon` {horizon}: no training-week row has a forecast to learn errors from."
        )
    pred, ok = _predict(method, x, kind, everything, test_rows, horizon, per_day, beta)
    if not ok.any():
        raise ValueError("`profiles`: no held-out row has enough history for a forecast.")
    rows = test_rows[ok]
    order = np.argsort(e_rows)
    columns = _layout(profiles)
    step = np.asarray(profiles.step)
    predicted = _profiles_from(pred[ok], profiles, step[rows], columns)
    return Forecast(
        predicted, profiles.subset(rows), e[order], step[e_rows[order]], horizon, method, columns
    )


def _held(profiles: Profiles, every: int, offset: int):
    """`(train, held)` row masks, checked as `split_weeks` checks them."""
    train, _ = profiles.split_weeks(every, offset)  # the argument checks and the one split
    held = profiles.week() % every == offset
    return ~held, held


def synthetic_forecast(
    feeder,
    p,
    q,
    *,
    sigma: float = 0.1,
    correlation: float = 0.5,
    n_errors: int = 2000,
    seed: int = 0,
) -> Forecast:
    """Forecast errors for scenarios without a year (the paper's feeder): the scenarios are
    the forecasts, and the values that came are `forecast + e`.

    Each error row draws `e_i = sigma * s_i * (rho z_0 + sqrt(1 - rho^2) z_i)` for `p` and
    `q` alike, with `z` standard normal, `s_i` the mean |load| of bus `i` over the
    scenarios and `rho = correlation` (a common weather-like factor). The realised values
    and the error pool are independent draws (numpy `default_rng(seed)`).

    **Arguments:**

    - `feeder`: the feeder the scenarios are for; `p`, `q`: `(B, N)` forecasts (MW / MVAr).
    - `sigma`: the relative error; `correlation`: `rho` in [0, 1).
    - `n_errors`: rows in the error pool; `seed`: the numpy seed.

    **Returns:**

    A [`neogrid_jax.Forecast`][] with `horizon` 0 and `method` `"synthetic"`.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape != q.shape or p.shape[1] != feeder.n_bus:
        raise ValueError(f"`p` and `q` must be (B, {feeder.n_bus}) arrays of one shape.")
    if not (sigma >= 0 and np.isfinite(sigma)):
        raise ValueError(f"`sigma` must be a non-negative number, got {sigma}.")
    if not (0 <= correlation < 1):
        raise ValueError(f"`correlation` must lie in [0, 1), got {correlation}.")
    if int(n_errors) != n_errors or n_errors < 1:
        raise ValueError(f"`n_errors` must be a positive integer, got {n_errors}.")
    rng = np.random.default_rng(seed)
    scale = np.concatenate([np.abs(p).mean(0), np.abs(q).mean(0)])

    def draw(rows):
        z0 = rng.standard_normal((rows, 1))
        z = rng.standard_normal((rows, scale.size))
        return sigma * scale * (correlation * z0 + math.sqrt(1 - correlation**2) * z)

    realised = np.concatenate([p, q], axis=1) + draw(p.shape[0])
    errors = draw(int(n_errors))
    n = feeder.n_bus
    steps = np.zeros(p.shape[0], dtype=np.int64)  # one time of day: every error is near
    make = lambda a: Profiles(
        a[:, :n],
        a[:, n:],
        steps,
        900,
        "2000-01-01T00:00",  # noqa: E731
        feeder.name,
        feeder.fingerprint(),
    )
    return Forecast(
        make(np.concatenate([p, q], axis=1)),
        make(realised),
        errors,
        np.zeros(int(n_errors), dtype=np.int64),
        0,
        "synthetic",
        (2 * n, 0, 0),
    )
