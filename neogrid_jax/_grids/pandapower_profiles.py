"""Time series on pandapower networks: element profiles aggregated per feeder bus as
pandapower aggregates its elements (`profiles_from_pandapower`), and the profile tables
that carry them (`read_profile_table`, `save_profile_table`)."""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .._io import atomic_write_bytes, atomic_write_text
from .._profiles import STEP_SECONDS, Profiles
from .pandapower import import_pandapower, network_name, pandapower_bus_map
from .radial import Feeder, _make_feeder

PARQUET_INSTALL = 'pip install "neogrid-jax[parquet]"'


# Elements whose power pandapower adds to a bus's demand, with the sign of consumption.
ELEMENTS = {"load": 1.0, "sgen": -1.0, "storage": 1.0}


COLUMNS = ("p_mw", "q_mvar")


UNSUPPORTED = ("gen", "motor", "ward", "xward", "asymmetric_load", "asymmetric_sgen")


def element_frames(net, element_profiles: Mapping) -> dict[tuple[str, str], Any]:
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
        if n_cols == 0 and len(frame) == 0:
            # no element and no step: what simbench gives for a grid without storage (its
            # scenario-0 grids), which carries nothing and so changes nothing
            continue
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
    element_profiles: Mapping | str | os.PathLike,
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
        them; or the path of a profile table (CSV or Parquet, see
        [`read_profile_table`][]), whose time column gives `start` and `step_seconds`.
        Elements: `load`, `sgen`, `storage` (charging positive); columns `p_mw`,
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
    element indices of `net`, empty frames or frames of different lengths, a table that
    [`read_profile_table`][] refuses, NaN or inf in
    a frame or in an active element's static value or `scaling`, or an element with a
    profile at the slack bus (its power changes no voltage) or at an out-of-service bus
    (pandapower ignores it).
    """
    if isinstance(element_profiles, str | os.PathLike):
        element_profiles, table_start, step_seconds = read_profile_table(element_profiles)
        start = table_start if start is None else start
    frames = element_frames(net, element_profiles)
    check_statics(net)
    if feeder is None:
        imp = import_pandapower(net)
        feeder = _make_feeder(
            name=network_name(net), **imp.fields, der_buses=[], q_min=0.0, q_max=0.0, q_hat=0.0
        )
        bus_of = imp.bus_map
    else:
        bus_of = pandapower_bus_map(net, feeder)
    return aggregate_profiles(net, frames, feeder, bus_of, start, step_seconds)


def check_profiled_elements(net, frames, kind: str, tab, target, in_service_bus) -> None:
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


def check_statics(net) -> None:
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
                raise ValueError(
                    f"`net.{kind}.{col}` is NaN or infinite for {idx[:5]}"
                    f"{' ...' if len(idx) > 5 else ''}."
                )


def element_weights(net, bus_of: dict, in_service_bus: set):
    """Per element table of `net` with rows (`load`, `sgen`, `storage`): `(kind, table,
    target, weight, keep)`, each element's feeder bus (`-1` off the feeder), its signed
    scaling (`0` out of service), and whether it reaches a bus with a nonzero weight."""
    for kind, sign in ELEMENTS.items():
        tab = net[kind]
        if len(tab) == 0:
            continue
        target = np.array([bus_of.get(int(b), -1) for b in tab.bus])
        active = tab.in_service.to_numpy(bool) & tab.bus.isin(in_service_bus).to_numpy()
        weight = np.where(active, sign * tab.scaling.to_numpy(float), 0.0)
        yield kind, tab, target, weight, (target >= 0) & (weight != 0)


def aggregate_profiles(net, frames, feeder: Feeder, bus_of: dict, start, step_seconds) -> Profiles:
    """Sum the element profiles per feeder bus (see `profiles_from_pandapower`)."""
    n_t = next(iter(frames.values())).shape[0]
    in_service_bus = set(net.bus.index[net.bus.in_service].tolist())
    p = np.zeros((n_t, feeder.n_bus))
    q = np.zeros((n_t, feeder.n_bus))
    for kind, tab, target, weight, keep in element_weights(net, bus_of, in_service_bus):
        check_profiled_elements(net, frames, kind, tab, target, in_service_bus)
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
    return Profiles(
        jnp.asarray(p),
        jnp.asarray(q),
        jnp.arange(n_t),
        int(step_seconds),
        str(start),
        feeder.name,
        feeder.fingerprint(),
    )


TIME_COLUMN = "time"


def _table_format(path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise ValueError(f"`path`: a profile table is a .csv or .parquet file, got {str(path)!r}.")
    return suffix[1:]


def read_profile_table(path: str | os.PathLike) -> tuple[dict, str, int]:
    """Read a profile table: a `time` column and one column per element and quantity,
    named as pandapower's time-series data sources name them, `<element>.<quantity>.<index>`
    (for example `load.p_mw.3`, `sgen.p_mw.0`, `storage.q_mvar.1`), in MW / MVAr.

    **Returns:**

    `(element_profiles, start, step_seconds)`: `(element, quantity) -> DataFrame` (time x
    element index) for [`neogrid_jax.profiles_from_pandapower`][], the first time stamp
    (ISO 8601) and the step length.

    **Raises:**

    `ValueError` naming the problem for a missing or unreadable file, a missing time
    column, time stamps that do not parse, duplicate time stamps, gaps or an uneven step,
    a column not named `<element>.<quantity>.<index>`, or a value that is not a number;
    `ImportError` for Parquet without `pyarrow`.
    """
    fmt = _table_format(path)
    if not os.path.isfile(path):
        raise ValueError(f"`path`: no profile table at {str(path)!r}.")
    try:
        frame = (
            pd.read_csv(path, float_precision="round_trip")
            if fmt == "csv"
            else pd.read_parquet(path)
        )
    except ImportError as e:
        raise ImportError(f"Parquet profile tables need pyarrow: {PARQUET_INSTALL}") from e
    except Exception as e:  # pandas' parser errors
        raise ValueError(f"`path`: cannot read the profile table {str(path)!r}: {e}") from e
    if TIME_COLUMN not in frame.columns:
        raise ValueError(
            f"`path`: the profile table has no {TIME_COLUMN!r} column; its columns "
            f"are {list(frame.columns)[:5]}."
        )
    try:
        times = pd.to_datetime(frame[TIME_COLUMN], format="ISO8601").to_numpy("datetime64[s]")
    except (ValueError, TypeError) as e:
        raise ValueError(
            f"`path`: the {TIME_COLUMN!r} column must hold ISO 8601 time stamps "
            f"(e.g. 2016-01-01T00:15): {e}"
        ) from e
    if len(times) < 2:
        raise ValueError("`path`: the profile table needs at least two time steps.")
    step = np.diff(times).astype(np.int64)
    if np.any(step == 0):
        row = int(np.argmax(step == 0)) + 1
        raise ValueError(f"`path`: duplicate time stamp {times[row]} (rows {row - 1} and {row}).")
    if np.any(step <= 0) or np.any(step != step[0]):
        row = int(np.argmax((step <= 0) | (step != step[0]))) + 1
        raise ValueError(
            f"`path`: the time axis must advance by one even step ({int(step[0])} s); "
            f"a gap or jump at row {row} ({times[row - 1]} -> {times[row]})."
        )
    groups: dict[tuple[str, str], dict[int, Any]] = {}
    for col in frame.columns:
        if col == TIME_COLUMN:
            continue
        parts = str(col).split(".")
        if len(parts) != 3 or not parts[2].lstrip("-").isdigit():
            raise ValueError(
                f"`path`: column {col!r} is not named <element>.<quantity>.<index> "
                "(for example load.p_mw.3)."
            )
        values = pd.to_numeric(frame[col], errors="coerce").to_numpy(float)
        group = groups.setdefault((parts[0], parts[1]), {})
        if int(parts[2]) in group:
            raise ValueError(
                f"`path`: two columns for {parts[0]} {int(parts[2])}'s "
                f"{parts[1]} (one of them {col!r}): each element and quantity "
                "needs one column."
            )
        group[int(parts[2])] = values
    if not groups:
        raise ValueError("`path`: the profile table has no element columns.")
    index = pd.RangeIndex(len(times))
    profiles = {key: pd.DataFrame(cols, index=index) for key, cols in groups.items()}
    return profiles, _stamp(times[0]), int(step[0])


def _stamp(time) -> str:
    """An ISO 8601 time stamp to the minute, or to the second where it has seconds."""
    t = np.datetime64(time, "s")
    return str(np.datetime64(t, "m")) if t == np.datetime64(t, "m") else str(t)


def save_profile_table(
    element_profiles: Mapping,
    path: str | os.PathLike,
    *,
    start: str = "2016-01-01T00:00",
    step_seconds: int = STEP_SECONDS,
) -> Path:
    """Write element time series as a profile table ([`read_profile_table`][]'s format),
    atomically; CSV or Parquet by the file's suffix. Time stamps are written to the
    minute, or to the second where the start or the step has seconds, so that
    [`read_profile_table`][] reads back the same axis.

    **Arguments:**

    - `element_profiles`: `(element, quantity)` (or `"element.quantity"`) -> a DataFrame,
        time x element index (as `simbench.get_absolute_values(net, True)` returns them).
    - `path`: a `.csv` or `.parquet` file.
    - `start`, `step_seconds`: the time axis: an ISO 8601 time stamp and a whole, positive
        number of seconds.

    **Raises:**

    `ValueError` (and no file written) for a `start` that does not parse, a step that is
    not a positive whole number of seconds, fewer than two steps, frames of different
    lengths, or element columns that are not indices or name one element twice.
    """
    fmt = _table_format(path)
    if (
        isinstance(step_seconds, bool)
        or not isinstance(step_seconds, int | np.integer)
        or (step_seconds <= 0)
    ):
        raise ValueError(
            f"`step_seconds` must be a positive whole number of seconds, got {step_seconds!r}."
        )
    try:
        first = np.datetime64(str(start), "s")
    except ValueError:
        raise ValueError(
            f"`start` must be an ISO 8601 time stamp (e.g. 2016-01-01T00:00), got {start!r}."
        ) from None
    n_t = {len(f) for f in element_profiles.values()}
    if len(n_t) != 1:
        raise ValueError(f"`element_profiles` have different lengths: {sorted(n_t)}.")
    n = n_t.pop()
    if n < 2:
        raise ValueError("`element_profiles` need at least two time steps for a table.")
    times = first + np.arange(n) * np.timedelta64(int(step_seconds), "s")
    whole_minutes = first == np.datetime64(first, "m") and step_seconds % 60 == 0
    cols = {TIME_COLUMN: np.datetime_as_string(times, unit="m" if whole_minutes else "s")}
    for key, frame in element_profiles.items():
        kind, quantity = key.split(".", 1) if isinstance(key, str) else key
        for c in frame.columns:
            try:
                index = int(c)
            except (TypeError, ValueError):
                raise ValueError(
                    f"`element_profiles[{key!r}]`: column {c!r} is not an element index."
                ) from None
            name = f"{kind}.{quantity}.{index}"
            if name in cols or str(c) != str(index):
                raise ValueError(
                    f"`element_profiles[{key!r}]`: column {c!r} names element "
                    f"{index} {'twice' if name in cols else 'as not a plain index'}"
                    "."
                )
            cols[name] = frame[c].to_numpy(float)
    table = pd.DataFrame(cols)
    if fmt == "csv":
        return atomic_write_text(path, table.to_csv(index=False))
    buf = io.BytesIO()
    try:
        table.to_parquet(buf, index=False)
    except ImportError as e:
        raise ImportError(f"Parquet profile tables need pyarrow: {PARQUET_INSTALL}") from e
    return atomic_write_bytes(path, buf.getvalue())
