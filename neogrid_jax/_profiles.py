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


class Profiles(eqx.Module):
    """Per-bus net loads over time (MW / MVAr, consumption positive).

    **Fields:**

    - `p`, `q`: net loads, shape `(T, N)`, in feeder bus order.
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
    """

    p: Float[Array, "t n"]
    q: Float[Array, "t n"]
    step: Int[Array, " t"]
    step_seconds: int = eqx.field(static=True)
    start: str = eqx.field(static=True)
    feeder_name: str = eqx.field(static=True)
    feeder_hash: str = eqx.field(static=True)
    load_scale: Float[Array, "t l"] | None = None

    def __check_init__(self):
        t = np.shape(self.step)
        if np.ndim(self.p) != 2 or np.shape(self.p) != np.shape(self.q):
            raise ValueError(
                f"`p` and `q` must be (T, N) arrays of one shape; got {np.shape(self.p)}, "
                f"{np.shape(self.q)}."
            )
        if len(t) != 1 or t[0] != np.shape(self.p)[0]:
            raise ValueError(f"`step` must have shape ({np.shape(self.p)[0]},); got {t}.")
        if not (int(self.step_seconds) == self.step_seconds and self.step_seconds > 0):
            raise ValueError(f"`step_seconds` must be a positive integer, got {self.step_seconds}.")
        for label in ("p", "q"):
            bad = ~np.isfinite(np.asarray(getattr(self, label)))
            if bad.any():
                row, col = np.argwhere(bad)[0]
                raise ValueError(f"`{label}` holds NaN or inf (row {row}, bus {col}).")
        if self.load_scale is not None:
            ls = np.asarray(self.load_scale)
            if ls.ndim != 2 or ls.shape[0] != t[0]:
                raise ValueError(f"`load_scale` must have shape ({t[0]}, L), got {ls.shape}.")
            if not np.all(np.isfinite(ls) & (ls >= 0)):
                row, col = np.argwhere(~(np.isfinite(ls) & (ls >= 0)))[0]
                raise ValueError(f"`load_scale` must be finite and non-negative (row {row}, "
                                 f"load element {col}).")  # fmt: skip

    @property
    def step_name(self) -> str:
        """The step in words, plural: "quarter-hours", "hours" or "steps" (for reports)."""
        return {900: "quarter-hours", 3600: "hours"}.get(int(self.step_seconds), "steps")

    def __len__(self) -> int:
        return int(np.shape(self.p)[0])

    @property
    def n_bus(self) -> int:
        return int(np.shape(self.p)[1])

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
        return Profiles(self.p[index], self.q[index], self.step[index], self.step_seconds,
                        self.start, self.feeder_name, self.feeder_hash, scale)  # fmt: skip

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
        """Save as `.npz` (no pickle), atomically, with a digest of the arrays."""
        p, q, step = (np.asarray(a) for a in (self.p, self.q, self.step))
        extra = {} if self.load_scale is None else {"load_scale": np.asarray(self.load_scale)}
        meta = dict(kind="neogrid-profiles", format=FORMAT_VERSION, step_seconds=int(self.step_seconds),
                    start=self.start, feeder_name=self.feeder_name, feeder_hash=self.feeder_hash,
                    digest=array_digest(p, q, step, *extra.values()),
                    load_scale=bool(extra))  # fmt: skip
        atomic_savez(path, meta, p=p, q=q, step=step, **extra)


def load_profiles(path: str | os.PathLike, feeder=None) -> Profiles:
    """Load profiles saved by [`neogrid_jax.Profiles.save`][].

    **Arguments:**

    - `path`: the `.npz` file.
    - `feeder`: if given, the profiles must have been aggregated for this feeder.

    **Raises:**

    `ValueError` for a truncated or corrupted file, or one made for another feeder.
    """
    meta, (p, q, step, scale) = read_checked(path, "profiles", "neogrid-profiles",
                                             ("p", "q", "step"), feeder, ("load_scale",))  # fmt: skip
    return Profiles(jnp.asarray(p), jnp.asarray(q), jnp.asarray(step), int(meta["step_seconds"]),
                    meta["start"], meta["feeder_name"], meta["feeder_hash"],
                    None if scale is None else jnp.asarray(scale))  # fmt: skip
