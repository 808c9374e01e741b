"""SimBench grids and their year of profiles: the one module that imports `simbench`."""

from __future__ import annotations

import warnings

from .._checks import check_positive
from .._errors import renamed
from .._profiles import STEP_SECONDS, Profiles
from .pandapower import _aggregate, _check_statics, _element_frames, _sgen_feeder
from .radial import Feeder

SIMBENCH_INSTALL = 'pip install "neogrid-jax[simbench]"'


def _import_simbench():
    try:
        import simbench
    except ImportError as e:
        raise ImportError(f"SimBench grids need the `simbench` package: {SIMBENCH_INSTALL}") from e
    return simbench


def simbench_net(code: str):
    """The pandapower network of a SimBench grid code, with a clear error for unknown codes."""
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


def simbench(code: str, *, var_ratio: float = 0.44,
             q_ratio: float | None = None) -> tuple[Feeder, Profiles]:  # fmt: skip
    """A SimBench grid and its year of load, PV, wind and storage profiles.

    The grid must be radial once its open switches are out. DERs: one inverter at every
    bus with in-service static generators, with IEEE 1547 Category B var capability
    `q_hat = var_ratio * (sum of the generators' sn_mva at that bus)` and VVO limits
    `[-q_hat, +q_hat]`.

    **Arguments:**

    - `code`: a SimBench code, e.g. `"1-MV-rural--2-sw"` or `"1-LV-rural1--2-sw"`.
    - `var_ratio`: var capability per MVA of generation (0.44 for Category B).
    - `q_ratio`: the deprecated old name of `var_ratio`.

    **Returns:**

    `(feeder, profiles)`: the [`neogrid_jax.Feeder`][] (named `simbench:CODE`) and the
    year's [`neogrid_jax.Profiles`][] (35,136 quarter-hours of 2016).

    **Raises:**

    `ImportError` without the `simbench` package; `ValueError` for an unknown code, a
    meshed grid, or a grid without generators.
    """
    var_ratio = check_positive(renamed(var_ratio, q_ratio, "q_ratio", "var_ratio", 0.44),
                               "var_ratio")  # fmt: skip
    net = simbench_net(code)
    sb = _import_simbench()
    try:
        feeder, bus_map = _sgen_feeder(net, f"simbench:{code}", var_ratio)
    except (ValueError, KeyError) as e:
        raise ValueError(f"SimBench grid {code!r} cannot be used: {e}") from e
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
    return feeder, _aggregate(net, frames, feeder, bus_map, start, STEP_SECONDS)
