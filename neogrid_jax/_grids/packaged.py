"""The packaged networks (IEEE 33, CIGRE MV and LV): pandapower's own networks, stored as
feeder data that ships with the package (`neogrid_jax/networks/*.npz`, written by
`write_packaged_networks` from pandapower's constructors and compared with them to the bit
by the tests), so that building one needs no pandapower."""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._errors import renamed
from .._io import atomic_savez, read_npz
from .der_limits import VAR_PER_LOAD_MVA, load_scaled
from .pandapower import PandapowerImport, import_pandapower, imported_feeder
from .radial import IEEE33_Q_HAT, IEEE33_Q_MAX, IEEE33_Q_MIN, Feeder

IEEE33_ALT_DER_BUSES = (4, 8, 12, 16, 18, 22, 25, 32)  # pandapower indices


# The packaged networks' pandapower constructors. Building one imports pandapower (about
# 3.5 s) and parses its case file, so their feeder data ships with the package
# (`networks/<name>.npz`, written by `write_packaged_networks` from these constructors; the
# tests check it against them to the bit) and is read once per process (`_packaged_network`).
_PACKAGED = {
    "ieee33": lambda pn: pn.case33bw(),
    "cigre-mv": lambda pn: pn.create_cigre_network_mv(with_der=False),
    "cigre-lv": lambda pn: pn.create_cigre_network_lv(),
}


PACKAGED_NETWORKS = Path(__file__).resolve().parents[1] / "networks"


def pandapower_packaged(name: str) -> PandapowerImport:
    """The packaged network `name` imported from pandapower's own constructor now."""
    import pandapower.networks as pn

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = _PACKAGED[name](pn)
    return import_pandapower(net)


def write_packaged_networks(folder: str | os.PathLike = PACKAGED_NETWORKS) -> list[Path]:
    """Write the packaged networks' feeder data (`<name>.npz`, atomically) from
    pandapower's constructors, to refresh them after a pandapower release changes one."""
    import pandapower

    paths = []
    for name in _PACKAGED:
        imp = pandapower_packaged(name)
        arrays = {k: v for k, v in imp.fields.items() if isinstance(v, np.ndarray)}
        scalars = {k: v for k, v in imp.fields.items() if k not in arrays}
        scalars["bus_names"] = list(scalars["bus_names"])
        meta = dict(network=name, source=f"pandapower {pandapower.__version__}", fields=scalars)
        keys = np.asarray(list(imp.bus_map), dtype=np.int64)
        values = np.asarray([imp.bus_map[k] for k in imp.bus_map], dtype=np.int64)
        paths.append(
            atomic_savez(
                Path(folder) / f"{name}.npz",
                meta,
                **arrays,
                bus_map_keys=keys,
                bus_map_values=values,
            )
        )
    return paths


@functools.cache
def _packaged_network(name: str) -> PandapowerImport:
    """The packaged network `name` as feeder data, read once per process from the file
    that ships with the package; every caller shares it, so its arrays are read-only."""
    meta, arrays = read_npz(PACKAGED_NETWORKS / f"{name}.npz", f"packaged network {name!r}")
    keys, values = arrays.pop("bus_map_keys"), arrays.pop("bus_map_values")
    for value in arrays.values():
        value.setflags(write=False)
    fields = dict(meta["fields"], **arrays)
    fields["bus_names"] = tuple(fields["bus_names"])
    return PandapowerImport(fields, dict(zip(keys.tolist(), values.tolist())))


def ieee33(
    *,
    der_buses: Sequence[int] | str | None = None,
    q_min: float | Sequence[float] = IEEE33_Q_MIN,
    q_max: float | Sequence[float] = IEEE33_Q_MAX,
    q_hat: float | Sequence[float] = IEEE33_Q_HAT,
) -> Feeder:
    """The IEEE 33-bus feeder (Baran & Wu 1989; pandapower `case33bw`).

    **Arguments:**

    - `der_buses`: pandapower bus indices of the DERs; default every load bus (all 32);
        `"paper8"` for the alternative placement at paper buses
        {5, 9, 13, 17, 19, 23, 26, 33}.
    - `q_min`, `q_max`: VVO var limits per DER (default -0.1, +0.6 MVAr).
    - `q_hat`: VVC var capacity per DER (default 0.6 MVAr).

    **Returns:**

    A [`neogrid_jax.Feeder`][] with 32 buses.
    """
    if isinstance(der_buses, str):
        if der_buses != "paper8":
            raise ValueError(f"Unknown DER placement {der_buses!r}; use 'paper8' or a list.")
        der_buses = IEEE33_ALT_DER_BUSES
    return imported_feeder(
        _packaged_network("ieee33"),
        "ieee33",
        der_buses=der_buses,
        q_min=q_min,
        q_max=q_max,
        q_hat=q_hat,
    )


CIGRE_MV_DER_BUSES = (3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14)


CIGRE_LV_DER_BUSES = (12, 16, 17, 18, 19, 22, 35, 36, 37, 40, 41, 42, 43)


def cigre_mv(*, var_per_load: float = VAR_PER_LOAD_MVA, var_ratio: float | None = None) -> Feeder:
    """The CIGRE MV benchmark feeder (pandapower `create_cigre_network_mv`, no DER).

    14 buses behind two 110/20 kV transformers, switches S1-S3 open as shipped (radial).
    DERs at the 11 customer load buses 3-11, 13, 14 (pandapower indices); buses 1 and
    12, whose 20 MW loads stand for the rest of the substation, carry none. Var limits
    scale with each DER bus's load ([`neogrid_jax.load_scaled_limits`][]): `var_per_load`
    MVAr per MVA of it (`var_ratio` is its deprecated old name).
    """
    var_per_load = renamed(
        var_per_load,
        var_ratio,
        "cigre_mv(var_ratio=...)",
        "cigre_mv(var_per_load=...)",
        VAR_PER_LOAD_MVA,
    )
    return load_scaled(_packaged_network("cigre-mv"), CIGRE_MV_DER_BUSES, var_per_load, "cigre-mv")


def cigre_lv(*, var_per_load: float = VAR_PER_LOAD_MVA, var_ratio: float | None = None) -> Feeder:
    """The CIGRE LV benchmark network (pandapower `create_cigre_network_lv`).

    40 buses: residential, industrial and commercial 0.4 kV feeders behind three
    20/0.4 kV transformers. DERs at the 13 customer buses (pandapower indices 12, 16-19,
    22, 35-37, 40-43); the transformer busbars R1 and C1, whose loads aggregate other
    customers, carry none. Var limits scale with each DER bus's load
    ([`neogrid_jax.load_scaled_limits`][]): `var_per_load` MVAr per MVA of it (`var_ratio`
    is its deprecated old name).
    """
    var_per_load = renamed(
        var_per_load,
        var_ratio,
        "cigre_lv(var_ratio=...)",
        "cigre_lv(var_per_load=...)",
        VAR_PER_LOAD_MVA,
    )
    return load_scaled(_packaged_network("cigre-lv"), CIGRE_LV_DER_BUSES, var_per_load, "cigre-lv")
