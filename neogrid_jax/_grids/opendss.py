"""Multiphase feeders read from OpenDSS circuits: the one module that drives dss-python.

`from_opendss(path)` compiles a circuit in the DSS C-API engine and reads what the exact
unbalanced power flow needs: the network admittance matrix with every load disabled (lines,
transformers with their taps, capacitors and the source's impedance, in OpenDSS's own node
order), the source's Norton current, and each load's branches with OpenDSS's own load
model. Regulator taps are frozen where OpenDSS's control solve settles them (or at given
values). Nothing else of OpenDSS runs afterwards, except in `opendss_voltages`, OpenDSS's
own solution of a scenario for cross-checks.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._checks import per_der
from .._errors import renamed
from .multiphase import (
    LOAD_MODELS,
    MultiphaseFeeder,
    _port_base,
    _ports,
    branch_sites,
    bus_tree,
    site_names,
)
from .opendss_engine import _each, _open, _solve

CIRCUITS_DIR = Path(__file__).resolve().parents[1] / "circuits"
# The packaged IEEE test feeders: name -> (master file, what it is).
CIRCUITS = {
    "ieee13": ("13Bus/IEEE13Nodeckt.dss", "IEEE 13-node test feeder (4.16 kV, 41 nodes)"),
    "ieee34": ("34Bus/ieee34Mod1.dss", "IEEE 34-node test feeder (24.9 kV, 95 nodes)"),
    "ieee37": (
        "37Bus/ieee37.dss",
        "IEEE 37-node test feeder (4.8 kV three-wire delta, "
        "line-to-line loads and DERs, 117 ports)",
    ),
    "ieee123": ("123Bus/IEEE123Master.dss", "IEEE 123-node test feeder (4.16 kV, 278 nodes)"),
}
# Circuit elements the importer understands; anything else with power is refused.
SUPPORTED = {
    "vsource",
    "line",
    "transformer",
    "capacitor",
    "load",
    "regcontrol",
    "reactor",
    "pvsystem",
    "generator",
    "linecode",
    "loadshape",
    "wiredata",
    "linegeometry",
    "linespacing",
    "xycurve",
    "energymeter",
    "monitor",
    "growthshape",
    "tshape",
    "spectrum",
}


def _check_element_kinds(c) -> None:
    kinds = sorted({n.split(".")[0].lower() for n in c.AllElementNames})
    bad = [k for k in kinds if k not in SUPPORTED]
    if bad:
        raise ValueError(
            f"Unsupported OpenDSS elements {bad}: the importer reads lines, transformers, "
            "capacitors, reactors, loads (models 1, 2, 4, 5), PVSystems and Generators (as DER "
            "sites), one Vsource and regulator controls (frozen). Remove them, or model them "
            "as DER sites (`ng.from_opendss(..., der=...)`) or loads with negative kW."
        )
    names, enabled = [], 0
    for _ in _each(c.Vsources):
        names.append(c.Vsources.Name)
        enabled += bool(c.ActiveCktElement.Enabled)
    if enabled != 1:
        raise ValueError(
            f"The circuit must have exactly one enabled Vsource (the substation); found "
            f"{enabled} of {names}."
        )
    for _ in _each(c.Loads):  # before any solve: OpenDSS may not solve a model it lacks data for
        _check_load_model(c.Loads)


def _check_load_model(ld) -> int:
    """The active load's OpenDSS model, if the library models it; `ValueError` naming the
    load otherwise."""
    model = int(ld.Model)
    if model not in LOAD_MODELS:
        raise ValueError(
            f"Load {ld.Name!r} uses OpenDSS load model {model}; supported: "
            + ", ".join(f"{k} ({v})" for k, v in LOAD_MODELS.items())
            + "."
        )
    return model


def _freeze_taps(dss, taps) -> tuple[tuple[str, float], ...]:
    """Settle (or set) the regulator taps, then turn every control off."""
    c = dss.ActiveCircuit
    if isinstance(taps, str) and taps == "solve":
        _solve(
            dss,
            "`taps='solve'`: the control solve that settles the regulator taps "
            "(give `taps=` explicitly)",
        )
    elif isinstance(taps, Mapping):
        for name, tap in taps.items():
            if c.SetActiveElement(f"Transformer.{name}") < 0:
                raise ValueError(f"`taps` names an unknown transformer {name!r}.")
            try:
                tap = float(tap)
            except (TypeError, ValueError):
                tap = float("nan")
            if not (np.isfinite(tap) and tap > 0):
                raise ValueError(f"`taps`: the tap of {name!r} must be a positive number.")
            dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    elif not (isinstance(taps, str) and taps == "as-is"):
        raise ValueError(f"`taps` must be 'solve', 'as-is' or a mapping, got {taps!r}.")
    dss.Text.Command = "set controlmode=off"
    out = []
    r = c.RegControls
    for _ in _each(r):
        tname = r.Transformer
        c.Transformers.Name = tname
        c.Transformers.Wdg = r.Winding
        out.append((tname.lower(), float(c.Transformers.Tap)))
    return tuple(out)


# OpenDSS length units (`Lines.Units`) in km; 0 ("none") is read as km.
_KM_PER_UNIT = {
    0: 1.0,
    1: 1.609344,
    2: 0.3048,
    3: 1.0,
    4: 1e-3,
    5: 0.3048e-3,
    6: 0.0254e-3,
    7: 1e-5,
    8: 1e-6,
}


def _bus_distances(c) -> dict[str, float]:
    """Each bus's distance from the source (km) along lines (transformers, regulators and
    switches count zero length beyond their line's), by shortest path.

    OpenDSS's own `Bus.Distance` is only set inside an energy meter's zone, and most
    test circuits define no meter; this needs none.
    """

    lengths = {}
    for _ in _each(c.Lines):
        lengths["line." + c.Lines.Name.lower()] = c.Lines.Length * _KM_PER_UNIT.get(
            c.Lines.Units, 1.0
        )
    adjacent: dict[str, list[tuple[str, float]]] = {}
    for _ in _each(c.PDElements):
        name = c.PDElements.Name.lower()
        buses = {b.split(".")[0].lower() for b in c.ActiveCktElement.BusNames}
        for a in buses:
            for b in buses - {a}:
                adjacent.setdefault(a, []).append((b, lengths.get(name, 0.0)))
    c.SetActiveElement(f"Vsource.{c.Vsources.AllNames[0]}")
    source = c.ActiveCktElement.BusNames[0].split(".")[0].lower()
    dist = {source: 0.0}
    heap = [(0.0, source)]
    while heap:
        d, a = heapq.heappop(heap)
        if d > dist[a]:
            continue
        for b, length in adjacent.get(a, ()):
            if d + length < dist.get(b, np.inf):
                dist[b] = d + length
                heapq.heappush(heap, (d + length, b))
    return dist


def _load_branches(c, index: dict[str, int]) -> dict:
    """One record per load branch, with OpenDSS's connection rules (Load.pas)."""
    rows = []
    names = []
    ld = c.Loads
    for _ in _each(ld):
        e = c.ActiveCktElement
        model = _check_load_model(ld)
        bus = e.BusNames[0].split(".")[0].lower()
        nodes, nph, delta = list(e.NodeOrder), e.NumPhases, bool(ld.IsDelta)
        if delta:
            pairs = (
                [(nodes[0], nodes[1])]
                if nph == 1
                else [(nodes[k], nodes[(k + 1) % nph]) for k in range(nph)]
            )
            v_base = ld.kV * 1e3
        else:
            neutral = nodes[nph] if len(nodes) > nph else 0
            pairs = [(a, neutral) for a in nodes[:nph]]
            v_base = ld.kV * 1e3 / (np.sqrt(3.0) if nph > 1 else 1.0)
        vlow = float(e.Properties("Vlowpu").Val or 0.5)
        s = (ld.kW + 1j * ld.kvar) * 1e3 / nph
        for a, b in pairs:
            rows.append(
                (
                    index[f"{bus}.{a}"],
                    -1 if b == 0 else index[f"{bus}.{b}"],
                    s,
                    v_base,
                    model,
                    ld.Vminpu,
                    ld.Vmaxpu,
                    vlow,
                    ld.CVRwatts,
                    ld.CVRvars,
                    len(names),
                )
            )
        names.append(ld.Name.lower())
    if not rows:
        raise ValueError("The circuit has no loads.")
    cols = list(zip(*rows))
    return dict(
        load_a=np.array(cols[0]),
        load_b=np.array(cols[1]),
        load_s=np.array(cols[2]),
        load_vbase=np.array(cols[3]),
        load_model=tuple(int(x) for x in cols[4]),
        load_vmin=np.array(cols[5]),
        load_vmax=np.array(cols[6]),
        load_vlow=np.array(cols[7]),
        load_cvr=np.stack([cols[8], cols[9]], axis=1),
        load_element=np.array(cols[10]),
        load_names=tuple(names),
    )


def _default_ders(loads: dict) -> tuple[np.ndarray, np.ndarray]:
    """`(a, b)` of the default DER sites: one inverter at the first node of every load
    branch, node to ground; on a feeder whose loads are all line to line (an ungrounded
    three-wire feeder such as IEEE 37, where a node-to-ground injection has no return
    path) one per delta branch, line to line."""
    a, b = loads["load_a"], loads["load_b"]
    pairs = np.stack([a, b if np.all(b >= 0) else np.full_like(b, -1)], axis=1)
    sites = np.unique(pairs, axis=0)
    return sites[:, 0], sites[:, 1]


def _site_capacity(loads: dict, a, b, var_ratio: float) -> np.ndarray:
    """`var_ratio x` the apparent power (MVA) of the load branches on each site."""
    which = branch_sites(loads["load_a"], loads["load_b"], a, b)
    cap = np.zeros(len(a))
    keep = which >= 0
    np.add.at(cap, which[keep], np.abs(loads["load_s"][keep]) / 1e6)
    return var_ratio * cap


def _generator_sites(dss, index: dict[str, int], var_ratio: float):
    """`(a, b, q_hat, names, kva)` of the circuit's PVSystem and Generator elements as DER
    sites: a wye element gives one node-to-ground site per phase, a delta one a line-to-line
    site per phase pair, each with its share `kva` of the element's kVA and
    `q_hat = var_ratio x` that share."""
    c = dss.ActiveCircuit
    a, b, cap, names, kva = [], [], [], [], []
    for kind, coll in (("pvsystem", c.PVSystems), ("generator", c.Generators)):
        for _ in _each(coll):
            e = c.ActiveCktElement
            bus = e.BusNames[0].split(".")[0].lower()
            dss.Text.Command = f"? {kind}.{coll.Name}.conn"
            delta = dss.Text.Result.strip().lower().startswith(("d", "l"))
            phases = [k for k in list(e.NodeOrder)[: e.NumConductors] if k > 0]
            phases = list(dict.fromkeys(phases))[: e.NumPhases + (1 if delta else 0)]
            if delta:
                pairs = (
                    [(phases[0], phases[1])]
                    if e.NumPhases == 1
                    else [(phases[k], phases[(k + 1) % len(phases)]) for k in range(len(phases))]
                )
            else:
                pairs = [(k, None) for k in phases[: e.NumPhases]]
            for pa, pb in pairs:
                a.append(index[f"{bus}.{pa}"])
                b.append(index[f"{bus}.{pb}"] if pb is not None else -1)
                cap.append(var_ratio * coll.kVArated / 1e3 / len(pairs))
                names.append(f"{kind}.{coll.Name.lower()}")
                kva.append(float(coll.kVArated) / len(pairs))
    return (
        np.array(a, dtype=np.int64),
        np.array(b, dtype=np.int64),
        np.array(cap),
        tuple(names),
        tuple(kva),
    )


def _der_sites(der, order):
    """`(a, b)` node indices of DER names `"bus.p"` (to ground) or `"bus.p.q"`."""
    pos = {n: k for k, n in enumerate(order)}
    a, b, bad = [], [], []
    for name in der:
        parts = str(name).lower().split(".")
        first = ".".join(parts[:2])
        second = f"{parts[0]}.{parts[2]}" if len(parts) == 3 else None
        if len(parts) not in (2, 3) or first not in pos or (second and second not in pos):
            bad.append(name)
            continue
        a.append(pos[first])
        b.append(pos[second] if second else -1)
    if bad:
        raise ValueError(
            f"`der` names unknown nodes {bad[:5]}: use 'bus.phase' (to ground) "
            "or 'bus.phase.phase' (line to line), as in the feeder's node_names."
        )
    return np.array(a, dtype=np.int64), np.array(b, dtype=np.int64)


def from_opendss(
    path: str | os.PathLike,
    *,
    taps: str | Mapping[str, float] = "solve",
    der: Sequence[str] | None = None,
    q_hat: float | Sequence[float] | None = None,
    var_ratio: float = 0.44,
    name: str | None = None,
    q_ratio: float | None = None,
) -> MultiphaseFeeder:
    """Read an unbalanced multiphase feeder from an OpenDSS circuit.

    **Arguments:**

    - `path`: the circuit's master `.dss` file.
    - `taps`: `"solve"` (default) freezes every regulator at the tap OpenDSS's own control
        solve settles on; a mapping `transformer -> tap` (per unit, winding 2) sets them;
        `"as-is"` keeps the file's taps. Controls are off afterwards, always.
    - `der`: DER sites, single-phase inverters named `"675.1"` (node to ground) or
        `"701.1.2"` (line to line). Default: the circuit's `PVSystem` and `Generator`
        elements where present (one site per phase of a wye element, per phase pair of a
        delta one; they leave the network, their output becomes `der_p` / `der_q`);
        otherwise one at the first node of every load branch, node to ground, except on a
        feeder whose loads are all line to line (an ungrounded three-wire feeder such as
        IEEE 37, where a node-to-ground injection has no return path): there one per delta
        load branch, line to line.
    - `q_hat`: var capacity per DER (MVAr; a scalar or one per site). Default `var_ratio x`
        the element's kVA share (PVSystem `kVA`, Generator `kVA`), or, for sites on loads
        (the default sites or those named in `der`), the apparent power of the load
        branches on the site. VVO limits are `[-q_hat, +q_hat]`.
    - `var_ratio`: see `q_hat` (0.44, IEEE 1547 Category B relative to the load).
    - `name`: a label (default: the circuit's name).
    - `q_ratio`: the deprecated old name of `var_ratio`.

    **Returns:**

    A [`neogrid_jax.MultiphaseFeeder`][]; its ports (the per-port vectors of datasets,
    surrogates, rules and metrics) are the nodes to ground, or the phase pairs of every
    bus on a three-wire delta feeder, plus any DER site that is neither.

    **Raises:**

    `ImportError` without `dss-python`; `ValueError` naming the argument for a missing or
    broken file, a circuit without exactly one enabled source, an unsupported element or
    load model, buses without a voltage base, an unknown transformer or a bad tap in
    `taps`, a control solve that does not converge, unknown DER nodes, a `der` site on no
    load without `q_hat`, or a `q_hat` that is not finite, non-negative and one per site.
    """
    var_ratio = renamed(var_ratio, q_ratio, "q_ratio", "var_ratio", 0.44)
    if not (isinstance(var_ratio, int | float) and np.isfinite(var_ratio) and var_ratio >= 0):
        raise ValueError(f"`var_ratio` must be a non-negative number, got {var_ratio!r}.")
    dss = _open(path)
    c = dss.ActiveCircuit
    _check_element_kinds(c)
    frozen = _freeze_taps(dss, taps)
    try:  # builds the node order; OpenDSS's own loaded solve need not converge for that
        c.Solution.Solve()
    except Exception:  # noqa: S110 - the no-load solve below is checked
        pass
    order = [n.lower() for n in c.YNodeOrder]
    index = {n: k for k, n in enumerate(order)}
    loads = _load_branches(c, index)
    base = np.zeros(len(order))
    bus_dist = _bus_distances(c)
    dist = np.zeros(len(order))
    for k, node in enumerate(order):
        c.SetActiveBus(node.split(".")[0])
        base[k] = c.ActiveBus.kVBase * 1e3
        dist[k] = bus_dist.get(node.split(".")[0], np.nan)
    if np.any(base <= 0):
        missing = sorted({order[k].split(".")[0] for k in np.nonzero(base <= 0)[0]})
        raise ValueError(
            f"`path`: buses {missing[:5]} have no voltage base: add `set "
            "voltagebases=...` and `calcvoltagebases` to the circuit."
        )
    generators = _generator_sites(dss, index, var_ratio)
    # Loads, PVSystems and Generators leave the network: they are the injections.
    dss.Text.Command = "batchedit load..* enabled=false"
    if generators[0].size:
        dss.Text.Command = "batchedit pvsystem..* enabled=false"
        dss.Text.Command = "batchedit generator..* enabled=false"
    _solve(dss, "The circuit's no-load power flow")
    y_order = [n.lower() for n in c.YNodeOrder]
    perm = np.array([y_order.index(n) for n in order])
    y = np.asarray(c.SystemY).view(complex).reshape(len(order), len(order))[np.ix_(perm, perm)]
    v0 = np.asarray(c.YNodeVarray).view(complex)[perm]
    src_nodes, y_src = _source(c, index)
    elements, devices = (), ()
    if der is None and generators[0].size:
        nodes, nodes_b, cap, elements, kva = generators
        devices = tuple(((e, e.split(".", 1)[1], k),) for e, k in zip(elements, kva))
    else:
        nodes, nodes_b = _default_ders(loads) if der is None else _der_sites(der, order)
        cap = _site_capacity(loads, nodes, nodes_b, var_ratio)
    names = site_names(order, nodes, nodes_b)
    if q_hat is not None:
        cap = _per_site(q_hat, nodes.size)
    elif np.any(cap <= 0) and der is not None:
        empty = [n for n, x in zip(names, cap) if x <= 0]
        raise ValueError(
            f"`der` sites {empty[:5]} carry no load, so their default capacity "
            f"(var_ratio x the kVA of their loads) is zero: give `q_hat`."
        )
    delta = bool(np.all(loads["load_b"] >= 0))
    port_a, port_b = _ports(order, delta, nodes, nodes_b)
    return MultiphaseFeeder(
        name=name or c.Name,
        node_names=tuple(order),
        v_base=jnp.asarray(base),
        distance=jnp.asarray(dist),
        y=jnp.asarray(y),
        i_source=jnp.asarray(y @ v0),
        v_noload=jnp.asarray(v0),
        **{k: (v if isinstance(v, tuple) else jnp.asarray(v)) for k, v in loads.items()},
        port_a=jnp.asarray(port_a),
        port_b=jnp.asarray(port_b),
        port_base=jnp.asarray(_port_base(base, v0, port_a, port_b)),
        port_names=site_names(order, port_a, port_b),
        der_nodes=jnp.asarray(nodes),
        der_b=jnp.asarray(nodes_b),
        der_port=jnp.asarray(branch_sites(nodes, nodes_b, port_a, port_b)),
        q_hat=jnp.asarray(cap),
        q_min=jnp.asarray(-cap),
        q_max=jnp.asarray(cap),
        der_names=names,
        taps=frozen,
        source_nodes=jnp.asarray(src_nodes),
        y_source=jnp.asarray(y_src),
        bus_tree=bus_tree(order, y, src_nodes),
        der_elements=elements,
        der_devices=devices,
    )


def _per_site(q_hat, n: int) -> np.ndarray:
    """`q_hat` as one finite non-negative value per DER site; `ValueError` otherwise."""
    qh = per_der(q_hat, n, "q_hat")
    if np.any(qh < 0):
        raise ValueError(f"`q_hat` must be non-negative, got {qh.tolist()[:5]}.")
    return qh


def circuit_path(name: str) -> Path:
    """The master `.dss` file of a packaged IEEE test feeder.

    **Arguments:**

    - `name`: `"ieee13"`, `"ieee34"`, `"ieee37"` or `"ieee123"`.

    **Returns:**

    The file's path inside the installed package (for [`neogrid_jax.from_opendss`][] with
    other options, or for OpenDSS itself).
    """
    if name not in CIRCUITS:
        raise ValueError(f"`name`: unknown circuit {name!r}; packaged: {', '.join(CIRCUITS)}.")
    return CIRCUITS_DIR / CIRCUITS[name][0]


def _packaged_circuit(name: str, options: dict) -> MultiphaseFeeder:
    return from_opendss(circuit_path(name), **{"name": name, **options})


def ieee13(**options) -> MultiphaseFeeder:
    """The IEEE 13-node test feeder, shipped with the package (41 nodes, 15 loads, three
    regulators frozen at OpenDSS's taps; a DER at every node loads draw from, node to
    ground). `options` go to [`neogrid_jax.from_opendss`][] (`taps`, `der`, `q_hat`,
    `var_ratio`, `name`)."""
    return _packaged_circuit("ieee13", options)


def ieee34(**options) -> MultiphaseFeeder:
    """The IEEE 34-node test feeder (`ieee34Mod1.dss`: 95 nodes, two regulator banks), shipped
    with the package. `options` go to [`neogrid_jax.from_opendss`][]."""
    return _packaged_circuit("ieee34", options)


def ieee37(**options) -> MultiphaseFeeder:
    """The IEEE 37-node test feeder, shipped with the package: a three-wire delta system
    whose loads, DERs and ports are all line to line (117 phase pairs). `options` go to
    [`neogrid_jax.from_opendss`][]."""
    return _packaged_circuit("ieee37", options)


def ieee123(**options) -> MultiphaseFeeder:
    """The IEEE 123-node test feeder, shipped with the package (278 nodes, 91 loads, seven
    regulators frozen at OpenDSS's taps). `options` go to [`neogrid_jax.from_opendss`][]."""
    return _packaged_circuit("ieee123", options)


def _source(c, index: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """The Vsource's terminal nodes and its admittance block there (from its Yprim)."""
    c.Vsources.First  # noqa: B018 - the property activates the first source
    e = c.ActiveCktElement
    bus = e.BusNames[0].split(".")[0].lower()
    n_cond = e.NumConductors
    nodes = list(e.NodeOrder)[:n_cond]
    yprim = np.asarray(e.Yprim).view(complex).reshape(2 * n_cond, 2 * n_cond)[:n_cond, :n_cond]
    return np.array([index[f"{bus}.{k}"] for k in nodes], dtype=np.int64), yprim


# ---- the circuit's own time series ------------------------------------------------------
