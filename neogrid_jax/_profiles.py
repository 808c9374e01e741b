"""Real time series per bus: [`neogrid_jax.Profiles`][].

A `Profiles` holds per-bus net loads over time on one feeder (whatever its kind), with
the time axis; the grid sources fill it (`profiles_from_pandapower` aggregates pandapower
element series, `simbench` a SimBench year).
"""

from __future__ import annotations

import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._io import array_digest, atomic_savez, read_checked

FORMAT_VERSION = 1
STEP_SECONDS = 900  # SimBench's quarter-hours
WEEK_SECONDS = 7 * 24 * 3600


class ProfileFactors(eqx.Module):
    """An exact low-rank form of per-bus net loads over time: `p = basis @ p_weights`,
    `q = basis @ q_weights`.

    A SimBench year has this form: every element follows one of a few dozen relative
    profiles (and a constant column for static values), scaled by its own power and
    `scaling`, so `basis` holds those profiles per step, `(T, K)`, and the weights each
    profile's total share at every bus, `(K, N)`: tens of megabytes where the dense year
    of a 5,000-bus grid holds gigabytes.
    """

    basis: Float[Array, "t k"]
    p_weights: Float[Array, "k n"]
    q_weights: Float[Array, "k n"]

    def __check_init__(self):
        b, wp, wq = (np.shape(a) for a in (self.basis, self.p_weights, self.q_weights))
        if len(b) != 2 or len(wp) != 2 or wp != wq or b[1] != wp[0]:
            raise ValueError(
                f"`basis` (T, K) and `p_weights`, `q_weights` (K, N) must agree; "
                f"got {b}, {wp}, {wq}."
            )
        for label in ("basis", "p_weights", "q_weights"):
            if not np.all(np.isfinite(np.asarray(getattr(self, label)))):
                raise ValueError(f"`{label}` holds NaN or inf.")


class Profiles(eqx.Module):
    """Per-bus net loads over time (MW / MVAr, consumption positive).

    **Fields:**

    - `p`, `q`: net loads, shape `(T, N)`, in feeder bus order. Held densely, or (with
        `factors`) built on access from the exact factored form: `subset` keeps the
        factors, so a window of a large year is `year.subset(rows).p`, and only the full
        year's `p` builds the full dense year.
    - `step`: the index of each row on the time axis, `(T,)`: row `k` is at
        `start + step[k] * step_seconds`. A subset keeps its rows' steps.
    - `step_seconds`: the step length (900 s for SimBench's quarter-hours).
    - `start`: the time stamp of step 0 (ISO 8601, local time of the data).
    - `feeder_name`, `feeder_hash`: the feeder the profiles were aggregated for.
    - `load_scale`: on a feeder with its own load elements (a multiphase feeder), each
        element's multiplier per row, `(T, L)`: its load shape's value. `p`, `q` stay the
        per-port net loads at nominal voltage, the elements' change counted in them; the
        exact power flow takes `load_scale` to scale the elements with their own voltage
        models. `None` where `p`, `q` are the whole story.
    - `factors`: a [`neogrid_jax.ProfileFactors`][] in place of dense `p`, `q` (then
        pass `p = q = None`), or `None`.
    - `der_p`: each DER's active power per row (MW), `(T, d)`, where the source knows it
        apart from the loads (an OpenDSS circuit's PV; it is already in `p`, subtracted at
        the DER's port), else `None`.
    """

    dense_p: Float[Array, "t n"] | None
    dense_q: Float[Array, "t n"] | None
    step: Int[Array, " t"]
    step_seconds: int = eqx.field(static=True)
    start: str = eqx.field(static=True)
    feeder_name: str = eqx.field(static=True)
    feeder_hash: str = eqx.field(static=True)
    load_scale: Float[Array, "t l"] | None = None
    factors: ProfileFactors | None = None
    der_p: Float[Array, "t d"] | None = None

    def __init__(
        self,
        p,
        q,
        step,
        step_seconds,
        start,
        feeder_name,
        feeder_hash,
        load_scale=None,
        factors=None,
        der_p=None,
    ):
        if (factors is None) == (p is None or q is None):
            raise ValueError("Give dense `p` and `q`, or `factors` (with `p = q = None`).")
        self.dense_p, self.dense_q, self.step = p, q, step
        self.step_seconds, self.start = step_seconds, start
        self.feeder_name, self.feeder_hash = feeder_name, feeder_hash
        self.load_scale, self.factors, self.der_p = load_scale, factors, der_p

    @property
    def p(self) -> Float[Array, "t n"]:
        """Net active loads `(T, N)` (MW); built from the factors where factored."""
        if self.factors is None:
            return self.dense_p
        return self.factors.basis @ self.factors.p_weights

    @property
    def q(self) -> Float[Array, "t n"]:
        """Net reactive loads `(T, N)` (MVAr); built from the factors where factored."""
        if self.factors is None:
            return self.dense_q
        return self.factors.basis @ self.factors.q_weights

    def __check_init__(self):
        t = np.shape(self.step)
        if self.factors is None:
            if np.ndim(self.dense_p) != 2 or np.shape(self.dense_p) != np.shape(self.dense_q):
                raise ValueError(
                    f"`p` and `q` must be (T, N) arrays of one shape; got "
                    f"{np.shape(self.dense_p)}, {np.shape(self.dense_q)}."
                )
            for label, a in (("p", self.dense_p), ("q", self.dense_q)):
                bad = ~np.isfinite(np.asarray(a))
                if bad.any():
                    row, col = np.argwhere(bad)[0]
                    raise ValueError(f"`{label}` holds NaN or inf (row {row}, bus {col}).")
        rows = np.shape(self.dense_p if self.factors is None else self.factors.basis)[0]
        if len(t) != 1 or t[0] != rows:
            raise ValueError(f"`step` must have shape ({rows},); got {t}.")
        if not (int(self.step_seconds) == self.step_seconds and self.step_seconds > 0):
            raise ValueError(f"`step_seconds` must be a positive integer, got {self.step_seconds}.")
        if self.der_p is not None:
            dp = np.asarray(self.der_p)
            if dp.ndim != 2 or dp.shape[0] != t[0] or not np.all(np.isfinite(dp)):
                raise ValueError(f"`der_p` must be finite, of shape ({t[0]}, d), got {dp.shape}.")
        if self.load_scale is not None:
            ls = np.asarray(self.load_scale)
            if ls.ndim != 2 or ls.shape[0] != t[0]:
                raise ValueError(f"`load_scale` must have shape ({t[0]}, L), got {ls.shape}.")
            if not np.all(np.isfinite(ls) & (ls >= 0)):
                row, col = np.argwhere(~(np.isfinite(ls) & (ls >= 0)))[0]
                raise ValueError(
                    f"`load_scale` must be finite and non-negative (row {row}, load element {col})."
                )

    @property
    def step_name(self) -> str:
        """The step in words, plural: "quarter-hours", "hours" or "steps" (for reports)."""
        return {900: "quarter-hours", 3600: "hours"}.get(int(self.step_seconds), "steps")

    def __len__(self) -> int:
        return int(np.shape(self.step)[0])

    @property
    def n_bus(self) -> int:
        """Number of buses N."""
        if self.factors is not None:
            return int(np.shape(self.factors.p_weights)[1])
        return int(np.shape(self.dense_p)[1])

    def times(self) -> np.ndarray:
        """The time stamp of every row (`numpy.datetime64`, seconds)."""
        start = np.datetime64(self.start, "s")
        return start + np.asarray(self.step) * np.timedelta64(int(self.step_seconds), "s")

    def week(self) -> np.ndarray:
        """The week of every row, counted from the start (week 0 holds the first 7 days)."""
        return np.asarray(self.step) * int(self.step_seconds) // WEEK_SECONDS

    def day(self) -> np.ndarray:
        """The day of every row, counted from the start."""
        return np.asarray(self.step) * int(self.step_seconds) // (24 * 3600)

    def subset(self, index) -> Profiles:
        """The rows selected by `index` (a slice, integer array or boolean mask)."""
        index = np.asarray(index) if not isinstance(index, slice) else index
        scale = None if self.load_scale is None else self.load_scale[index]
        der_p = None if self.der_p is None else self.der_p[index]
        if self.factors is not None:
            f = self.factors
            return Profiles(
                None,
                None,
                self.step[index],
                self.step_seconds,
                self.start,
                self.feeder_name,
                self.feeder_hash,
                scale,
                ProfileFactors(f.basis[index], f.p_weights, f.q_weights),
                der_p,
            )
        return Profiles(
            self.p[index],
            self.q[index],
            self.step[index],
            self.step_seconds,
            self.start,
            self.feeder_name,
            self.feeder_hash,
            scale,
            None,
            der_p,
        )

    def window(self, start: int, stop: int) -> Profiles:
        """Rows `start:stop` (the dense view of a stretch of a factored year).

        **Raises:**

        `ValueError` for a window that is empty or outside the rows `0..len - 1`.
        """
        n = len(self)
        if not (
            isinstance(start, int | np.integer)
            and isinstance(stop, int | np.integer)
            and 0 <= start < stop <= n
        ):
            raise ValueError(
                f"The window [{start}, {stop}) is empty or outside the profiles' {n} rows [0, {n})."
            )
        return self.subset(slice(int(start), int(stop)))

    def split_weeks(self, every: int = 4, offset: int = 3) -> tuple[Profiles, Profiles]:
        """Split into whole weeks: `(train, test)`, no row in both, every row in one.

        **Arguments:**

        - `every`, `offset`: week `w` is held out (test) when `w % every == offset`. The
            default holds out every fourth week (weeks 3, 7, 11, ...), so every season is
            in both parts.

        **Returns:**

        `(train, test)`, both non-empty.
        """
        if int(every) != every or every < 2:
            raise ValueError(f"`every` must be an integer of at least 2, got {every}.")
        if int(offset) != offset or not (0 <= offset < every):
            raise ValueError(f"`offset` must be an integer in [0, {every}), got {offset}.")
        held = self.week() % every == offset
        if held.all() or not held.any():
            raise ValueError(
                f"Holding out weeks w % {every} == {offset} leaves one part empty for "
                f"{len(self)} rows spanning {len(np.unique(self.week()))} weeks."
            )
        return self.subset(~held), self.subset(held)

    def sample(self, n: int, seed: int) -> Profiles:
        """`n` distinct rows drawn at random (numpy `default_rng(seed)`), in time order."""
        if int(n) != n or not (1 <= n <= len(self)):
            raise ValueError(f"`n` must be an integer in [1, {len(self)}], got {n}.")
        idx = np.sort(np.random.default_rng(seed).choice(len(self), int(n), replace=False))
        return self.subset(idx)

    def save(self, path: str | os.PathLike) -> None:
        """Save as `.npz` (no pickle), atomically, with a digest of the arrays (factored
        profiles keep their factors)."""
        if self.factors is not None:
            f = self.factors
            arrays = dict(basis=f.basis, p_weights=f.p_weights, q_weights=f.q_weights)
        else:
            arrays = dict(p=self.dense_p, q=self.dense_q)
        arrays = {k: np.asarray(a) for k, a in (arrays | {"step": self.step}).items()}
        extra = {
            k: np.asarray(a)
            for k, a in (("load_scale", self.load_scale), ("der_p", self.der_p))
            if a is not None
        }
        meta = dict(
            kind="neogrid-profiles",
            format=FORMAT_VERSION,
            step_seconds=int(self.step_seconds),
            start=self.start,
            feeder_name=self.feeder_name,
            feeder_hash=self.feeder_hash,
            digest=array_digest(*arrays.values(), *extra.values()),
            load_scale="load_scale" in extra,
            factored=self.factors is not None,
        )
        atomic_savez(path, meta, **arrays, **extra)


def load_profiles(path: str | os.PathLike, feeder=None) -> Profiles:
    """Load profiles saved by [`neogrid_jax.Profiles.save`][].

    **Arguments:**

    - `path`: the `.npz` file.
    - `feeder`: if given, the profiles must have been aggregated for this feeder.

    **Raises:**

    `ValueError` for a truncated or corrupted file, or one made for another feeder.
    """

    def layout(meta):
        return (
            ("basis", "p_weights", "q_weights", "step")
            if meta.get("factored")
            else ("p", "q", "step")
        )

    meta, arrays = read_checked(
        path, "profiles", "neogrid-profiles", layout, feeder, ("load_scale", "der_p")
    )
    *main, step, scale, der_p = arrays
    if meta.get("factored"):
        p = q = None
        factors = ProfileFactors(*(jnp.asarray(a) for a in main))
    else:
        p, q = (jnp.asarray(a) for a in main)
        factors = None

    def arr(a):
        return None if a is None else jnp.asarray(a)

    return Profiles(
        p,
        q,
        jnp.asarray(step),
        int(meta["step_seconds"]),
        meta["start"],
        meta["feeder_name"],
        meta["feeder_hash"],
        arr(scale),
        factors,
        arr(der_p),
    )
