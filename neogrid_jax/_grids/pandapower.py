"""Radial feeders and time series from pandapower networks.

`from_pandapower(net)` reads the per-unit branch and bus data pandapower itself builds for
its power flow (through its own `_pd2ppc` and `makeYbus`), so the feeder is exactly the
network pandapower solves; the named feeders (IEEE 33, CIGRE MV and LV) are pandapower's.
`profiles_from_pandapower` aggregates element time series per feeder bus the way
pandapower aggregates its elements for a power flow.
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .radial import IEEE33_Q_HAT, IEEE33_Q_MAX, IEEE33_Q_MIN, Feeder, _make_feeder, radial_parents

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


_VOLTAGE_DEPENDENT = (
    "const_z_p_percent",
    "const_i_p_percent",
    "const_z_q_percent",
    "const_i_q_percent",
    "const_z_percent",
    "const_i_percent",
)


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


class PandapowerImport(NamedTuple):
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


def import_pandapower(net) -> PandapowerImport:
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
    alive = set(active) | {
        k for k in range(bus.shape[0]) if k not in known and int(bus[k, BUS_TYPE]) != NONE
    }
    keep = (branch[:, BR_STATUS].real > 0) & np.isin(f, sorted(alive)) & np.isin(t, sorted(alive))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ybus = makeYbus(base_mva, bus, branch[keep])[0].tocsr()
    if not np.all(np.isfinite(ybus.data)):
        raise ValueError("Branch impedances must be finite and nonzero.")
    used = sorted(set(f[keep].tolist()) | set(t[keep].tolist()) | set(active))
    idx = {k: i for i, k in enumerate(used)}
    edges = sorted({tuple(sorted((int(a), int(b)))) for a, b in zip(f[keep], t[keep]) if a != b})
    parent_all = radial_parents(
        len(used), idx[slack], [(idx[a], idx[b]) for a, b in edges], [names[k] for k in used]
    )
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
        r=r,
        x=x,
        y_diag=diag[real_nodes].astype(complex),
        y_up=y_up,
        y_down=y_down,
        p_nom=bus[rows, PD].real.astype(np.float64),
        q_nom=bus[rows, QD].real.astype(np.float64),
        base_mva=base_mva,
        v0=float(bus[slack, VM].real),
        v0_angle=float(np.deg2rad(bus[slack, VA].real)),
        bus_kv=net.bus.vn_kv.loc[[pp_names[k] for k in rows]].to_numpy(np.float64),
        bus_labels=np.array(
            [
                element_label(net.bus.name.get(pp_names[k])) if "name" in net.bus else ""
                for k in rows
            ],
            dtype=str,
        ),
    )
    bus_map = {b: pos[idx[k]] for b, k in ppc_of_pp.items() if k in idx and idx[k] in pos}
    return PandapowerImport(fields, bus_map)


def element_label(name) -> str:
    """A pandapower element's `name` as text (`""` where it has none)."""
    return "" if name is None or (isinstance(name, float) and np.isnan(name)) else str(name)


def place_ders(imp: PandapowerImport, der_buses) -> list[int]:
    if der_buses is None:
        p_nom, q_nom = imp.fields["p_nom"], imp.fields["q_nom"]
        return [i for i in range(p_nom.size) if p_nom[i] != 0 or q_nom[i] != 0]
    unknown = [b for b in der_buses if int(b) not in imp.bus_map]
    if unknown:
        raise ValueError(
            f"`der_buses` {unknown} are not non-slack, in-service buses of the network."
        )
    return [imp.bus_map[int(b)] for b in der_buses]


def network_name(net) -> str:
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
    imp = import_pandapower(net)
    if tuple(imp.fields["bus_names"]) != tuple(feeder.bus_names):
        raise ValueError(
            f"`feeder` {feeder.name!r} was not built from this network: its buses differ."
        )
    for field in NETWORK_FIELDS if check_network else ():
        ours, theirs = np.asarray(getattr(feeder, field)), np.asarray(imp.fields[field])
        scale = max(float(np.max(np.abs(theirs), initial=0.0)), 1e-300)
        if ours.shape != theirs.shape or np.max(np.abs(ours - theirs), initial=0.0) > 1e-9 * scale:
            raise ValueError(
                f"`feeder` {feeder.name!r} was not built from this network: its "
                f"`{field}` differs (lines, transformers, shunts or the slack "
                "changed since)."
            )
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
    return imported_feeder(
        import_pandapower(net),
        name or network_name(net),
        der_buses=der_buses,
        q_min=q_min,
        q_max=q_max,
        q_hat=q_hat,
    )


def imported_feeder(imp: PandapowerImport, name: str, *, der_buses, q_min, q_max, q_hat) -> Feeder:
    return _make_feeder(
        name=name,
        **imp.fields,
        der_buses=place_ders(imp, der_buses),
        q_min=q_min,
        q_max=q_max,
        q_hat=q_hat,
    )


# ---- profile tables: one column per element and quantity, and a time column ----------------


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
        raise ValueError(
            f"`path`: {str(path)!r} is not a pandapower network saved by pandapower.to_json: {e}"
        ) from e
    if not hasattr(net, "bus") or len(net.bus) == 0:
        raise ValueError(f"`path`: the pandapower network in {str(path)!r} has no buses.")
    return net
