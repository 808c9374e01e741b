"""From study to field: per-inverter IEEE 1547 settings out, in the forms the field uses.

A trained [`neogrid_jax.VoltVarRule`][] leaves the library as a settings table (CSV and
JSON, one row per inverter), as an OpenDSS script of `XYCurve`s and `InvControl`s to
`redirect` after the user's circuit, or as pandapower `DERController`s added to the
user's own network. [`opendss_loop`][] and [`neogrid_jax.to_pandapower`][] then let those
tools' own control loops show what the settings do.
"""

from __future__ import annotations

import csv
import functools
import importlib.metadata
import io
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_positive
from ._errors import OutputError
from ._grids.base import AbstractFeeder
from ._grids.der_limits import idle_sgens
from ._grids.multiphase import MultiphaseFeeder
from ._grids.opendss import CIRCUITS, circuit_path
from ._grids.opendss_year import check_pmpp, read_pv_elements
from ._grids.pandapower import pandapower_bus_map
from ._grids.pandapower_control import add_der_controller
from ._grids.radial import Feeder
from ._io import atomic_write_text
from ._rules import VoltVarRule, check_rule, stability_row_sums
from ._vvc import _check_rule_feeder

SETTINGS_FORMAT = "neogrid-jax inverter settings"
# OpenDSS InvControl settings under which its loop settles on the library's equilibrium.
DSS_CURVE_ENDS = (0.5, 1.5)  # flat ends: an XYCurve extrapolates linearly past its points
DSS_DELTA_Q = 0.5
DSS_VAR_TOL = 1e-9
DSS_VOLT_TOL = 1e-10
DSS_MAX_CONTROL_ITER = 1000
SETTINGS_VERSION = 2
# Every column's unit ("1": a plain number); `distance_*` takes its feeder kind's unit.
CURVE = tuple(
    f"{q}{k}_{u}"
    for q, u in (("V", "pu"), ("Q", "kvar"), ("Q", "pct_kVA"), ("Q", "pct_q_hat"))
    for k in range(1, 5)
)
UNITS = {
    "device": "",
    "device_name": "",
    "device_share": "1",
    "controlled_element": "",
    "der_index": "",
    "site": "",
    "bus": "",
    "bus_name": "",
    "phases": "",
    "nominal_kV": "kV",
    "rating_kVA": "kVA",
    "distance_km": "km",
    "distance_pu_z": "p.u. impedance",
    "q_hat_kvar": "kvar",
    **{
        c: {"pu": "p.u.", "kvar": "kvar", "kVA": "% of rating_kVA", "hat": "% of q_hat_kvar"}[
            c.rsplit("_", 1)[1]
        ]
        for c in CURVE
    },
    "v_ref_pu": "p.u.",
    "delta_pu": "p.u.",
    "sigma_pu": "p.u.",
    "q_bar_kvar": "kvar",
    "stability_margin": "1",
}
# Columns that a site's devices share (the rest scale with each device's share).
_SITE_COLUMNS = ("v_ref_pu", "delta_pu", "sigma_pu")


@functools.singledispatch
def inverter_sites(feeder: AbstractFeeder, pmpp_kw=None) -> dict[str, list]:
    """Each DER site's `site` name, `bus` (and its `bus_name`: pandapower's `net.bus.name`), `phases`, `distance` from the source,
    `nominal_kV` (`None` where the network does not say) and `devices`, per feeder kind.

    The distance is in km on a multiphase feeder, as the path's series impedance in p.u.
    on a radial one (the sum of `|r + jx|` over every branch from the slack to the bus,
    the slack's own branch included). `devices` lists, per site, the field devices behind
    it as `(device, name, kva, controlled)`: `kva` is `None` where no rating is known, and
    `controlled` the element an exported OpenDSS script's InvControl drives (`""`
    elsewhere)."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@functools.singledispatch
def distance_unit(feeder: AbstractFeeder) -> str:
    """The unit of the settings table's `distance` column for this kind of feeder."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@distance_unit.register
def _(feeder: Feeder) -> str:
    return "p.u. impedance"


@distance_unit.register
def _(feeder: MultiphaseFeeder) -> str:
    return "km"


def settings_columns(feeder: AbstractFeeder) -> tuple[str, ...]:
    """The settings table's columns for this feeder (only `distance_*` depends on its kind:
    `distance_km` on a multiphase feeder, `distance_pu_z` on a radial one)."""
    dist = "distance_km" if distance_unit(feeder) == "km" else "distance_pu_z"
    return (
        "device",
        "device_name",
        "device_share",
        "controlled_element",
        "der_index",
        "site",
        "bus",
        "bus_name",
        "phases",
        "nominal_kV",
        "rating_kVA",
        dist,
        "q_hat_kvar",
        *CURVE,
        "v_ref_pu",
        "delta_pu",
        "sigma_pu",
        "q_bar_kvar",
        "stability_margin",
    )


@inverter_sites.register
def _(feeder: Feeder, pmpp_kw=None) -> dict[str, list]:
    parent = np.asarray(feeder.parent)
    z = np.abs(np.asarray(feeder.r) + 1j * np.asarray(feeder.x))
    dist = np.zeros(feeder.n_bus)
    for i in feeder.order:  # breadth first: a parent comes before its children
        # the whole path from the source: a bus fed by the slack is its branch's length
        dist[i] = (dist[parent[i]] if parent[i] >= 0 else 0.0) + z[i]
    at = [int(i) for i in np.asarray(feeder.der_buses)]
    buses = [feeder.bus_names[i] for i in at]
    devices = [[(d, n, kva, "") for d, n, kva in site] for site in feeder.der_devices] or [
        [(f"der_{b}", "", None, "")] for b in buses
    ]
    kv = [feeder.bus_kv[i] for i in at] if feeder.bus_kv else [None] * len(at)
    labels = [feeder.bus_labels[i] for i in at] if feeder.bus_labels else [""] * len(at)
    return {
        "site": [f"der_{b}" for b in buses],
        "bus": buses,
        "bus_name": labels,
        "phases": ["abc"] * len(buses),
        "distance": [float(dist[i]) for i in at],
        "nominal_kV": kv,
        "devices": devices,
    }


@inverter_sites.register
def _(feeder: MultiphaseFeeder, pmpp_kw=None) -> dict[str, list]:
    letters = {"1": "a", "2": "b", "3": "c"}
    names = list(feeder.der_names)
    dist = np.asarray(feeder.distance)[np.asarray(feeder.der_nodes)]
    kv = np.asarray(feeder.port_base)[np.asarray(feeder.der_port)] / 1e3
    controlled = [f"pvsystem.{n}" for n in _pv_names(feeder, True)]
    if feeder.der_devices:
        devices = [
            [(d, n, kva, c) for d, n, kva in site]
            for site, c in zip(feeder.der_devices, controlled)
        ]
    else:  # sites on load nodes: the PVSystem the exported script adds, rated `pmpp_kw`
        pmpp = check_pmpp(feeder, pmpp_kw)
        devices = [[(c, c.split(".", 1)[1], float(p), c)] for c, p in zip(controlled, pmpp)]
    return {
        "site": names,
        "bus": [n.split(".")[0] for n in names],
        "bus_name": [n.split(".")[0] for n in names],
        "phases": ["".join(letters.get(x, x) for x in n.split(".")[1:]) for n in names],
        "distance": [float(d) for d in dist],
        "nominal_kV": [float(x) for x in kv],
        "devices": devices,
    }


def settings_table(rule: VoltVarRule, feeder: AbstractFeeder, *, pmpp_kw=None) -> dict[str, list]:
    """The IEEE 1547-2018 volt-var settings of a rule, one row per field device.

    **Arguments:**

    - `rule`: the [`neogrid_jax.VoltVarRule`][].
    - `feeder`: the feeder it was trained for.
    - `pmpp_kw`: on a multiphase feeder whose sites are load nodes, the rating of the
        PVSystem an exported script adds at each site (default `q_hat / 0.44`).

    **Returns:**

    A dict of equal-length lists keyed by [`settings_columns`][]`(feeder)`, one row per
    field device, named as its network names it: a pandapower `sgen.<index>` and its
    `name`, split per sgen where several share a bus (each row carries its
    `device_share` of the site's rating and of every kvar); an OpenDSS element, or the
    PVSystem the exported script adds (`controlled_element`: what its InvControl
    drives). A site with no known device is one row named after its bus (`der_<bus>`).
    Then: `der_index` and `site` (the library's DER), bus, phases, `nominal_kV` (the
    voltage every p.u. value refers to: a pandapower bus's line-to-line `vn_kv`, an
    OpenDSS port's base, line to neutral or line to line), `rating_kVA`, the distance
    from the source, `q_hat_kvar`, the curve points V1..V4 (p.u.) and Q1..Q4 (kvar,
    injection positive; in % of `rating_kVA` as IEEE 1547 states them, and of
    `q_hat_kvar`), the paper's `v_ref_pu`, `delta_pu`, `sigma_pu` and `q_bar_kvar`, and
    the stability margin `1 - alpha_i sum_j |X_ij|` (positive for a contractive
    linear-model loop; the projection keeps it at least `eps`). Unknown values are
    `None` (blank in the CSV, `null` in the JSON).
    """
    _check_rule_feeder(rule, feeder)
    r = jax.tree.map(np.asarray, rule)
    v_pts, q_pts = (np.asarray(a) for a in rule.curve())
    q_hat = np.asarray(feeder.q_hat) * 1e3
    margin = 1.0 - np.asarray(rule.alpha * stability_row_sums(feeder))
    pct_hat = np.divide(
        1e3 * q_pts * 100.0, q_hat[:, None], out=np.zeros_like(q_pts), where=q_hat[:, None] > 0
    )
    sites = inverter_sites(feeder, pmpp_kw)
    columns = settings_columns(feeder)
    dist = next(c for c in columns if c.startswith("distance_"))
    cols: dict[str, list] = {k: [] for k in columns}
    for i, devices in enumerate(sites["devices"]):
        known = [kva for _, _, kva, _ in devices if kva is not None]
        total = sum(known) if len(known) == len(devices) and sum(known) > 0 else None
        for device, name, kva, controlled in devices:
            share = 1.0 if len(devices) == 1 else (kva / total if total else 1.0 / len(devices))
            q_kvar = share * 1e3 * q_pts[i]
            row = {
                "device": device,
                "device_name": name,
                "device_share": share,
                "controlled_element": controlled,
                "der_index": i,
                "site": sites["site"][i],
                "bus": sites["bus"][i],
                "bus_name": sites["bus_name"][i],
                "phases": sites["phases"][i],
                "nominal_kV": sites["nominal_kV"][i],
                "rating_kVA": kva,
                dist: sites["distance"][i],
                "q_hat_kvar": share * float(q_hat[i]),
                "v_ref_pu": float(r.v_ref[i]),
                "delta_pu": float(r.delta[i]),
                "sigma_pu": float(r.sigma[i]),
                "q_bar_kvar": share * 1e3 * float(r.q_bar[i]),
                "stability_margin": float(margin[i]),
            }
            for k in range(4):
                row[f"V{k + 1}_pu"] = float(v_pts[i, k])
                row[f"Q{k + 1}_kvar"] = float(q_kvar[k])
                row[f"Q{k + 1}_pct_kVA"] = None if not kva else float(100.0 * q_kvar[k] / kva)
                row[f"Q{k + 1}_pct_q_hat"] = float(pct_hat[i, k])
            for k in columns:
                cols[k].append(row[k])
    return cols


def settings_header(feeder: AbstractFeeder, label: str) -> dict:
    """The provenance and units every settings file carries: format, version, library,
    feeder, fingerprint, rule label, standard, conventions, each column's unit."""
    try:
        library = f"neogrid-jax {importlib.metadata.version('neogrid-jax')}"
    except (
        importlib.metadata.PackageNotFoundError
    ):  # pragma: no cover - a source tree without metadata
        library = "neogrid-jax (unknown version)"
    columns = settings_columns(feeder)
    return {
        "format": SETTINGS_FORMAT,
        "version": SETTINGS_VERSION,
        "library": library,
        "feeder": feeder.name,
        "fingerprint": feeder.fingerprint(),
        "rule": label,
        "standard": "IEEE 1547-2018 volt-var (Q(V)), injection positive",
        "voltage": "p.u. of each device's nominal_kV at its terminals",
        "rows": "one per field device; kvar columns are the device's share of its site",
        "distance_unit": distance_unit(feeder),
        "columns": list(columns),
        "units": {k: UNITS[k] for k in columns},
    }


def settings_csv(table: dict[str, list]) -> str:
    """The settings table as CSV text (full precision, one row per device, `None` blank)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(table))
    for row in zip(*table.values()):
        w.writerow(["" if x is None else repr(x) if isinstance(x, float) else x for x in row])
    return buf.getvalue()


def _settings_rows(path: Path) -> tuple[dict, list[dict]]:
    """`(header, rows)` of a settings file: the JSON's header and `inverters`, or a CSV's
    rows (numbers parsed, blanks `None`) and its `.meta.json` sidecar."""
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
            rows = data.pop("inverters")
            return data, rows
        header = json.loads(path.with_suffix(".meta.json").read_text())
        text = path.read_text()
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(
            f"`path`: {str(path)!r} is not a settings file of this library "
            f"(with its .meta.json sidecar for a CSV): {e}"
        ) from e
    text_cols = {"device", "device_name", "controlled_element", "site", "bus", "bus_name", "phases"}
    rows = []
    try:
        for rec in csv.DictReader(io.StringIO(text)):
            rows.append(
                {
                    k: v if k in text_cols else (None if v == "" else float(v))
                    for k, v in rec.items()
                }
            )
    except (TypeError, ValueError) as e:
        raise ValueError(f"`path`: {str(path)!r} holds a value that is not a number: {e}") from e
    return header, rows


def read_settings(
    path: str | os.PathLike, feeder: AbstractFeeder | None = None
) -> tuple[VoltVarRule, dict]:
    """Read a settings file written by [`export_settings`][] back into its rule.

    **Arguments:**

    - `path`: `settings_<label>.json`, or `settings_<label>.csv` with its
        `settings_<label>.meta.json` sidecar beside it.
    - `feeder`: if given, the feeder the rule must be for (its fingerprint is checked).

    **Returns:**

    `(rule, header)`: the [`neogrid_jax.VoltVarRule`][] (one DER per `der_index`, its
    `q_bar` the sum of its devices' shares) and the file's provenance header.

    **Raises:**

    `ValueError` naming `path` for a file that is not a settings file of this format, or
    one with a DER missing; naming `feeder` for a file written for another feeder.
    """
    header, rows = _settings_rows(Path(path))
    if header.get("format") != SETTINGS_FORMAT or header.get("version") != SETTINGS_VERSION:
        raise ValueError(
            f"`path`: {str(path)!r} is not a version-{SETTINGS_VERSION} {SETTINGS_FORMAT!r} file."
        )
    if feeder is not None and not feeder.made_for(str(header.get("fingerprint"))):
        raise ValueError(
            f"`feeder`: {str(path)!r} holds settings for {header.get('feeder')!r} "
            f"(fingerprint {header.get('fingerprint')}), not {feeder.name!r}."
        )
    try:
        index = [int(r["der_index"]) for r in rows]
        values = [[float(r[k]) for k in (*_SITE_COLUMNS, "q_bar_kvar")] for r in rows]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"`path`: {str(path)!r} lacks a DER's index or setting: {e}") from e
    if not np.all(np.isfinite(np.asarray(values, dtype=float).reshape(-1))):
        raise ValueError(f"`path`: {str(path)!r} holds a setting that is not finite.")
    d = max(index, default=-1) + 1
    if d == 0 or sorted(set(index)) != list(range(d)):
        raise ValueError(f"`path`: {str(path)!r} does not list DERs 0..{d - 1} each.")
    if feeder is not None and d != feeder.n_der:
        raise ValueError(f"`feeder`: {feeder.name!r} has {feeder.n_der} DERs, the file {d}.")
    curve = {}  # per DER: its (v_ref, delta, sigma), which all its devices must share
    q_bar = np.zeros(d)
    for i, row in zip(index, values):
        if curve.setdefault(i, row[:3]) != row[:3]:
            raise ValueError(
                f"`path`: the devices of DER {i} in {str(path)!r} disagree on its "
                "curve (v_ref_pu, delta_pu, sigma_pu)."
            )
        q_bar[i] += row[3] / 1e3
    v_ref, delta, sigma = (jnp.asarray(a) for a in np.array([curve[i] for i in range(d)]).T)
    rule = VoltVarRule(v_ref=v_ref, delta=delta, sigma=sigma, q_bar=jnp.asarray(q_bar))
    return rule, header


def _dss_names(feeder: MultiphaseFeeder) -> list[str]:
    return [f"ng_{n.replace('.', '_')}" for n in feeder.der_names]


def _pv_names(feeder: MultiphaseFeeder, own: bool) -> list[str]:
    """Per site, the PVSystem its InvControl drives: the circuit's own single-phase
    PVSystem, controlled in place (`own`, sites on the circuit's PVSystems), else the
    script's new one."""
    names = _dss_names(feeder)
    elements = list(feeder.der_elements)
    if not own or not elements:
        return names
    return [
        e.split(".", 1)[1] if e.startswith("pvsystem.") and elements.count(e) == 1 else n
        for n, e in zip(names, elements)
    ]


def _mon_bus(feeder: MultiphaseFeeder, site: str) -> str:
    """`monBus` for a line-to-line site `"bus.p.q"`: the engine's InvControl reads a
    monitored bus's nodes by their positions on the bus (its `GetRef`), not by their
    numbers, so on a bus without all three phases (646 of IEEE 13: nodes 2 and 3) the
    pair is written as the positions of its nodes in the bus's node order."""
    bus, a, b = site.split(".")
    nodes = [n.split(".")[1] for n in feeder.node_names if n.split(".")[0] == bus]
    return f"{bus}.{nodes.index(a) + 1}.{nodes.index(b) + 1}"


def _check_dss_feeder(feeder) -> MultiphaseFeeder:
    if not isinstance(feeder, MultiphaseFeeder):
        raise ValueError(
            "An InvControl script needs a feeder read from OpenDSS "
            f"(a MultiphaseFeeder), got {type(feeder).__name__}."
        )
    return feeder


def _check_label(label) -> str:
    """A rule's label, which names files and goes into scripts: letters, digits, '-', '_'."""
    if (
        not isinstance(label, str)
        or not label
        or not all(ch.isascii() and (ch.isalnum() or ch in "-_") for ch in label)
    ):
        raise ValueError(f"`label` must be letters, digits, '-' or '_', got {label!r}.")
    return label


# What a name may hold to stand bare in an OpenDSS command; others are quoted, and none
# may hold a line break, a control character or a double quote (which would end or split
# the command, or the comment it is named in).
_DSS_BARE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


def _dss_text(text, what: str) -> str:
    """`text` (a name or a comment's words) checked for what would break a script line."""
    text = str(text)
    if any(ord(ch) < 32 or ch in '"\x7f' for ch in text):
        raise ValueError(
            f"{what} {text!r} holds a line break, a control character or a "
            "double quote, which would break the OpenDSS script."
        )
    return text


def _dss_name(name, what: str) -> str:
    """An element or shape name as the engine reads it: bare where it is plain, else in
    double quotes (OpenDSS's quoting of a token with spaces or delimiters)."""
    name = _dss_text(name, what)
    return name if name and set(name) <= _DSS_BARE else f'"{name}"'


def _check_exportable(rule: VoltVarRule, feeder: AbstractFeeder) -> None:
    """Refuse a rule whose settings no inverter of `feeder` may take: outside the IEEE 1547
    bounds ([`neogrid_jax.check_rule`][]; `q_bar` above the DER's `q_hat`, say) or with a
    stability margin `1 - alpha_i sum_j |X_ij|` below zero (a rule trained for another
    feeder of the same size, for example)."""
    _check_rule_feeder(rule, feeder)
    bad = {k: n for k, n in check_rule(rule, feeder, eps=0.0).items() if n}
    if bad:
        what = ", ".join(f"{k} at {n} of {feeder.n_der} DERs" for k, n in bad.items())
        raise ValueError(
            f"`rule` violates its bounds on feeder {feeder.name!r} ({what}; see "
            "check_rule): project it first (project_rule), or check that it "
            "was trained for this feeder."
        )


def invcontrol_script(
    rule: VoltVarRule,
    feeder: MultiphaseFeeder,
    *,
    pmpp_kw: float | Sequence[float] | None = None,
    label: str = "rule",
    circuit: str | os.PathLike | None = None,
    setup: Sequence[str] | None = None,
) -> str:
    """An OpenDSS script of the rule's volt-var settings, to `redirect` after the circuit.

    Per inverter: an `XYCurve` with the curve points and flat ends
    (`Xarray = [0.5, V1, V2, V3, V4, 1.5]`, `Yarray = [1, 1, 0, 0, -1, -1]`), a
    single-phase `PVSystem` at the site (node to ground, or line to line; `kV` its port's
    nominal voltage exactly; `kVA` at least `hypot(P, kvarMax)` for its largest active
    power `P`, so no var is curtailed; `kvarMax = kvarMaxAbs = 1000 q_bar`; vars at any
    active power, night included: `VarFollowInverter=no`), and an `InvControl` in
    `VOLTVAR` mode with `RefReactivePower=VARMAX`, `voltage_curvex_ref=rated`,
    `deltaQ_factor=0.5`, `VarChangeTolerance=1e-9`, `VoltageChangeTolerance=1e-10` and
    `hysteresis_offset=0` (a line-to-line inverter also monitors its phase pair itself,
    `monBus` the pair, by its nodes' positions on the bus, with `MonBusesVbase` the pair's
    base in volts: without it the DSS C-API engine's InvControl reads a delta element's
    first node to ground); then
    `MaxControlIter=1000`. Under these settings OpenDSS's loop settles on the library's
    closed-loop equilibrium (see docs/field.md).

    Where the DER sites are load nodes (the packaged IEEE feeders), each site's PVSystem
    is new, rated `pmpp_kw`, its output set by `irradiance` per step. Where they are the
    circuit's own PVSystems (`feeder.der_elements`), a single-phase one is controlled in
    place: the script edits its `kV`, `kVA` (raised so that no var is curtailed),
    `kvarMax`, its active power limits (its kVA limit moved into `%Pmpp`) and its cut-in
    (re-expressed for the new kVA), so that its active power stays its own, step by step.
    A multi-phase one is several sites with rules of their own: the script disables it
    and puts one single-phase PVSystem per phase in its place, each with its share of
    `Pmpp` and the element's `irradiance`, `yearly` / `daily` shapes, temperatures and
    `P-TCurve`. Either way each site's active power is what
    [`neogrid_jax.profiles_from_opendss`][] reads. Every site's PVSystem gets `Vminpu=0.5`
    and `Vmaxpu=1.5`, so that it stays a constant-power injection, as the library models
    it (OpenDSS's default 0.9 / 1.1 turns it into an impedance outside that band).

    **Arguments:**

    - `rule`: the rule; `feeder`: the feeder read from the circuit, whose DER sites are
        nodes (`"675.1"`) or phase pairs (`"701.1.2"`).
    - `pmpp_kw`: each new PV's rating where the sites are load nodes (kW; default
        `q_hat / 0.44`).
    - `label`: the rule's name, for the header.
    - `circuit`, `setup`: where the sites are the circuit's own PVSystems, the circuit's
        master file (default: the packaged circuit of `feeder.name`) and the commands its
        year needs after it (as for `profiles_from_opendss`), to read the elements.

    **Returns:**

    The script's text.

    **Raises:**

    `ValueError` for a rule of another size, bad `pmpp_kw`, or (sites on the circuit's
    own PVSystems) no `circuit` for a feeder that is not packaged, or an element the PV
    model does not cover (see [`neogrid_jax.profiles_from_opendss`][]).
    """
    feeder = _check_dss_feeder(feeder)
    _check_rule_feeder(rule, feeder)
    pv = None
    if any(e.startswith("pvsystem.") for e in feeder.der_elements):
        pv = read_pv_elements(
            _circuit(feeder, circuit, "circuit"), setup or (), feeder.der_elements
        )
    return _script(rule, feeder, pmpp_kw=pmpp_kw, label=label, pv=pv)


def _script(
    rule: VoltVarRule, feeder: MultiphaseFeeder, *, pmpp_kw, label: str, pv: dict | None
) -> str:
    """The settings script; `pv` the circuit's own PVSystems behind the sites (`None`: a new
    PVSystem of rating `pmpp_kw` at every site, its output set by `irradiance`)."""
    d = feeder.n_der
    _check_label(label)
    _dss_text(feeder.name, "The feeder's name")
    for n, _ in feeder.taps:
        _dss_text(n, "The regulator name")
    for site in feeder.der_names:
        if not set(site) <= _DSS_BARE:
            raise ValueError(f"The DER site {site!r} is not a plain bus.node name.")
    pmpp = check_pmpp(feeder, pmpp_kw)
    v_pts = np.asarray(rule.curve()[0])
    q_bar = np.asarray(rule.q_bar) * 1e3
    kv = np.asarray(feeder.port_base)[np.asarray(feeder.der_port)] / 1e3
    elements = list(feeder.der_elements) if pv is not None else [""] * d
    lines = [
        f"! neogrid-jax volt-var settings: {label} on {feeder.name} ({d} inverters).",
        "! Redirect after the circuit. Regulator taps are the library's frozen ones: "
        + ", ".join(f"{n}={t!r}" for n, t in feeder.taps),
        "! IEEE 1547-2018 curve per inverter; kvar = 1000 q_bar at V1 and below, -kvarMax at "
        "V4 and above.",
    ]
    done = set()
    controlled = _pv_names(feeder, pv is not None)
    for k, name in enumerate(_dss_names(feeder)):
        site = feeder.der_names[k]
        ll = site.count(".") == 2
        xs = " ".join(repr(float(x)) for x in (DSS_CURVE_ENDS[0], *v_pts[k], DSS_CURVE_ENDS[1]))
        head = f"New PVSystem.{name} phases=1 bus1={site} conn={'delta' if ll else 'wye'} kV={float(kv[k])!r} "
        el = pv.get(elements[k]) if pv is not None else None
        el_name = None if el is None else _dss_name(el.name, "The PVSystem name")
        if el is None:
            kva = 1.0001 * math.hypot(pmpp[k], q_bar[k]) + 1e-6
            lines += [
                f"! {site}",
                f"New XYCurve.{name}_vv npts=6 Yarray=[1 1 0 0 -1 -1] Xarray=[{xs}]",
                head + f"Pmpp={float(pmpp[k])!r} irradiance=1 kVA={kva!r} "
                f"kvarMax={float(q_bar[k])!r} kvarMaxAbs={float(q_bar[k])!r} %cutin=0 "
                "%cutout=0 VarFollowInverter=no Vminpu=0.5 Vmaxpu=1.5",
            ]
        else:
            n = elements.count(elements[k])
            cap = min(el.pmpp * el.pct_pmpp / 100.0, el.kva)  # the element's largest kW
            kva = 1.0001 * math.hypot(cap / n, q_bar[k]) + 1e-6
            cut = el.cutin * (el.kva / n) / kva  # the same cut-in kW, per site
            shapes = " ".join(
                f"{key}={_dss_name(v, 'The shape')}"
                for key, v in (
                    ("yearly", el.yearly),
                    ("daily", el.daily),
                    ("Tyearly", el.tyearly),
                    ("Tdaily", el.tdaily),
                    ("P-TCurve", el.pt_curve),
                )
                if v not in ("", "none")
            )
            rating = (
                f"%Pmpp={100.0 * cap / el.pmpp!r} kVA={kva!r} kvarMax={float(q_bar[k])!r} "
                f"kvarMaxAbs={float(q_bar[k])!r} %cutin={cut!r} %cutout={cut!r} "
                "VarFollowInverter=no Vminpu=0.5 Vmaxpu=1.5"
            )
            curve = f"New XYCurve.{name}_vv npts=6 Yarray=[1 1 0 0 -1 -1] Xarray=[{xs}]"
            if n == 1:  # the circuit's own single-phase PVSystem, controlled in place
                lines += [
                    f"! {site}: the circuit's {el.name}, controlled in place",
                    curve,
                    f"Edit {el_name} enabled=yes kV={float(kv[k])!r} {rating}",
                ]
            else:  # one element, several sites with rules of their own: one PVSystem each
                lines.append(
                    f"! {site}: one of {n} phases of the circuit's {el.name}, which "
                    "this script replaces"
                )
                if elements[k] not in done:
                    done.add(elements[k])
                    lines.append(f"Edit {el_name} enabled=no")
                lines += [
                    curve,
                    head + f"Pmpp={el.pmpp / n!r} irradiance={el.irradiance!r} "
                    f"{shapes} temperature={el.temperature!r} {rating}",
                ]
        # A delta PVSystem's InvControl reads its first node to ground in this engine;
        # monitoring the phase pair itself (its base in volts) gives the port voltage.
        mon = ll and f" monBus=[{_mon_bus(feeder, site)}] MonBusesVbase=[{1e3 * float(kv[k])!r}]"
        lines.append(
            f"New InvControl.{name} DERList=[PVSystem.{_dss_name(controlled[k], 'The PVSystem name')}] Mode=VOLTVAR "
            f"vvc_curve1={name}_vv RefReactivePower=VARMAX voltage_curvex_ref=rated "
            f"deltaQ_factor={DSS_DELTA_Q} VarChangeTolerance={DSS_VAR_TOL} "
            f"VoltageChangeTolerance={DSS_VOLT_TOL} hysteresis_offset=0" + (mon or "")
        )
    lines.append(f"Set MaxControlIter={DSS_MAX_CONTROL_ITER}")
    return "\n".join(lines) + "\n"


def _writable(folder: Path) -> Path:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"`path`: cannot create the folder {str(folder)!r}: {e}") from e
    if not os.access(folder, os.W_OK):
        raise OutputError(f"`path`: the folder {str(folder)!r} is not writable.")
    return folder


def export_settings(
    rule: VoltVarRule,
    feeder: AbstractFeeder,
    path: str | os.PathLike,
    *,
    label: str = "rule",
    pmpp_kw=None,
    circuit=None,
    setup: Sequence[str] | None = None,
) -> dict[str, Path]:
    """Write a rule's per-inverter settings in the forms the field uses.

    Writes, atomically, into the folder `path`: `settings_<label>.json` (a provenance
    header, [`settings_header`][], and one record per field device with
    [`settings_table`][]'s columns), `settings_<label>.csv` (the same rows, for
    spreadsheets) with its provenance in the sidecar `settings_<label>.meta.json`, and,
    for a feeder read from OpenDSS, `invcontrol_<label>.dss` ([`invcontrol_script`][]).
    [`read_settings`][] reads either table back into the rule. For pandapower, add the
    rule to your own network with [`neogrid_jax.to_pandapower`][].

    **Arguments:**

    - `rule`, `feeder`: the rule and its feeder.
    - `path`: the output folder (created if missing).
    - `label`: a file-name-safe name of the rule.
    - `pmpp_kw`, `circuit`, `setup`: for the OpenDSS script (see [`invcontrol_script`][];
        `pmpp_kw` is also the `rating_kVA` of the PVSystems the script adds).

    **Returns:**

    `{"csv": ..., "meta": ..., "json": ..., "dss": ...}` the written files (`"dss"` only
    where written).

    **Raises:**

    `ValueError` (and no file written) for a rule of another size, a rule outside its
    IEEE 1547 bounds or with a negative stability margin on this feeder
    ([`neogrid_jax.check_rule`][]), or a label that is not a plain name;
    [`neogrid_jax.OutputError`][] if the folder cannot be created or written.
    """
    _check_label(label)
    _check_exportable(rule, feeder)
    table = settings_table(rule, feeder, pmpp_kw=pmpp_kw)
    folder = _writable(Path(path))
    header = settings_header(feeder, label)
    rows = [dict(zip(table, row)) for row in zip(*table.values())]
    out = {}
    try:
        out["csv"] = atomic_write_text(folder / f"settings_{label}.csv", settings_csv(table))
        out["meta"] = atomic_write_text(
            folder / f"settings_{label}.meta.json", json.dumps(header, indent=1)
        )
        out["json"] = atomic_write_text(
            folder / f"settings_{label}.json", json.dumps({**header, "inverters": rows}, indent=1)
        )
        if isinstance(feeder, MultiphaseFeeder):
            out["dss"] = atomic_write_text(
                folder / f"invcontrol_{label}.dss",
                invcontrol_script(
                    rule, feeder, pmpp_kw=pmpp_kw, label=label, circuit=circuit, setup=setup
                ),
            )
    except OSError as e:
        raise OutputError(f"`path`: cannot write the settings into {str(folder)!r}: {e}") from e
    return out


def _circuit(feeder: MultiphaseFeeder, path, what: str = "path") -> Path:
    """The circuit file `path` (the packaged one of `feeder.name` if `None`); a
    `ValueError` naming the argument `what` if there is none."""
    if path is not None:
        if not Path(path).is_file():
            raise ValueError(f"`{what}`: no OpenDSS circuit file at {str(path)!r}.")
        return Path(path)
    if feeder.name in CIRCUITS:
        return circuit_path(feeder.name)
    raise ValueError(f"`{what}`: give the circuit file of feeder {feeder.name!r}.")


def to_pandapower(
    net,
    feeder: Feeder,
    rule: VoltVarRule,
    *,
    damping: float = 1.5,
    max_q_error: float = 1e-10,
    absolute_tolerance: bool = False,
    var_ratio: float | None = None,
):
    """Add a rule's volt-var controllers to the user's own pandapower network.

    Per DER: one `DERController` with a `QModelQVCurve` (the rule's curve, flat beyond V1
    and V4) over the network's in-service static generators at the DER's bus, placeholders
    rated zero that produce nothing left out as [`neogrid_jax.sgen_feeder`][] does (buses
    fused by closed bus-bus switches count as one), the curve's vars shared in proportion
    to their `sn_mva x scaling`; a DER bus without a static generator gets a new var-only
    one (`p_mw = 0`, named `neogrid var source`). pandapower injects an sgen's `q_mvar`
    times its `scaling`, so the exported curve is in per unit of the DER's
    `sum(sn_mva x scaling)`: the DER injects the rule's vars whatever the scalings. A
    `ConstControl` that drives those generators' `p_mw` from a data source (as SimBench's
    `apply_const_controllers` makes) stays, and the new controller reads the same
    profile, so that both write the active power of the step `run_timeseries` solves (a
    `DERController` without a profile would carry the previous step's).

    **Arguments:**

    - `net`: the pandapower network the (radial) feeder was built from; changed in place.
        Its branches, shunts, transformers, base and slack voltage must be the feeder's
        (to 1e-9, relative), and it must not hold a `DERController` over a DER's static
        generators already (from an earlier call, say).
    - `feeder`, `rule`: the feeder and its rule.
    - `damping`: the controllers' damping coefficient (pandapower's `damping_coef`).
    - `max_q_error`: their convergence tolerance (MVAr).
    - `absolute_tolerance`: `False` (default) adds pandapower's own `DERController`,
        whose convergence test `np.allclose` also has a relative tolerance of 1e-5 of the
        vars, so that `max_q_error` below that does nothing (its loop stops 1e-8..1e-7 p.u.
        short of the equilibrium); `True` adds
        `neogrid_jax._grids.pandapower_control.AbsoluteDERController`,
        the same controller with an absolute test `|target - q| <= max_q_error`.
    - `var_ratio`: if given, the var capability per MVA of generation the feeder was built
        with ([`neogrid_jax.sgen_feeder`][], [`neogrid_jax.simbench`][]): each DER's
        `q_hat` must then be `var_ratio x sum(sn_mva)` of its static generators.

    **Returns:**

    `net`, ready for `pandapower.runpp(net, run_control=True)` or `run_timeseries`.

    **Raises:**

    `ValueError` if the feeder was not built from `net` (other buses or branch data, or,
    with `var_ratio`, other ratings), if a DER's generators already have a `DERController`,
    if their `sn_mva` is not positive or their `scaling` not finite and non-negative with
    a positive total, or for a rule of another size.
    """
    import pandapower as pp

    _check_rule_feeder(rule, feeder)
    if var_ratio is not None:
        var_ratio = check_positive(var_ratio, "var_ratio")
    bus_map = pandapower_bus_map(net, feeder, check_network=True)
    v_pts, q_pts = (np.asarray(a) for a in rule.curve())
    # the DER sites' generators as `sgen_feeder` counts them: a placeholder rated zero
    # that produces nothing is no part of a DER
    sgen = net.sgen[net.sgen.in_service.astype(bool) & ~net.sgen.index.isin(idle_sgens(net))]
    at = sgen.bus.map(lambda b: bus_map.get(int(b), -1))
    drivers = _p_drivers(net)
    controlled = _der_controlled(net)
    q_hat = np.asarray(feeder.q_hat)
    plan = []
    for k, i in enumerate(np.asarray(feeder.der_buses).tolist()):
        idx = [int(g) for g in sgen.index[at.to_numpy() == i]]
        bus_name = feeder.bus_names[i]
        if not idx:
            if var_ratio is not None:
                raise ValueError(
                    f"`net`: DER bus {bus_name} has no in-service static "
                    f"generator, so `var_ratio` {var_ratio} rates nothing there."
                )
            plan.append((k, i, None, None))
            continue
        again = sorted(set(idx) & controlled)
        if again:
            raise ValueError(
                f"`net`: static generators {again} at DER bus {bus_name} already "
                "have a DERController (from an earlier to_pandapower?); remove "
                "it from net.controller first."
            )
        sn = net.sgen.sn_mva.loc[idx].to_numpy(float)
        scaling = net.sgen.scaling.loc[idx].to_numpy(float)
        if not np.all(np.isfinite(sn) & (sn > 0)):
            raise ValueError(
                f"`net`: static generators {idx} at DER bus {bus_name} need a positive sn_mva."
            )
        if not np.all(np.isfinite(scaling) & (scaling >= 0)) or not (sn @ scaling) > 0:
            raise ValueError(
                f"`net`: static generators {idx} at DER bus {bus_name} need "
                f"finite, non-negative scalings with a positive total, got "
                f"{scaling.tolist()}."
            )
        rated = float(sn @ scaling)
        if var_ratio is not None and not math.isclose(q_hat[k], var_ratio * sn.sum(), rel_tol=1e-9):
            raise ValueError(
                f"`feeder` {feeder.name!r} was not built from this network: DER "
                f"bus {bus_name}'s q_hat {q_hat[k]!r} MVAr is not var_ratio "
                f"{var_ratio} x its static generators' sn_mva {sn.sum()!r}."
            )
        plan.append((k, i, idx, rated))
    for k, i, idx, rated in plan:  # every check passed: only now is `net` changed
        if idx is None:
            bus = next(b for b, j in bus_map.items() if j == i)
            idx = [
                int(
                    pp.create_sgen(
                        net, bus=bus, p_mw=0.0, q_mvar=0.0, sn_mva=1.0, name="neogrid var source"
                    )
                )
            ]
            rated = 1.0
        source, profiles, scale = _take_profiles(net, drivers, idx)
        add_der_controller(
            net,
            idx,
            v_pts[k],
            q_pts[k] / rated,
            damping=damping,
            max_q_error=max_q_error,
            absolute=absolute_tolerance,
            data_source=source,
            p_profile=profiles,
            profile_scale=scale,
            order=1,
        )
    return net


def _der_controlled(net) -> set[int]:
    """The static generators that a `DERController` of `net` already drives."""
    if "controller" not in net or len(net.controller) == 0:
        return set()
    out: set[int] = set()
    for c in net.controller.object:
        if any(t.__name__ == "DERController" for t in type(c).__mro__) and (
            getattr(c, "element", "sgen") == "sgen"
        ):
            out |= {int(g) for g in np.atleast_1d(c.element_index)}
    return out


def _p_drivers(net) -> list:
    """The ConstControls that set static generators' `p_mw` from a data source."""
    if "controller" not in net or len(net.controller) == 0:
        return []
    return [
        c
        for c in net.controller.object
        if type(c).__name__ == "ConstControl"
        and getattr(c, "element", None) == "sgen"
        and getattr(c, "variable", None) == "p_mw"
        and c.data_source is not None
    ]


def _take_profiles(net, drivers, idx):
    """The data source, profile names and scale that drive `idx`'s `p_mw`, if one
    ConstControl drives them all (it stays: both write the same active power)."""
    for c in drivers:
        elements = [int(g) for g in np.atleast_1d(c.element_index)]
        if all(g in elements for g in idx):
            names = list(np.atleast_1d(c.profile_name))
            return c.data_source, [names[elements.index(g)] for g in idx], c.scale_factor
    return None, None, 1.0
