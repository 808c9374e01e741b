"""The named grids and every prefix: what `--feeder NAME` can mean, in one place.

| name | grid |
|---|---|
| `ieee33`, `ieee33-paper8` | pandapower `case33bw` (all 32 load buses, or the paper's 8) |
| `cigre-mv`, `cigre-lv` | pandapower's CIGRE benchmark feeders |
| `ieee13`, `ieee34`, `ieee37`, `ieee123` | the packaged OpenDSS IEEE test feeders |
| `simbench:CODE` | a SimBench grid with its year of profiles |
| `pandapower:PATH` | a network saved by `pandapower.to_json` (with `profiles`: its year) |
| `opendss:PATH` | any OpenDSS circuit |

A new grid source adds its prefix or names here, and nothing else changes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import numpy as np

from .._errors import renamed
from .._profiles import Profiles
from .base import AbstractFeeder
from .der_limits import idle_sgens, sgen_feeder
from .multiphase import MultiphaseFeeder
from .opendss import CIRCUITS, circuit_path, from_opendss
from .opendss_year import CIRCUIT_YEARS, circuit_has_year, profiles_from_opendss
from .packaged import cigre_lv, cigre_mv, ieee33
from .pandapower import read_pandapower
from .pandapower_profiles import profiles_from_pandapower
from .simbench import simbench, simbench_idle_sgens

SIMBENCH_PREFIX = "simbench:"
OPENDSS_PREFIX = "opendss:"
PANDAPOWER_PREFIX = "pandapower:"
MULTIPHASE_NAMES = tuple(CIRCUITS)  # the packaged OpenDSS circuits


@dataclasses.dataclass(frozen=True)
class Grid:
    """A named grid: the feeder, and what the main job needs to know about it.

    **Fields:** `name` (as asked for), `feeder`, `description`, `paper` (compare the tables
    with the paper's), `scaled_perturbation` (dataset 1's reactive perturbation is scaled
    per DER bus by [`neogrid_jax.der_load_scale`][] and zero elsewhere, instead of the
    paper's uniform -0.8..0.2 MVAr on every bus), `bus_offset` (added to pandapower bus
    indices in plots: 1 gives the paper's numbering), `profiles` (a year of time series,
    or `None`), `recipe` (how the main job makes its scenarios: `"paper"`, the paper's
    synthetic +-10 % loads; `"multiphase"`, per-port load variation and PV; `"year"`,
    training and held-out weeks of `profiles`), `circuit` (an OpenDSS feeder's circuit
    file, or `None`).
    """

    name: str
    feeder: AbstractFeeder
    description: str
    paper: bool = False
    scaled_perturbation: bool = False
    bus_offset: int = 0
    profiles: Profiles | None = None
    recipe: str = "paper"
    circuit: str | None = None


class _Named:
    """A named radial feeder: its builder and the job's facts about it."""

    def __init__(
        self,
        build: Callable[[], AbstractFeeder],
        description: str,
        paper: bool,
        scaled_perturbation: bool,
        bus_offset: int,
    ):
        self.build, self.description = build, description
        self.paper, self.scaled_perturbation, self.bus_offset = (
            paper,
            scaled_perturbation,
            bus_offset,
        )

    def grid(self, name: str) -> Grid:
        return Grid(
            name,
            self.build(),
            self.description,
            self.paper,
            self.scaled_perturbation,
            self.bus_offset,
        )


FEEDERS: dict[str, _Named] = {
    "ieee33": _Named(
        ieee33, "IEEE 33-bus (case33bw), a DER at each of the 32 load buses", True, False, 1
    ),
    "ieee33-paper8": _Named(
        lambda: ieee33(der_buses="paper8"),
        "IEEE 33-bus with 8 DERs at paper buses 5, 9, 13, 17, 19, 23, 26, 33",
        True,
        False,
        1,
    ),
    "cigre-mv": _Named(
        cigre_mv,
        "CIGRE MV (14 buses, 20 kV), 11 DERs at the customer load buses, var limits scaled to load",
        False,
        True,
        0,
    ),
    "cigre-lv": _Named(
        cigre_lv,
        "CIGRE LV (40 buses, 0.4 kV, three transformers), 13 DERs at "
        "the customer buses, var limits scaled to load",
        False,
        True,
        0,
    ),
}


def multiphase_description(feeder: MultiphaseFeeder) -> str:
    """One line on a multiphase feeder, its ports and its DER sites."""
    n_ll = int(np.sum(np.asarray(feeder.port_b) >= 0))
    ports = f"{feeder.n_node} nodes" + (
        f", {n_ll} of its {feeder.n_port} ports line to line" if n_ll else ""
    )
    b = np.asarray(feeder.der_b)
    sites = (
        "node to ground"
        if np.all(b < 0)
        else "line to line"
        if np.all(b >= 0)
        else "node to ground or line to line"
    )
    return (
        f"OpenDSS circuit {feeder.name} ({ports}), {feeder.n_der} single-phase DERs "
        f"({sites}) where the loads connect, q_hat = 0.44 x their kVA, with PV"
    )


def known_names() -> str:
    """Every name and prefix, for messages and `--help`."""
    return (
        f"{', '.join(FEEDERS)}, {', '.join(MULTIPHASE_NAMES)}, {SIMBENCH_PREFIX}CODE, "
        f"{PANDAPOWER_PREFIX}PATH or {OPENDSS_PREFIX}PATH"
    )


def grid_by_name(
    name: str,
    *,
    profiles: str | os.PathLike | None = None,
    source: str | None = None,
    scenarios: str | None = None,
) -> Grid:
    """The [`Grid`][] of a name or prefix (see the module's table).

    **Arguments:**

    - `name`: a name or `prefix:...`.
    - `profiles`: with `pandapower:PATH`, a profile table (CSV or Parquet, see
        [`neogrid_jax.profiles_from_pandapower`][]) of the network's elements: the grid
        then runs on its year, as a SimBench grid does.
    - `source`: where an OpenDSS circuit's scenarios come from: `"year"` (its own load shapes, see
        [`neogrid_jax.profiles_from_opendss`][]) or `"random"` (per-port random
        snapshots); default: the year where the circuit has load shapes (the packaged
        IEEE 123 does), else random. `scenarios` is its deprecated old name (a
        `Scenarios` is net loads everywhere else).

    **Raises:**

    `ValueError` naming the known grids for an unknown `name`, for `profiles` with any
    other grid, `source` with a grid that is not an OpenDSS circuit or `"year"` for a
    circuit without load shapes, or for what the network's or the table's reader refuses.
    """
    if not isinstance(name, str):
        raise ValueError(f"`name` must be a feeder name, got {name!r}.")
    if profiles is not None and not name.startswith(PANDAPOWER_PREFIX):
        raise ValueError(
            f"`profiles` goes with a {PANDAPOWER_PREFIX}PATH network, not {name!r} "
            f"({SIMBENCH_PREFIX}CODE brings its own year)."
        )
    source = renamed(source, scenarios, "grid_by_name(scenarios=...)", "grid_by_name(source=...)")
    if source not in (None, "year", "random"):
        raise ValueError(f"`source` must be 'year' or 'random', got {source!r}.")
    if source is not None and not (name in MULTIPHASE_NAMES or name.startswith(OPENDSS_PREFIX)):
        raise ValueError(f"`source` chooses an OpenDSS circuit's recipe; {name!r} is not one.")
    if name.startswith(PANDAPOWER_PREFIX):
        return _pandapower_grid(name, profiles)
    if name.startswith(SIMBENCH_PREFIX):
        code = name[len(SIMBENCH_PREFIX) :]
        feeder, profiles = simbench(code)
        desc = (
            f"SimBench {code} ({feeder.n_bus} buses), a DER at each of the {feeder.n_der} "
            "buses with generators, q_hat = 0.44 x their sn_mva"
            + _idle_note(simbench_idle_sgens(code))
        )
        return Grid(name, feeder, desc, profiles=profiles, recipe="year")
    if name in MULTIPHASE_NAMES or name.startswith(OPENDSS_PREFIX):
        return _opendss_grid(name, source)
    if name not in FEEDERS:
        raise ValueError(f"Unknown feeder {name!r}; known feeders: {known_names()}.")
    return FEEDERS[name].grid(name)


def _idle_note(idle: list[int]) -> str:
    """The report's words on the static generators left out as no DER site, if any."""
    if not idle:
        return ""
    return (
        f" ({len(idle)} static generator{'s' if len(idle) > 1 else ''} rated zero and "
        f"producing nothing left out: sgen {', '.join(map(str, idle[:10]))}"
        f"{' ...' if len(idle) > 10 else ''})"
    )


def _opendss_grid(name: str, source: str | None) -> Grid:
    path = circuit_path(name) if name in MULTIPHASE_NAMES else name[len(OPENDSS_PREFIX) :]
    feeder = from_opendss(path, name=name) if name in MULTIPHASE_NAMES else from_opendss(path)
    desc = multiphase_description(feeder)
    if source == "random" or (
        source is None
        and not (
            name in CIRCUIT_YEARS or (name.startswith(OPENDSS_PREFIX) and circuit_has_year(path))
        )
    ):
        return Grid(name, feeder, desc, recipe="multiphase", circuit=str(path))
    year = profiles_from_opendss(feeder, path)
    scale = np.asarray(year.load_scale)
    shared = bool(np.all(scale == scale[:, :1]))
    desc += (
        f"; the circuit's own year ({len(year)} {year.step_name}): "
        + (
            "every load follows one load shape (each customer's own shape would need one "
            "per load in the circuit)"
            if shared
            else "each load follows its own shape"
        )
        + (
            "; PV at the DER sites from the circuit's own PVSystems (their irradiance "
            "shapes, temperatures and limits)"
            if feeder.der_elements
            else "; PV at the DER sites on the circuit's `pvshape`, if it has one"
        )
    )
    return Grid(name, feeder, desc, profiles=year, recipe="year", circuit=str(path))


def _pandapower_grid(name: str, profiles) -> Grid:
    path = name[len(PANDAPOWER_PREFIX) :]
    net = read_pandapower(path)
    feeder = sgen_feeder(net, name=name)
    desc = (
        f"pandapower network {os.path.basename(path)} ({feeder.n_bus} buses), a DER at each "
        f"of the {feeder.n_der} buses with generators, q_hat = 0.44 x their sn_mva"
        + _idle_note(idle_sgens(net))
    )
    if profiles is None:
        return Grid(name, feeder, desc, scaled_perturbation=True)
    year = profiles_from_pandapower(net, profiles, feeder=feeder)
    return Grid(
        name,
        feeder,
        desc + f", with its {len(year)}-step profile table",
        profiles=year,
        recipe="year",
    )


def feeder_by_name(name: str) -> AbstractFeeder:
    """Build a named feeder: `"ieee33"`, `"ieee33-paper8"`, `"cigre-mv"`, `"cigre-lv"`,
    `"simbench:CODE"` for a SimBench grid (see [`neogrid_jax.simbench`][]), one of the
    packaged multiphase IEEE feeders `"ieee13"`, `"ieee34"`, `"ieee37"`, `"ieee123"`, or
    `"opendss:PATH"` for any OpenDSS circuit (see [`neogrid_jax.from_opendss`][]).

    **Raises:**

    `ValueError` naming the known feeders for an unknown `name`.
    """
    opendss = name in MULTIPHASE_NAMES or name.startswith(OPENDSS_PREFIX)
    return grid_by_name(name, source="random" if opendss else None).feeder
