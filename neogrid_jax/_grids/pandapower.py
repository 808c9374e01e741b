"""Radial feeders and time series from pandapower networks.

`from_pandapower(net)` reads the per-unit branch and bus data pandapower itself builds for
its power flow (through its own `_pd2ppc` and `makeYbus`), so the feeder is exactly the
network pandapower solves; the named feeders (IEEE 33, CIGRE MV and LV) are pandapower's.
`profiles_from_pandapower` aggregates element time series per feeder bus the way
pandapower aggregates its elements for a power flow.
"""

from __future__ import annotations

import copy
import functools
import io
import logging
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .._checks import check_positive
from .._errors import renamed
from .._io import atomic_savez, atomic_write_bytes, atomic_write_text, read_npz
from .._profiles import STEP_SECONDS, Profiles
from .radial import IEEE33_Q_HAT, IEEE33_Q_MAX, IEEE33_Q_MIN, Feeder, _make_feeder, radial_parents

IEEE33_ALT_DER_BUSES = (4, 8, 12, 16, 18, 22, 25, 32)  # pandapower indices
PARQUET_INSTALL = 'pip install "neogrid-jax[parquet]"'
logger = logging.getLogger("neogrid_jax")


# pandapower is imported where it is used: the import takes seconds, and circuits read
# from OpenDSS never need it.


def _pandapower_ppc(net):
    """The full ppc pandapower builds for a power flow, and its bus lookup."""
    from pandapower.auxiliary import _add_ppc_options
    from pandapower.pd2ppc import _pd2ppc

    net = copy.deepcopy(net)
    net["_options"] = {}
    _add_ppc_options(
        net,
        calculate_voltage_angles=True,
        trafo_model="t",
        check_connectivity=False,
        mode="pf",
        switch_rx_ratio=2,
        init_vm_pu="flat",
        init_va_degree="flat",
        enforce_q_lims=False,
        enforce_p_lims=False,
        recycle=None,
        voltage_depend_loads=False,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ppc, _ = _pd2ppc(net)
    return ppc, net._pd2ppc_lookups["bus"]


_VOLTAGE_DEPENDENT = ("const_z_p_percent", "const_i_p_percent", "const_z_q_percent",
                      "const_i_q_percent", "const_z_percent", "const_i_percent")  # fmt: skip


def _check_supported(net) -> None:
    """Refuse what the radial single-slack constant-power model cannot represent."""
    n_slack = int(net.ext_grid.in_service.sum())
    if "slack" in net.gen and len(net.gen):
        n_slack += int((net.gen.slack & net.gen.in_service).sum())
    if n_slack != 1:
        raise ValueError(f"The network must have exactly one slack (ext_grid); found {n_slack}.")
    if len(net.gen) and bool(net.gen.in_service.any()):
        raise ValueError(
            "Voltage-controlled generators (net.gen) are not supported; model DERs as sgen."
        )
    if len(net.trafo3w) and bool(net.trafo3w.in_service.any()):
        raise ValueError("Three-winding transformers (net.trafo3w) are not supported.")
    for col in _VOLTAGE_DEPENDENT:
        if (
            col in net.load
            and len(net.load)
            and bool((net.load[col][net.load.in_service] != 0).any())
        ):
            raise ValueError(
                f"Voltage-dependent loads ({col} != 0) are not supported; use constant power."
            )
    for col in ("r_ohm_per_km", "x_ohm_per_km"):
        vals = net.line[col][net.line.in_service].to_numpy(dtype=float)
        if not np.all(np.isfinite(vals)) or np.any(vals < 0):
            raise ValueError(f"Line impedances `{col}` must be finite and non-negative.")


class _PandapowerImport(NamedTuple):
    """A radial pandapower network as feeder data, before the DERs are placed."""

    fields: dict  # the Feeder's network fields (see `_make_feeder`) without the DER ones
    bus_map: dict  # pandapower bus index -> feeder bus (fused buses share one)


def _kron_reduce_leaves(ysub, parent_all, aux, bus, used) -> np.ndarray:
    """Eliminate auxiliary leaf buses (open line ends) exactly onto their neighbours: the
    diagonal of the sparse `ysub` after the elimination (the off-diagonal entries of the
    remaining buses do not change)."""
    from pandapower.pypower.idx_bus import PD, QD

    diag = np.asarray(ysub.diagonal()).copy()
    children_count = np.bincount(parent_all[parent_all >= 0], minlength=len(used))
    for i in aux:
        if children_count[i] != 0:
            raise ValueError(
                "Internal auxiliary buses with downstream buses are not supported "
                f"(ppc bus {used[i]})."
            )
        if abs(bus[used[i], PD]) + abs(bus[used[i], QD]) > 0:
            raise ValueError(f"Auxiliary ppc bus {used[i]} carries load; not supported.")
        p = parent_all[i]
        diag[p] -= ysub[p, i] * ysub[i, p] / diag[i]
    return diag


def _series_impedance(y_up, y_down):
    """Series impedance of each branch for LinDistFlow, referred through any tap.

    For a line `Y[i,p] = Y[p,i] = -y`. A transformer with tap t and phase shift theta has
    `Y[i,p] Y[p,i] = y^2 / t^2`, and the phase cancels in that product:
    `z = 1 / sqrt(Y[i,p] Y[p,i])`; `-1 / Y[i,p]` alone would be z rotated by theta.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 1.0 / np.sqrt(y_up * y_down)
    if not np.all(np.isfinite(z)):
        raise ValueError("A branch has zero admittance (infinite impedance).")
    return np.abs(z.real), np.abs(z.imag)


def _import_pandapower(net) -> _PandapowerImport:
    """Read a radial pandapower network through the ppc pandapower builds for its solve."""
    from pandapower.pypower.idx_brch import BR_STATUS, F_BUS, T_BUS
    from pandapower.pypower.idx_bus import BUS_TYPE, NONE, PD, QD, REF, VA, VM
    from pandapower.pypower.makeYbus import makeYbus

    _check_supported(net)
    ppc, lookup = _pandapower_ppc(net)
    bus, branch = ppc["bus"], ppc["branch"]
    base_mva = float(ppc["baseMVA"])
    ppc_of_pp = {int(b): int(lookup[b]) for b in net.bus.index[net.bus.in_service].to_numpy()}
    active = sorted(set(ppc_of_pp.values()))
    slack_rows = [k for k in active if int(bus[k, BUS_TYPE]) == REF]
    if len(slack_rows) != 1:
        raise ValueError(f"Expected one slack bus in the network; found {len(slack_rows)}.")
    slack = slack_rows[0]
    pp_names: dict[int, int] = {}
    for b in sorted(ppc_of_pp):
        pp_names.setdefault(ppc_of_pp[b], b)
    names = {k: pp_names.get(k, f"internal-{k}") for k in range(bus.shape[0])}
    # Live branches: in service, between buses that are in service or auxiliary.
    f = branch[:, F_BUS].real.astype(np.int64)
    t = branch[:, T_BUS].real.astype(np.int64)
    known = set(lookup.tolist())
    alive = set(active) | {k for k in range(bus.shape[0])
                           if k not in known and int(bus[k, BUS_TYPE]) != NONE}  # fmt: skip
    keep = (branch[:, BR_STATUS].real > 0) & np.isin(f, sorted(alive)) & np.isin(t, sorted(alive))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ybus = makeYbus(base_mva, bus, branch[keep])[0].tocsr()
    if not np.all(np.isfinite(ybus.data)):
        raise ValueError("Branch impedances must be finite and nonzero.")
    used = sorted(set(f[keep].tolist()) | set(t[keep].tolist()) | set(active))
    idx = {k: i for i, k in enumerate(used)}
    edges = sorted({tuple(sorted((int(a), int(b)))) for a, b in zip(f[keep], t[keep]) if a != b})
    parent_all = radial_parents(len(used), idx[slack], [(idx[a], idx[b]) for a, b in edges],
                                  [names[k] for k in used])  # fmt: skip
    aux = [i for i, k in enumerate(used) if k not in pp_names]
    ysub = ybus[used][:, used].tocsr()  # sparse: a dense copy of 10,000 buses is 1.6 GB
    diag = _kron_reduce_leaves(ysub, parent_all, aux, bus, used)
    s_idx = idx[slack]
    real_nodes = [i for i in range(len(used)) if i not in set(aux) and i != s_idx]
    pos = {i: j for j, i in enumerate(real_nodes)}
    up_of = [s_idx if parent_all[i] == s_idx else parent_all[i] for i in real_nodes]
    y_up = np.asarray(ysub[real_nodes, up_of]).ravel().astype(complex)
    y_down = np.asarray(ysub[up_of, real_nodes]).ravel().astype(complex)
    r, x = _series_impedance(y_up, y_down)
    rows = [used[i] for i in real_nodes]
    fields = dict(
        bus_names=[pp_names[k] for k in rows],
        parent=np.array([-1 if u == s_idx else pos[u] for u in up_of], dtype=np.int64),
        r=r, x=x, y_diag=diag[real_nodes].astype(complex), y_up=y_up,
        y_down=y_down, p_nom=bus[rows, PD].real.astype(np.float64),
        q_nom=bus[rows, QD].real.astype(np.float64), base_mva=base_mva,
        v0=float(bus[slack, VM].real), v0_angle=float(np.deg2rad(bus[slack, VA].real)),
        bus_kv=net.bus.vn_kv.loc[[pp_names[k] for k in rows]].to_numpy(np.float64),
    )  # fmt: skip
    bus_map = {b: pos[idx[k]] for b, k in ppc_of_pp.items() if k in idx and idx[k] in pos}
    return _PandapowerImport(fields, bus_map)


def _place_ders(imp: _PandapowerImport, der_buses) -> list[int]:
    if der_buses is None:
        p_nom, q_nom = imp.fields["p_nom"], imp.fields["q_nom"]
        return [i for i in range(p_nom.size) if p_nom[i] != 0 or q_nom[i] != 0]
    unknown = [b for b in der_buses if int(b) not in imp.bus_map]
    if unknown:
        raise ValueError(
            f"`der_buses` {unknown} are not non-slack, in-service buses of the network."
        )
    return [imp.bus_map[int(b)] for b in der_buses]


def _default_name(net) -> str:
    name = getattr(net, "name", None)
    return name if isinstance(name, str) and name else "pandapower"


# The feeder fields that describe the network itself (not its loads or DERs), which a
# network the feeder was built from reproduces.
NETWORK_FIELDS = ("parent", "r", "x", "y_diag", "y_up", "y_down", "base_mva", "v0", "v0_angle")


def pandapower_bus_map(net, feeder: Feeder, *, check_network: bool = False) -> dict[int, int]:
    """pandapower bus index -> feeder bus index, for every bus the feeder holds.

    Buses fused by closed bus-bus switches map to one feeder bus; the slack bus and
    out-of-service buses are absent.

    **Arguments:**

    - `net`, `feeder`: the network and the feeder built from it.
    - `check_network`: also require the network's branches, shunts, transformers, base
        and slack voltage to be the feeder's (to 1e-9, relative), not only its buses.

    **Raises:**

    `ValueError` if `feeder` was not built from `net`, naming the first field that differs.
    """
    imp = _import_pandapower(net)
    if tuple(imp.fields["bus_names"]) != tuple(feeder.bus_names):
        raise ValueError(f"`feeder` {feeder.name!r} was not built from this network: its "
                         "buses differ.")  # fmt: skip
    for field in NETWORK_FIELDS if check_network else ():
        ours, theirs = np.asarray(getattr(feeder, field)), np.asarray(imp.fields[field])
        scale = max(float(np.max(np.abs(theirs), initial=0.0)), 1e-300)
        if ours.shape != theirs.shape or np.max(np.abs(ours - theirs), initial=0.0) > 1e-9 * scale:
            raise ValueError(f"`feeder` {feeder.name!r} was not built from this network: its "
                             f"`{field}` differs (lines, transformers, shunts or the slack "
                             "changed since).")  # fmt: skip
    return imp.bus_map


def from_pandapower(
    net,
    *,
    der_buses: Sequence[int] | None = None,
    q_min: float | Sequence[float] = IEEE33_Q_MIN,
    q_max: float | Sequence[float] = IEEE33_Q_MAX,
    q_hat: float | Sequence[float] = IEEE33_Q_HAT,
    name: str | None = None,
) -> Feeder:
    """Build a feeder from a radial pandapower network.

    Reads the per-unit branch and bus data pandapower itself builds for its power flow
    (lines with charging, two-winding transformers with taps and magnetising branches,
    shunts, bus-bus switches); out-of-service elements and open switches are left out.
    Nominal net loads are pandapower's aggregated bus demand (loads minus static
    generators plus storage, with their scaling).

    **Arguments:**

    - `net`: a pandapower network with exactly one slack (`ext_grid`) and a radial
        topology.
    - `der_buses`: pandapower bus indices hosting DERs (default: every bus with a
        nonzero nominal load).
    - `q_min`, `q_max`, `q_hat`: var limits per DER, MVAr (scalars broadcast).
    - `name`: a label (default: `net.name` or "pandapower").

    **Returns:**

    A [`neogrid_jax.Feeder`][].

    **Raises:**

    `ValueError` for a meshed network, more than one slack, voltage-controlled generators,
    a bus not connected to the slack, unknown DER buses, inverted var limits, non-finite or
    negative impedances.
    """
    return _feeder(_import_pandapower(net), name or _default_name(net), der_buses=der_buses,
                   q_min=q_min, q_max=q_max, q_hat=q_hat)  # fmt: skip


def _feeder(imp: _PandapowerImport, name: str, *, der_buses, q_min, q_max, q_hat) -> Feeder:
    return _make_feeder(name=name, **imp.fields, der_buses=_place_ders(imp, der_buses),
                        q_min=q_min, q_max=q_max, q_hat=q_hat)  # fmt: skip


# The packaged networks' pandapower constructors. Building one imports pandapower (about
# 3.5 s) and parses its case file, so their feeder data ships with the package
# (`networks/<name>.npz`, written by `write_packaged_networks` from these constructors; the
# tests check it against them to the bit) and is read once per process (`_packaged`).
_PACKAGED = {"ieee33": lambda pn: pn.case33bw(),
             "cigre-mv": lambda pn: pn.create_cigre_network_mv(with_der=False),
             "cigre-lv": lambda pn: pn.create_cigre_network_lv()}  # fmt: skip
PACKAGED_NETWORKS = Path(__file__).resolve().parents[1] / "networks"


def pandapower_packaged(name: str) -> _PandapowerImport:
    """The packaged network `name` imported from pandapower's own constructor now."""
    import pandapower.networks as pn

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net = _PACKAGED[name](pn)
    return _import_pandapower(net)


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
        paths.append(atomic_savez(Path(folder) / f"{name}.npz", meta, **arrays,
                                  bus_map_keys=keys, bus_map_values=values))  # fmt: skip
    return paths


@functools.cache
def _packaged(name: str) -> _PandapowerImport:
    """The packaged network `name` as feeder data, read once per process from the file
    that ships with the package; every caller shares it, so its arrays are read-only."""
    meta, arrays = read_npz(PACKAGED_NETWORKS / f"{name}.npz", f"packaged network {name!r}")
    keys, values = arrays.pop("bus_map_keys"), arrays.pop("bus_map_values")
    for value in arrays.values():
        value.setflags(write=False)
    fields = dict(meta["fields"], **arrays)
    fields["bus_names"] = tuple(fields["bus_names"])
    return _PandapowerImport(fields, dict(zip(keys.tolist(), values.tolist())))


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
    return _feeder(_packaged("ieee33"), "ieee33", der_buses=der_buses, q_min=q_min,
                   q_max=q_max, q_hat=q_hat)  # fmt: skip


# Var capacity per MVA of DER-bus load: IEEE 33's 0.6 MVAr per DER over its mean bus
# apparent load, 0.142142 MVA (so `load_scaled_limits` gives IEEE 33 its paper limits on
# average).
IEEE33_MEAN_BUS_MVA = 0.14214206199367133
VAR_PER_LOAD_MVA = IEEE33_Q_HAT / IEEE33_MEAN_BUS_MVA
CIGRE_MV_DER_BUSES = (3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14)
CIGRE_LV_DER_BUSES = (12, 16, 17, 18, 19, 22, 35, 36, 37, 40, 41, 42, 43)


def der_load_scale(feeder: Feeder) -> np.ndarray:
    """Per bus: the DER bus's nominal apparent load over IEEE 33's mean (0 off the DERs).

    **Returns:**

    A numpy array of shape `(N,)`; `|p_nom + j q_nom| / 0.142142 MVA` at DER buses.
    """
    if not isinstance(feeder, Feeder):
        raise ValueError(f"`feeder` must be a Feeder, got {type(feeder).__name__}.")
    s = np.abs(np.asarray(feeder.p_nom) + 1j * np.asarray(feeder.q_nom)) / IEEE33_MEAN_BUS_MVA
    out = np.zeros(feeder.n_bus)
    der = np.asarray(feeder.der_buses)
    out[der] = s[der]
    return out


def load_scaled_limits(
    net,
    der_buses: Sequence[int],
    *,
    var_per_load: float = VAR_PER_LOAD_MVA,
    name: str,
    var_ratio: float | None = None,
) -> Feeder:
    """A feeder from pandapower with DER var limits proportional to each DER bus's load.

    Per DER at a bus of nominal apparent load `|S|` (MVA): `q_hat = q_max = var_per_load
    |S|` and `q_min = -q_hat / 6`, the IEEE 33 defaults' shape (-0.1 / +0.6 MVAr) and, with
    the default `var_per_load = 0.6 / 0.142142 = 4.22` MVAr per MVA, their size on average.

    **Arguments:**

    - `net`: a radial pandapower network (see [`neogrid_jax.from_pandapower`][]).
    - `der_buses`: pandapower bus indices of the DERs; each must carry a nonzero load.
    - `var_per_load`: MVAr of var capacity per MVA of the bus's nominal load.
    - `name`: the feeder's label.
    - `var_ratio`: the deprecated old name of `var_per_load` (`var_ratio` is a rating's
        var share, 0.44, everywhere else).

    **Returns:**

    A [`neogrid_jax.Feeder`][].
    """
    var_per_load = renamed(var_per_load, var_ratio, "load_scaled_limits(var_ratio=...)",
                           "load_scaled_limits(var_per_load=...)", VAR_PER_LOAD_MVA)  # fmt: skip
    return _load_scaled(_import_pandapower(net), der_buses, var_per_load, name)


def _load_scaled(imp: _PandapowerImport, der_buses, var_per_load: float, name: str) -> Feeder:
    check_positive(var_per_load, "var_per_load")
    der = np.asarray(_place_ders(imp, der_buses), dtype=np.int64)
    s = np.abs(imp.fields["p_nom"] + 1j * imp.fields["q_nom"])[der]
    if np.any(s == 0):
        bad = [imp.fields["bus_names"][i] for i in der[s == 0]]
        raise ValueError(f"`der_buses` {bad} carry no load; their var limits would be zero.")
    q_hat = var_per_load * s
    return _make_feeder(name=name, **imp.fields, der_buses=der, q_min=-q_hat / 6, q_max=q_hat,
                        q_hat=q_hat)  # fmt: skip


def cigre_mv(*, var_per_load: float = VAR_PER_LOAD_MVA, var_ratio: float | None = None) -> Feeder:
    """The CIGRE MV benchmark feeder (pandapower `create_cigre_network_mv`, no DER).

    14 buses behind two 110/20 kV transformers, switches S1-S3 open as shipped (radial).
    DERs at the 11 customer load buses 3-11, 13, 14 (pandapower indices); buses 1 and
    12, whose 20 MW loads stand for the rest of the substation, carry none. Var limits
    scale with each DER bus's load ([`neogrid_jax.load_scaled_limits`][]): `var_per_load`
    MVAr per MVA of it (`var_ratio` is its deprecated old name).
    """
    var_per_load = renamed(var_per_load, var_ratio, "cigre_mv(var_ratio=...)",
                           "cigre_mv(var_per_load=...)", VAR_PER_LOAD_MVA)  # fmt: skip
    return _load_scaled(_packaged("cigre-mv"), CIGRE_MV_DER_BUSES, var_per_load, "cigre-mv")


def cigre_lv(*, var_per_load: float = VAR_PER_LOAD_MVA, var_ratio: float | None = None) -> Feeder:
    """The CIGRE LV benchmark network (pandapower `create_cigre_network_lv`).

    40 buses: residential, industrial and commercial 0.4 kV feeders behind three
    20/0.4 kV transformers. DERs at the 13 customer buses (pandapower indices 12, 16-19,
    22, 35-37, 40-43); the transformer busbars R1 and C1, whose loads aggregate other
    customers, carry none. Var limits scale with each DER bus's load
    ([`neogrid_jax.load_scaled_limits`][]): `var_per_load` MVAr per MVA of it (`var_ratio`
    is its deprecated old name).
    """
    var_per_load = renamed(var_per_load, var_ratio, "cigre_lv(var_ratio=...)",
                           "cigre_lv(var_per_load=...)", VAR_PER_LOAD_MVA)  # fmt: skip
    return _load_scaled(_packaged("cigre-lv"), CIGRE_LV_DER_BUSES, var_per_load, "cigre-lv")


# Elements whose power pandapower adds to a bus's demand, with the sign of consumption.
ELEMENTS = {"load": 1.0, "sgen": -1.0, "storage": 1.0}
COLUMNS = ("p_mw", "q_mvar")
UNSUPPORTED = ("gen", "motor", "ward", "xward", "asymmetric_load", "asymmetric_sgen")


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


# ---- profile tables: one column per element and quantity, and a time column ----------------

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
        frame = (pd.read_csv(path, float_precision="round_trip") if fmt == "csv"
                 else pd.read_parquet(path))  # fmt: skip
    except ImportError as e:
        raise ImportError(f"Parquet profile tables need pyarrow: {PARQUET_INSTALL}") from e
    except Exception as e:  # pandas' parser errors
        raise ValueError(f"`path`: cannot read the profile table {str(path)!r}: {e}") from e
    if TIME_COLUMN not in frame.columns:
        raise ValueError(f"`path`: the profile table has no {TIME_COLUMN!r} column; its columns "
                         f"are {list(frame.columns)[:5]}.")  # fmt: skip
    try:
        times = pd.to_datetime(frame[TIME_COLUMN], format="ISO8601").to_numpy("datetime64[s]")
    except (ValueError, TypeError) as e:
        raise ValueError(f"`path`: the {TIME_COLUMN!r} column must hold ISO 8601 time stamps "
                         f"(e.g. 2016-01-01T00:15): {e}") from e  # fmt: skip
    if len(times) < 2:
        raise ValueError("`path`: the profile table needs at least two time steps.")
    step = np.diff(times).astype(np.int64)
    if np.any(step == 0):
        row = int(np.argmax(step == 0)) + 1
        raise ValueError(f"`path`: duplicate time stamp {times[row]} (rows {row - 1} and {row}).")
    if np.any(step <= 0) or np.any(step != step[0]):
        row = int(np.argmax((step <= 0) | (step != step[0]))) + 1
        raise ValueError(f"`path`: the time axis must advance by one even step ({int(step[0])} s); "
                         f"a gap or jump at row {row} ({times[row - 1]} -> {times[row]}).")  # fmt: skip
    groups: dict[tuple[str, str], dict[int, Any]] = {}
    for col in frame.columns:
        if col == TIME_COLUMN:
            continue
        parts = str(col).split(".")
        if len(parts) != 3 or not parts[2].lstrip("-").isdigit():
            raise ValueError(f"`path`: column {col!r} is not named <element>.<quantity>.<index> "
                             "(for example load.p_mw.3).")  # fmt: skip
        values = pd.to_numeric(frame[col], errors="coerce").to_numpy(float)
        group = groups.setdefault((parts[0], parts[1]), {})
        if int(parts[2]) in group:
            raise ValueError(f"`path`: two columns for {parts[0]} {int(parts[2])}'s "
                             f"{parts[1]} (one of them {col!r}): each element and quantity "
                             "needs one column.")  # fmt: skip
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


def save_profile_table(element_profiles: Mapping, path: str | os.PathLike, *,
                       start: str = "2016-01-01T00:00",
                       step_seconds: int = STEP_SECONDS) -> Path:  # fmt: skip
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
    if isinstance(step_seconds, bool) or not isinstance(step_seconds, int | np.integer) or (
            step_seconds <= 0):  # fmt: skip
        raise ValueError(f"`step_seconds` must be a positive whole number of seconds, got "
                         f"{step_seconds!r}.")  # fmt: skip
    try:
        first = np.datetime64(str(start), "s")
    except ValueError:
        raise ValueError(f"`start` must be an ISO 8601 time stamp (e.g. 2016-01-01T00:00), "
                         f"got {start!r}.") from None  # fmt: skip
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
                raise ValueError(f"`element_profiles[{key!r}]`: column {c!r} is not an element "
                                 "index.") from None  # fmt: skip
            name = f"{kind}.{quantity}.{index}"
            if name in cols or str(c) != str(index):
                raise ValueError(f"`element_profiles[{key!r}]`: column {c!r} names element "
                                 f"{index} {'twice' if name in cols else 'as not a plain index'}"
                                 ".")  # fmt: skip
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


def idle_sgens(net) -> list[int]:
    """The in-service static generators that are no DER site: rated zero (`sn_mva = 0`)
    and producing nothing (`p_mw = q_mvar = 0`), as a placeholder in a data set is."""
    sgen = net.sgen[net.sgen.in_service.astype(bool)]
    if len(sgen) == 0:
        return []
    sn, p, q = (sgen[c].to_numpy(float) for c in ("sn_mva", "p_mw", "q_mvar"))
    return [int(g) for g in sgen.index[(sn == 0) & (p == 0) & (q == 0)]]


def sgen_feeder(net, *, name: str, var_ratio: float = 0.44,
                der_buses: Sequence[int] | None = None,
                q_hat: float | Sequence[float] | None = None) -> Feeder:  # fmt: skip
    """A feeder with one inverter at every bus with in-service static generators (buses
    fused by closed bus-bus switches share one), `q_hat = var_ratio x` their `sn_mva`, VVO
    limits `[-q_hat, +q_hat]`: SimBench's and a user network's DERs.

    A generator rated zero that produces nothing (`idle_sgens`: a placeholder) is no
    DER site: it is left out, with one logged line naming it.

    **Arguments:**

    - `net`: the radial pandapower network.
    - `name`: the feeder's label.
    - `var_ratio`: var capability per MVA of generation (0.44 for IEEE 1547 Category B).
    - `der_buses`: the DER sites (pandapower bus indices), where the data's generators
        are poor (default: every bus with rated in-service generators).
    - `q_hat`: each DER's var capability (MVAr; a scalar broadcasts; default `var_ratio x`
        its generators' `sn_mva`, which must then be positive).

    **Raises:**

    `ValueError` for a network without rated in-service static generators (and no
    `der_buses`), a generator at the slack bus or outside the feeder, one that produces
    with a rating that is zero, negative or not finite (named), a DER site without a
    rating and no `q_hat`, or what [`neogrid_jax.from_pandapower`][] refuses.
    """
    return _sgen_feeder(net, name, var_ratio, der_buses=der_buses, q_hat=q_hat)[0]


def _sgen_feeder(net, name: str, var_ratio: float, *, der_buses=None,
                 q_hat=None) -> tuple[Feeder, dict]:  # fmt: skip
    """`sgen_feeder` and the network's bus map (pandapower bus -> feeder bus)."""
    var_ratio = check_positive(var_ratio, "var_ratio")
    idle = idle_sgens(net)
    if idle:
        logger.warning("%s: static generators %s rated zero and producing nothing are no DER "
                    "sites; left out.", name, idle)  # fmt: skip
    sgen = net.sgen[net.sgen.in_service.astype(bool) & ~net.sgen.index.isin(idle)]
    if len(sgen) == 0 and der_buses is None:
        raise ValueError(f"{name!r} has no rated in-service static generators (DERs); give "
                         "`der_buses` and `q_hat`.")  # fmt: skip
    imp = _import_pandapower(net)
    at = sgen.bus.map(lambda b: imp.bus_map.get(int(b), -1))
    if bool((at < 0).any()):
        bad = sgen.index[(at < 0).to_numpy()].tolist()
        raise ValueError(f"static generators {bad[:5]} sit at the slack bus or outside the "
                         "feeder")  # fmt: skip
    sn = sgen.sn_mva.to_numpy(float)
    bad = ~(np.isfinite(sn) & (sn > 0))
    if bad.any():
        idx = sgen.index[bad].tolist()
        raise ValueError(f"every static generator needs a positive, finite sn_mva (its "
                         f"rating): sgen {idx[:5]}{' ...' if len(idx) > 5 else ''} has "
                         f"{sn[bad][:5].tolist()}")  # fmt: skip
    capacity = sgen.sn_mva.groupby(at).sum()
    if der_buses is None:
        der = [int(i) for i in capacity.index]
    else:
        der = _place_ders(imp, der_buses)
        if len(set(der)) != len(der):
            raise ValueError(f"`der_buses` {list(der_buses)} name one feeder bus twice (buses "
                             "fused by a closed bus-bus switch are one).")  # fmt: skip
    if q_hat is None:
        rated = capacity.reindex(der, fill_value=0.0).to_numpy(float)
        if np.any(rated <= 0):
            bad = [imp.fields["bus_names"][i] for i, r in zip(der, rated) if r <= 0]
            raise ValueError(f"`der_buses` {bad[:5]} have no rated static generator: give "
                             "`q_hat`, their var capability.")  # fmt: skip
        q_hat = var_ratio * rated
    else:
        try:
            q_hat = np.broadcast_to(np.asarray(q_hat, float), (len(der),)).copy()
        except (ValueError, TypeError):
            raise ValueError(f"`q_hat` must be one value or one per DER site ({len(der)}), "
                             f"got {q_hat!r}.") from None  # fmt: skip
        if not np.all(np.isfinite(q_hat) & (q_hat > 0)):
            raise ValueError(f"`q_hat` must be positive and finite (MVAr), got {q_hat.tolist()}.")
    feeder = _make_feeder(name=name, **imp.fields, der_buses=der, q_min=-q_hat, q_max=q_hat,
                          q_hat=q_hat, der_devices=_sgen_devices(sgen, at, der))  # fmt: skip
    return feeder, imp.bus_map


def _sgen_devices(sgen, at, der) -> tuple:
    """Per DER site, its static generators as `("sgen.<index>", name, kVA)`."""
    names = sgen.name if "name" in sgen else pd.Series("", index=sgen.index)
    sites: dict[int, list] = {int(i): [] for i in der}
    for g, site, nm, sn in zip(sgen.index, at, names, sgen.sn_mva.to_numpy(float)):
        if int(site) in sites:
            label = "" if nm is None or (isinstance(nm, float) and np.isnan(nm)) else str(nm)
            sites[int(site)].append((f"sgen.{int(g)}", label, 1e3 * float(sn)))
    return tuple(tuple(sites[int(i)]) for i in der)


def read_pandapower(path: str | os.PathLike):
    """A pandapower network saved by `pandapower.to_json`; `ValueError` naming the file if it
    is missing or not such a network."""
    if not os.path.isfile(path):
        raise ValueError(f"`path`: no pandapower network file at {str(path)!r}.")
    import pandapower as pp

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            net = pp.from_json(os.fspath(path))
    except Exception as e:  # pandapower raises many kinds on a bad file
        raise ValueError(f"`path`: {str(path)!r} is not a pandapower network saved by "
                         f"pandapower.to_json: {e}") from e  # fmt: skip
    if not hasattr(net, "bus") or len(net.bus) == 0:
        raise ValueError(f"`path`: the pandapower network in {str(path)!r} has no buses.")
    return net
