"""Real time series per bus: SimBench grids and pandapower element profiles.

A [`neogrid_jax.Profiles`][] holds per-bus net loads over time, aggregated exactly as
pandapower aggregates its elements for a power flow: loads and storage (charging
positive) as consumption, static generators as negative consumption, each multiplied by
its `scaling` and counted only when it and its bus are in service.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._feeder import (
    Feeder,
    _default_name,
    _import_pandapower,
    _make_feeder,
    check_positive,
    pandapower_bus_map,
)
from ._io import array_digest, atomic_savez, read_checked

FORMAT_VERSION = 1
STEP_SECONDS = 900  # SimBench's quarter-hours
WEEK_SECONDS = 7 * 24 * 3600
# Elements whose power pandapower adds to a bus's demand, with the sign of consumption.
ELEMENTS = {"load": 1.0, "sgen": -1.0, "storage": 1.0}
COLUMNS = ("p_mw", "q_mvar")
UNSUPPORTED = ("gen", "motor", "ward", "xward", "asymmetric_load", "asymmetric_sgen")
SIMBENCH_INSTALL = 'pip install "neogrid-jax[simbench]"'


class Profiles(eqx.Module):
    """Per-bus net loads over time (MW / MVAr, consumption positive).

    **Fields:**

    - `p`, `q`: net loads, shape `(T, N)`, in feeder bus order.
    - `step`: the index of each row on the time axis, `(T,)`: row `k` is at
        `start + step[k] * step_seconds`. A subset keeps its rows' steps.
    - `step_seconds`: the step length (900 s for SimBench's quarter-hours).
    - `start`: the time stamp of step 0 (ISO 8601, local time of the data).
    - `feeder_name`, `feeder_hash`: the feeder the profiles were aggregated for.
    """

    p: Float[Array, "t n"]
    q: Float[Array, "t n"]
    step: Int[Array, " t"]
    step_seconds: int = eqx.field(static=True)
    start: str = eqx.field(static=True)
    feeder_name: str = eqx.field(static=True)
    feeder_hash: str = eqx.field(static=True)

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
        return Profiles(self.p[index], self.q[index], self.step[index], self.step_seconds,
                        self.start, self.feeder_name, self.feeder_hash)  # fmt: skip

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
        meta = dict(kind="neogrid-profiles", format=FORMAT_VERSION, step_seconds=int(self.step_seconds),
                    start=self.start, feeder_name=self.feeder_name, feeder_hash=self.feeder_hash,
                    digest=array_digest(p, q, step))  # fmt: skip
        atomic_savez(path, meta, p=p, q=q, step=step)


def load_profiles(path: str | os.PathLike, feeder: Feeder | None = None) -> Profiles:
    """Load profiles saved by [`neogrid_jax.Profiles.save`][].

    **Arguments:**

    - `path`: the `.npz` file.
    - `feeder`: if given, the profiles must have been aggregated for this feeder.

    **Raises:**

    `ValueError` for a truncated or corrupted file, or one made for another feeder.
    """
    meta, (p, q, step) = read_checked(path, "profiles", "neogrid-profiles", ("p", "q", "step"),
                                      feeder)  # fmt: skip
    return Profiles(jnp.asarray(p), jnp.asarray(q), jnp.asarray(step), int(meta["step_seconds"]),
                    meta["start"], meta["feeder_name"], meta["feeder_hash"])  # fmt: skip


def _element_frames(net, element_profiles: Mapping) -> dict[tuple[str, str], Any]:
    """Normalise the keys (`("load", "p_mw")` or `"load.p_mw"`) and check every frame."""
    frames = {}
    for key, frame in element_profiles.items():
        kind, col = key.split(".", 1) if isinstance(key, str) else key
        n_cols = len(getattr(frame, "columns", ()))
        if kind in UNSUPPORTED or (kind not in ELEMENTS and kind in net):
            if n_cols and len(net[kind]) and bool(net[kind].in_service.any()):
                raise ValueError(
                    f"Profiles for {kind!r} elements are not supported (only "
                    f"{', '.join(ELEMENTS)}); remove them from the network or the profiles."
                )
            continue  # an empty frame for an element the network does not use
        if kind not in ELEMENTS or col not in COLUMNS:
            raise ValueError(
                f"Unknown profile key {key!r}: use (element, column) with element in "
                f"{tuple(ELEMENTS)} and column in {COLUMNS}."
            )
        if not hasattr(frame, "columns") or not hasattr(frame, "to_numpy"):
            raise ValueError(f"The profile {key!r} must be a pandas DataFrame (time x element).")
        unknown = [c for c in frame.columns if c not in net[kind].index]
        if unknown:
            raise ValueError(
                f"The profile {key!r} has columns {unknown[:5]} that are not indices of "
                f"net.{kind} (index mismatch)."
            )
        if len(frame) == 0:
            raise ValueError(f"The profile {key!r} has no rows (time steps).")
        values = frame.to_numpy(dtype=np.float64)
        if not np.all(np.isfinite(values)):
            row, c = np.argwhere(~np.isfinite(values))[0]
            raise ValueError(
                f"The profile {key!r} has a NaN or infinite value (row {row}, element "
                f"{frame.columns[c]!r})."
            )
        frames[(kind, col)] = frame
    lengths = {k: len(f) for k, f in frames.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"The profiles have different lengths: {lengths}.")
    if not lengths:
        raise ValueError("`element_profiles` holds no profile of a load, sgen or storage element.")
    return frames


def profiles_from_pandapower(
    net,
    element_profiles: Mapping,
    *,
    feeder: Feeder | None = None,
    start: str | None = None,
    step_seconds: int = STEP_SECONDS,
) -> Profiles:
    """Per-bus net loads from pandapower element time series, aggregated as pandapower does.

    **Arguments:**

    - `net`: the pandapower network.
    - `element_profiles`: `(element, column)` (or `"element.column"`) -> a DataFrame with
        one row per time step and one column per element index, in MW / MVAr, as
        `simbench.get_absolute_values(net, True)` returns them or `ConstControl` reads
        them. Elements: `load`, `sgen`, `storage` (charging positive); columns `p_mw`,
        `q_mvar`. Elements or columns without a profile keep their value in `net`.
    - `feeder`: the feeder of `net` (default: [`neogrid_jax.from_pandapower`][]`(net)`).
    - `start`: the time stamp of the first row (ISO 8601; default: the frames' first
        index if it is a time stamp, else `"2016-01-01T00:00"`).
    - `step_seconds`: the step length.

    **Returns:**

    A [`neogrid_jax.Profiles`][]: `p_bus(t) = sum_e sign_e scaling_e active_e p_e(t)` per
    feeder bus, with sign +1 for loads and storage, -1 for static generators; elements at
    the slack bus are left out (the slack absorbs them).

    **Raises:**

    `ValueError` for an unknown or unsupported element or column, columns that are not
    element indices of `net`, empty frames or frames of different lengths, NaN or inf in
    a frame or in an active element's static value or `scaling`, or an element with a
    profile at the slack bus (its power changes no voltage) or at an out-of-service bus
    (pandapower ignores it).
    """
    frames = _element_frames(net, element_profiles)
    _check_statics(net)
    if feeder is None:
        imp = _import_pandapower(net)
        feeder = _make_feeder(name=_default_name(net), **imp.fields,
                              der_buses=[], q_min=0.0, q_max=0.0, q_hat=0.0)  # fmt: skip
        bus_of = imp.bus_map
    else:
        bus_of = pandapower_bus_map(net, feeder)
    return _aggregate(net, frames, feeder, bus_of, start, step_seconds)


def _check_elements(net, frames, kind: str, tab, target, in_service_bus) -> None:
    """Refuse what would silently drop a profile: an element with a profile at the slack
    bus or at an out-of-service bus."""
    on = tab.in_service.to_numpy(bool)
    bus_on = tab.bus.isin(in_service_bus).to_numpy()
    profiled = np.zeros(len(tab), dtype=bool)
    for (k, _), frame in frames.items():
        if k == kind:
            profiled |= tab.index.isin(frame.columns)

    def names(mask):
        idx = tab.index[mask].tolist()
        return f"{idx[:5]}{' ...' if len(idx) > 5 else ''}"

    dark = on & ~bus_on & profiled
    if dark.any():
        raise ValueError(
            f"`net.{kind}` {names(dark)} have profiles but sit at out-of-service buses, so "
            "pandapower (and this aggregation) would ignore them: take them out of service "
            "or bring their buses back."
        )
    at_slack = on & bus_on & (target < 0) & profiled
    if at_slack.any():
        raise ValueError(
            f"`net.{kind}` {names(at_slack)} have profiles but sit at the slack bus, whose "
            "voltage is fixed: their power changes no voltage and would be dropped. Move them "
            "to a feeder bus or leave them out of the profiles."
        )


def _check_statics(net) -> None:
    """NaN or inf in an active element's static value or `scaling`: named, before anything
    (the feeder's import would only see a NaN bus total)."""
    in_service_bus = net.bus.index[net.bus.in_service]
    for kind in ELEMENTS:
        tab = net[kind]
        if len(tab) == 0:
            continue
        active = tab.in_service.to_numpy(bool) & tab.bus.isin(in_service_bus).to_numpy()
        for col in ("scaling", *COLUMNS):
            bad = active & ~np.isfinite(tab[col].to_numpy(float))
            if bad.any():
                idx = tab.index[bad].tolist()
                raise ValueError(f"`net.{kind}.{col}` is NaN or infinite for {idx[:5]}"
                                 f"{' ...' if len(idx) > 5 else ''}.")  # fmt: skip


def _aggregate(net, frames, feeder: Feeder, bus_of: dict, start, step_seconds) -> Profiles:
    """Sum the element profiles per feeder bus (see `profiles_from_pandapower`)."""
    n_t = next(iter(frames.values())).shape[0]
    in_service_bus = set(net.bus.index[net.bus.in_service].tolist())
    p = np.zeros((n_t, feeder.n_bus))
    q = np.zeros((n_t, feeder.n_bus))
    for kind, sign in ELEMENTS.items():
        tab = net[kind]
        if len(tab) == 0:
            continue
        target = np.array([bus_of.get(int(b), -1) for b in tab.bus])
        _check_elements(net, frames, kind, tab, target, in_service_bus)
        active = tab.in_service.to_numpy(bool) & tab.bus.isin(in_service_bus).to_numpy()
        weight = np.where(active, sign * tab.scaling.to_numpy(float), 0.0)
        keep = (target >= 0) & (weight != 0)
        for col, out in (("p_mw", p), ("q_mvar", q)):
            static = np.where(keep, tab[col].to_numpy(float), 0.0)  # no NaN * 0 from the rest
            values = np.broadcast_to(static, (n_t, len(tab))).copy()
            if (kind, col) in frames:
                frame = frames[(kind, col)]
                pos = tab.index.get_indexer(frame.columns)
                values[:, pos] = np.where(keep[pos], frame.to_numpy(dtype=np.float64), 0.0)
            incidence = np.zeros((len(tab), feeder.n_bus))
            incidence[np.nonzero(keep)[0], target[keep]] = weight[keep]
            out += values @ incidence
    if start is None:
        first = next(iter(frames.values())).index[0]
        start = str(np.datetime64(first, "m")) if hasattr(first, "year") else "2016-01-01T00:00"
    return Profiles(jnp.asarray(p), jnp.asarray(q), jnp.arange(n_t), int(step_seconds),
                    str(start), feeder.name, feeder.fingerprint())  # fmt: skip


def _import_simbench():
    try:
        import simbench
    except ImportError as e:
        raise ImportError(f"SimBench grids need the `simbench` package: {SIMBENCH_INSTALL}") from e
    return simbench


def simbench_net(code: str):
    """The pandapower network of a SimBench grid code, with a clear error for unknown codes."""
    import warnings

    sb = _import_simbench()
    codes = sb.collect_all_simbench_codes()
    if code not in codes:
        close = [c for c in codes if c.split("-")[1:3] == str(code).split("-")[1:3]][:5]
        raise ValueError(
            f"Unknown SimBench code {code!r}; e.g. {', '.join(close or codes[:5])} "
            f"({len(codes)} codes in simbench.collect_all_simbench_codes())."
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sb.get_simbench_net(code)


def simbench(code: str, *, q_ratio: float = 0.44) -> tuple[Feeder, Profiles]:
    """A SimBench grid and its year of load, PV, wind and storage profiles.

    The grid must be radial once its open switches are out. DERs: one inverter at every
    bus with in-service static generators, with IEEE 1547 Category B var capability
    `q_hat = q_ratio * (sum of the generators' sn_mva at that bus)` and VVO limits
    `[-q_hat, +q_hat]`.

    **Arguments:**

    - `code`: a SimBench code, e.g. `"1-MV-rural--2-sw"` or `"1-LV-rural1--2-sw"`.
    - `q_ratio`: var capability per MVA of generation (0.44 for Category B).

    **Returns:**

    `(feeder, profiles)`: the [`neogrid_jax.Feeder`][] (named `simbench:CODE`) and the
    year's [`neogrid_jax.Profiles`][] (35,136 quarter-hours of 2016).

    **Raises:**

    `ImportError` without the `simbench` package; `ValueError` for an unknown code, a
    meshed grid, or a grid without generators.
    """
    check_positive(q_ratio, "q_ratio")
    net = simbench_net(code)
    sb = _import_simbench()
    sgen = net.sgen[net.sgen.in_service]
    if len(sgen) == 0:
        raise ValueError(f"SimBench grid {code!r} has no in-service static generators (DERs).")
    try:
        imp = _import_pandapower(net)
        # Generators on buses fused by closed bus-bus switches share one inverter.
        at = sgen.bus.map(lambda b: imp.bus_map.get(int(b), -1))
        if bool((at < 0).any()):
            raise ValueError("a static generator sits at the slack bus or outside the feeder")
        capacity = sgen.sn_mva.groupby(at).sum()
        der = [int(i) for i in capacity.index]
        q_hat = q_ratio * capacity.to_numpy(float)
        feeder = _make_feeder(name=f"simbench:{code}", **imp.fields, der_buses=der,
                              q_min=-q_hat, q_max=q_hat, q_hat=q_hat)  # fmt: skip
    except (ValueError, KeyError) as e:
        raise ValueError(f"SimBench grid {code!r} cannot be used: {e}") from e
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        absolute = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
    start = "2016-01-01T00:00"
    if "load" in net.profiles and "time" in net.profiles["load"]:
        first = str(net.profiles["load"]["time"].iloc[0])  # "01.01.2016 00:00"
        day, month, rest = first.split(".", 2)
        year, clock = rest.split(" ")
        start = f"{year}-{month}-{day}T{clock}"
    frames = _element_frames(net, absolute)
    _check_statics(net)
    return feeder, _aggregate(net, frames, feeder, imp.bus_map, start, STEP_SECONDS)
