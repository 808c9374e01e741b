"""SimBench grids and their year of profiles: the one module that imports `simbench`."""

from __future__ import annotations

import copy
import functools
import warnings
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .._checks import check_positive
from .._errors import renamed
from .._profiles import STEP_SECONDS, ProfileFactors, Profiles
from .der_limits import idle_sgens, sgen_feeder_and_map
from .pandapower_profiles import (
    COLUMNS,
    ELEMENTS,
    aggregate_profiles,
    check_profiled_elements,
    check_statics,
    element_frames,
    element_weights,
)
from .radial import Feeder

# Above this size the dense year (p and q, float64) is not built: the profiles stay
# factored (a SimBench MV grid's year is 54 MB dense; an MVLV grid's 3 GB).
DENSE_MAX_BYTES = 256 * 2**20
# The relative profiles of each element kind's columns (simbench's get_absolute_values).
PROFILE_TABLES = {
    ("load", "p_mw"): ("load", "_pload"),
    ("load", "q_mvar"): ("load", "_qload"),
    ("sgen", "p_mw"): ("renewables", ""),
    ("storage", "p_mw"): ("storage", ""),
}

SIMBENCH_INSTALL = 'pip install "neogrid-jax[simbench]"'


def _import_simbench():
    try:
        import simbench
    except ImportError as e:
        raise ImportError(f"SimBench grids need the `simbench` package: {SIMBENCH_INSTALL}") from e
    return simbench


def simbench_net(code: str):
    """The pandapower network of a SimBench grid code, with a clear error for unknown codes.

    The grid's CSV files are parsed once per process; every call returns a fresh deep copy.
    """
    sb = _import_simbench()
    codes = sb.collect_all_simbench_codes()
    if code not in codes:
        close = [c for c in codes if c.split("-")[1:3] == str(code).split("-")[1:3]][:5]
        raise ValueError(
            f"Unknown SimBench code {code!r}; e.g. {', '.join(close or codes[:5])} "
            f"({len(codes)} codes in simbench.collect_all_simbench_codes())."
        )
    return copy.deepcopy(_parsed_net(code))  # the caller's own copy, to change at will


def simbench_idle_sgens(code: str) -> list[int]:
    """The static generators of SimBench grid `code` left out as no DER site
    (`idle_sgens`), read from the parsed net without a copy."""
    return idle_sgens(_parsed_net(code))


@functools.lru_cache(maxsize=2)
def _parsed_net(code: str):
    """`simbench.get_simbench_net(code)`, parsed once per process (its CSV files take most
    of a load: about 5 s for a 14-bus LV grid); callers get deep copies."""
    sb = _import_simbench()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sb.get_simbench_net(code)


def _relative(net, kind: str, col: str):
    """The relative profiles of `(kind, col)` (time x profile name), or `None`."""
    if (kind, col) not in PROFILE_TABLES:
        return None, ""
    table, suffix = PROFILE_TABLES[(kind, col)]
    frames = [
        net.profiles[t]
        for t in ((table,) if table != "renewables" else ("powerplants", "renewables"))
        if t in net.profiles
    ]
    if not frames:
        return None, suffix
    return pd.concat([f.drop(columns="time", errors="ignore") for f in frames], axis=1), suffix


def factored_year(net, feeder: Feeder, bus_map: dict) -> ProfileFactors:
    """The year of a SimBench net in factored form (see [`neogrid_jax.ProfileFactors`][]):
    `p_bus(t) = sum_e sign_e scaling_e active_e rel_{profile_e}(t) value_e`, as
    `simbench.get_absolute_values` and the dense aggregation compute it, with one basis
    column per relative profile in use and one constant column (elements without a
    profile, and columns without profiles, keep their static value)."""
    if len(net.gen) and bool(net.gen.in_service.any()):
        raise ValueError(
            "Profiles for 'gen' elements are not supported (only "
            f"{', '.join(ELEMENTS)}); remove them from the network."
        )
    in_service_bus = set(net.bus.index[net.bus.in_service].tolist())
    columns: dict[tuple[str, str], int] = {("const", ""): 0}
    series = [None]
    entries = {c: [] for c in COLUMNS}  # (basis column, bus, weight x value)
    for kind, tab, target, weight, keep in element_weights(net, bus_map, in_service_bus):
        profiled = {}
        for col in COLUMNS:
            rel, suffix = _relative(net, kind, col)
            names = tab["profile"] if rel is not None and "profile" in tab else None
            has = np.zeros(len(tab), bool) if names is None else names.notna().to_numpy()
            if has.any():
                wanted = (names[has] + suffix).tolist()
                missing = sorted(set(wanted) - set(rel.columns))
                if missing:
                    raise ValueError(
                        f"`net.{kind}` profiles {missing[:5]} are missing in `net.profiles`."
                    )
            profiled[col] = pd.DataFrame(columns=tab.index[has])
            value = tab[col].to_numpy(float)
            for e in np.nonzero(keep)[0]:
                key = ("const", "")
                if has[e]:
                    key = (kind + col, names.iloc[e] + suffix)
                    if key not in columns:
                        columns[key] = len(series)
                        series.append(rel[key[1]].to_numpy(float))
                entries[col].append((columns[key], target[e], weight[e] * value[e]))
        check_profiled_elements(
            net, {(kind, c): f for c, f in profiled.items()}, kind, tab, target, in_service_bus
        )
    n_t = max((len(f) for f in net.profiles.values()), default=1)  # every table: the year
    basis = np.stack([np.ones(n_t)] + series[1:], axis=1)
    weights = {}
    for col in COLUMNS:
        w = np.zeros((basis.shape[1], feeder.n_bus))
        if entries[col]:
            k, b, x = (np.array(a) for a in zip(*entries[col]))
            np.add.at(w, (k.astype(np.int64), b.astype(np.int64)), x)
        weights[col] = w
    return ProfileFactors(
        jnp.asarray(basis), jnp.asarray(weights["p_mw"]), jnp.asarray(weights["q_mvar"])
    )


def _start(net) -> str:
    start = "2016-01-01T00:00"
    if "load" in net.profiles and "time" in net.profiles["load"]:
        first = str(net.profiles["load"]["time"].iloc[0])  # "01.01.2016 00:00"
        day, month, rest = first.split(".", 2)
        year, clock = rest.split(" ")
        start = f"{year}-{month}-{day}T{clock}"
    return start


def simbench(
    code: str,
    *,
    var_ratio: float = 0.44,
    q_ratio: float | None = None,
    factored: bool | None = None,
    der_buses: Sequence[int] | None = None,
    q_hat: float | Sequence[float] | None = None,
) -> tuple[Feeder, Profiles]:
    """A SimBench grid and its year of load, PV, wind and storage profiles.

    The grid must be radial once its open switches are out. DERs: one inverter at every
    bus with in-service static generators, with IEEE 1547 Category B var capability
    `q_hat = var_ratio * (sum of the generators' sn_mva at that bus)` and VVO limits
    `[-q_hat, +q_hat]`. A generator rated zero that produces nothing (a placeholder, as
    one whole MV+LV grid has) is no DER site: it is left out, with one logged line naming
    it ([`neogrid_jax.sgen_feeder`][]).

    **Arguments:**

    - `code`: a SimBench code, e.g. `"1-MV-rural--2-sw"` or `"1-LV-rural1--2-sw"`.
    - `var_ratio`: var capability per MVA of generation (0.44 for Category B).
    - `q_ratio`: the deprecated old name of `var_ratio`.
    - `factored`: keep the year in its exact factored form
        ([`neogrid_jax.ProfileFactors`][]: each relative profile per step, and its share at
        every bus) instead of dense `(T, N)` arrays. Default: factored where the dense year
        would exceed 256 MiB (the MV+LV grids; the dense year of `1-MVLV-rural-all-2-sw`
        is 3 GB), dense otherwise (so the small grids' numbers stay those of the dense
        aggregation, to the bit). A window of a factored year is `profiles.subset(rows)`
        or `profiles.window(start, stop)`, and its `p`, `q` are dense.
    - `der_buses`, `q_hat`: choose the DER sites (pandapower bus indices) and their var
        capability (MVAr) explicitly where the data's generators are poor (see
        [`neogrid_jax.sgen_feeder`][]).

    **Returns:**

    `(feeder, profiles)`: the [`neogrid_jax.Feeder`][] (named `simbench:CODE`) and the
    year's [`neogrid_jax.Profiles`][] (35,136 quarter-hours of 2016).

    **Raises:**

    `ImportError` without the `simbench` package; `ValueError` for an unknown code, a
    meshed grid, a grid without generators, or a `factored` that is not a bool or `None`.
    """
    var_ratio = check_positive(
        renamed(var_ratio, q_ratio, "q_ratio", "var_ratio", 0.44), "var_ratio"
    )
    if factored not in (None, True, False):
        raise ValueError(f"`factored` must be True, False or None (by size), got {factored!r}.")
    net = simbench_net(code)
    sb = _import_simbench()
    try:
        feeder, bus_map = sgen_feeder_and_map(
            net, f"simbench:{code}", var_ratio, der_buses=der_buses, q_hat=q_hat
        )
    except (ValueError, KeyError) as e:
        raise ValueError(f"SimBench grid {code!r} cannot be used: {e}") from e
    check_statics(net)
    n_t = len(net.profiles["load"]) if "load" in net.profiles else 0
    if factored is None:
        factored = 2 * 8 * n_t * feeder.n_bus > DENSE_MAX_BYTES
    if factored:
        try:
            factors = factored_year(net, feeder, bus_map)
        except (ValueError, KeyError) as e:
            raise ValueError(f"SimBench grid {code!r} cannot be used: {e}") from e
        steps = factors.basis.shape[0]
        return feeder, Profiles(
            None,
            None,
            jnp.arange(steps),
            STEP_SECONDS,
            _start(net),
            feeder.name,
            feeder.fingerprint(),
            factors=factors,
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        absolute = sb.get_absolute_values(net, profiles_instead_of_study_cases=True)
    frames = element_frames(net, absolute)
    return feeder, aggregate_profiles(net, frames, feeder, bus_map, _start(net), STEP_SECONDS)
