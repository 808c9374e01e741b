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
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .._checks import per_der
from .._errors import renamed
from .._profiles import Profiles
from .multiphase import (
    LOAD_MODELS,
    MultiphaseFeeder,
    _port_base,
    _ports,
    branch_sites,
    bus_tree,
    load_change,
    site_names,
)

OPENDSS_INSTALL = 'pip install "neogrid-jax[opendss]"'
CIRCUITS_DIR = Path(__file__).resolve().parents[1] / "circuits"
# The packaged IEEE test feeders: name -> (master file, what it is).
CIRCUITS = {
    "ieee13": ("13Bus/IEEE13Nodeckt.dss", "IEEE 13-node test feeder (4.16 kV, 41 nodes)"),
    "ieee34": ("34Bus/ieee34Mod1.dss", "IEEE 34-node test feeder (24.9 kV, 95 nodes)"),
    "ieee37": ("37Bus/ieee37.dss", "IEEE 37-node test feeder (4.8 kV three-wire delta, "
                                   "line-to-line loads and DERs, 117 ports)"),
    "ieee123": ("123Bus/IEEE123Master.dss", "IEEE 123-node test feeder (4.16 kV, 278 nodes)"),
}  # fmt: skip
# Circuit elements the importer understands; anything else with power is refused.
SUPPORTED = {"vsource", "line", "transformer", "capacitor", "load", "regcontrol", "reactor",
             "pvsystem", "generator",
             "linecode", "loadshape", "wiredata", "linegeometry", "linespacing", "xycurve",
             "energymeter", "monitor", "growthshape", "tshape", "spectrum"}  # fmt: skip


def _engine():
    try:
        from dss import DSS
    except ImportError as e:
        raise ImportError(f"OpenDSS circuits need `dss-python`: {OPENDSS_INSTALL}") from e
    return DSS


def _compile(dss, path: str) -> None:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"`path`: no OpenDSS circuit file at {path!r}.")
    dss.Text.Command = "clear"
    cwd = os.getcwd()  # OpenDSS's compile changes the process's working directory
    try:
        dss.Text.Command = f'compile "{os.path.abspath(path)}"'
    except Exception as e:  # the engine raises its own DSSException
        raise ValueError(f"`path`: OpenDSS could not compile {path!r}: {e}") from e
    finally:
        os.chdir(cwd)
    try:
        nodes = dss.ActiveCircuit.NumNodes
    except Exception:  # "There is no active circuit!"
        nodes = 0
    if nodes == 0:
        raise ValueError(f"`path`: {path!r} defines no circuit.")


def _solve(dss, what: str) -> None:
    """One OpenDSS solve; a failed or non-converged one is a `ValueError` naming `what`.

    dss-python raises error 485 when `MaxControlIter` is hit, while `Solution.Converged`
    would still read True: both are caught here.
    """
    c = dss.ActiveCircuit
    try:
        c.Solution.Solve()
    except Exception as e:  # DSSException, e.g. (#485) Max Control Iterations Exceeded
        raise ValueError(f"{what} failed in OpenDSS: {e}") from e
    if not c.Solution.Converged:
        raise ValueError(f"{what} did not converge in OpenDSS.")


def _check_elements(c) -> None:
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
    i = c.Vsources.First
    while i:
        names.append(c.Vsources.Name)
        enabled += bool(c.ActiveCktElement.Enabled)
        i = c.Vsources.Next
    if enabled != 1:
        raise ValueError(
            f"The circuit must have exactly one enabled Vsource (the substation); found "
            f"{enabled} of {names}."
        )
    ld = c.Loads
    i = ld.First
    while i:  # before any solve: OpenDSS itself may not solve a model it lacks data for
        if int(ld.Model) not in LOAD_MODELS:
            raise ValueError(
                f"Load {ld.Name!r} uses OpenDSS load model {int(ld.Model)}; supported: "
                + ", ".join(f"{k} ({v})" for k, v in LOAD_MODELS.items())
                + "."
            )
        i = ld.Next


def _freeze_taps(dss, taps) -> tuple[tuple[str, float], ...]:
    """Settle (or set) the regulator taps, then turn every control off."""
    c = dss.ActiveCircuit
    if isinstance(taps, str) and taps == "solve":
        _solve(dss, "`taps='solve'`: the control solve that settles the regulator taps "
                    "(give `taps=` explicitly)")  # fmt: skip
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
    i = r.First
    while i:
        tname = r.Transformer
        c.Transformers.Name = tname
        c.Transformers.Wdg = r.Winding
        out.append((tname.lower(), float(c.Transformers.Tap)))
        i = r.Next
    return tuple(out)


# OpenDSS length units (`Lines.Units`) in km; 0 ("none") is read as km.
_KM_PER_UNIT = {0: 1.0, 1: 1.609344, 2: 0.3048, 3: 1.0, 4: 1e-3, 5: 0.3048e-3,
                6: 0.0254e-3, 7: 1e-5, 8: 1e-6}  # fmt: skip


def _bus_distances(c) -> dict[str, float]:
    """Each bus's distance from the source (km) along lines (transformers, regulators and
    switches count zero length beyond their line's), by shortest path.

    OpenDSS's own `Bus.Distance` is only set inside an energy meter's zone, and most
    test circuits define no meter; this needs none.
    """

    lengths = {}
    i = c.Lines.First
    while i:
        lengths["line." + c.Lines.Name.lower()] = c.Lines.Length * _KM_PER_UNIT.get(
            c.Lines.Units, 1.0
        )
        i = c.Lines.Next
    adjacent: dict[str, list[tuple[str, float]]] = {}
    i = c.PDElements.First
    while i:
        name = c.PDElements.Name.lower()
        buses = {b.split(".")[0].lower() for b in c.ActiveCktElement.BusNames}
        for a in buses:
            for b in buses - {a}:
                adjacent.setdefault(a, []).append((b, lengths.get(name, 0.0)))
        i = c.PDElements.Next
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
    i = ld.First
    while i:
        e = c.ActiveCktElement
        model = int(ld.Model)
        if model not in LOAD_MODELS:
            raise ValueError(
                f"Load {ld.Name!r} uses OpenDSS load model {model}; supported: "
                + ", ".join(f"{k} ({v})" for k, v in LOAD_MODELS.items())
                + "."
            )
        bus = e.BusNames[0].split(".")[0].lower()
        nodes, nph, delta = list(e.NodeOrder), e.NumPhases, bool(ld.IsDelta)
        if delta:
            pairs = [(nodes[0], nodes[1])] if nph == 1 else [
                (nodes[k], nodes[(k + 1) % nph]) for k in range(nph)]  # fmt: skip
            v_base = ld.kV * 1e3
        else:
            neutral = nodes[nph] if len(nodes) > nph else 0
            pairs = [(a, neutral) for a in nodes[:nph]]
            v_base = ld.kV * 1e3 / (np.sqrt(3.0) if nph > 1 else 1.0)
        vlow = float(e.Properties("Vlowpu").Val or 0.5)
        s = (ld.kW + 1j * ld.kvar) * 1e3 / nph
        for a, b in pairs:
            rows.append((index[f"{bus}.{a}"], -1 if b == 0 else index[f"{bus}.{b}"], s, v_base,
                         model, ld.Vminpu, ld.Vmaxpu, vlow, ld.CVRwatts, ld.CVRvars, len(names)))  # fmt: skip
        names.append(ld.Name.lower())
        i = ld.Next
    if not rows:
        raise ValueError("The circuit has no loads.")
    cols = list(zip(*rows))
    return dict(load_a=np.array(cols[0]), load_b=np.array(cols[1]), load_s=np.array(cols[2]),
                load_vbase=np.array(cols[3]), load_model=tuple(int(x) for x in cols[4]),
                load_vmin=np.array(cols[5]), load_vmax=np.array(cols[6]),
                load_vlow=np.array(cols[7]), load_cvr=np.stack([cols[8], cols[9]], axis=1),
                load_element=np.array(cols[10]), load_names=tuple(names))  # fmt: skip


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
        i = coll.First
        while i:
            e = c.ActiveCktElement
            bus = e.BusNames[0].split(".")[0].lower()
            dss.Text.Command = f"? {kind}.{coll.Name}.conn"
            delta = dss.Text.Result.strip().lower().startswith(("d", "l"))
            phases = [k for k in list(e.NodeOrder)[: e.NumConductors] if k > 0]
            phases = list(dict.fromkeys(phases))[: e.NumPhases + (1 if delta else 0)]
            if delta:
                pairs = [(phases[0], phases[1])] if e.NumPhases == 1 else [
                    (phases[k], phases[(k + 1) % len(phases)]) for k in range(len(phases))]  # fmt: skip
            else:
                pairs = [(k, None) for k in phases[: e.NumPhases]]
            for pa, pb in pairs:
                a.append(index[f"{bus}.{pa}"])
                b.append(index[f"{bus}.{pb}"] if pb is not None else -1)
                cap.append(var_ratio * coll.kVArated / 1e3 / len(pairs))
                names.append(f"{kind}.{coll.Name.lower()}")
                kva.append(float(coll.kVArated) / len(pairs))
            i = coll.Next
    return (np.array(a, dtype=np.int64), np.array(b, dtype=np.int64), np.array(cap),
            tuple(names), tuple(kva))  # fmt: skip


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
        raise ValueError(f"`der` names unknown nodes {bad[:5]}: use 'bus.phase' (to ground) "
                         "or 'bus.phase.phase' (line to line), as in the feeder's node_names.")  # fmt: skip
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
    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    _check_elements(c)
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
        raise ValueError(f"`path`: buses {missing[:5]} have no voltage base: add `set "
                         "voltagebases=...` and `calcvoltagebases` to the circuit.")  # fmt: skip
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
        raise ValueError(f"`der` sites {empty[:5]} carry no load, so their default capacity "
                         f"(var_ratio x the kVA of their loads) is zero: give `q_hat`.")  # fmt: skip
    delta = bool(np.all(loads["load_b"] >= 0))
    port_a, port_b = _ports(order, delta, nodes, nodes_b)
    return MultiphaseFeeder(
        name=name or c.Name, node_names=tuple(order), v_base=jnp.asarray(base),
        distance=jnp.asarray(dist), y=jnp.asarray(y), i_source=jnp.asarray(y @ v0),
        v_noload=jnp.asarray(v0),
        **{k: (v if isinstance(v, tuple) else jnp.asarray(v)) for k, v in loads.items()},
        port_a=jnp.asarray(port_a), port_b=jnp.asarray(port_b),
        port_base=jnp.asarray(_port_base(base, v0, port_a, port_b)),
        port_names=site_names(order, port_a, port_b),
        der_nodes=jnp.asarray(nodes), der_b=jnp.asarray(nodes_b),
        der_port=jnp.asarray(branch_sites(nodes, nodes_b, port_a, port_b)),
        q_hat=jnp.asarray(cap), q_min=jnp.asarray(-cap), q_max=jnp.asarray(cap),
        der_names=names, taps=frozen, source_nodes=jnp.asarray(src_nodes),
        y_source=jnp.asarray(y_src), bus_tree=bus_tree(order, y, src_nodes),
        der_elements=elements, der_devices=devices,
    )  # fmt: skip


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


def _packaged(name: str, options: dict) -> MultiphaseFeeder:
    return from_opendss(circuit_path(name), **{"name": name, **options})


def ieee13(**options) -> MultiphaseFeeder:
    """The IEEE 13-node test feeder, shipped with the package (41 nodes, 15 loads, three
    regulators frozen at OpenDSS's taps; a DER at every node loads draw from, node to
    ground). `options` go to [`neogrid_jax.from_opendss`][] (`taps`, `der`, `q_hat`,
    `var_ratio`, `name`)."""
    return _packaged("ieee13", options)


def ieee34(**options) -> MultiphaseFeeder:
    """The IEEE 34-node test feeder (`ieee34Mod1.dss`: 95 nodes, two regulator banks), shipped
    with the package. `options` go to [`neogrid_jax.from_opendss`][]."""
    return _packaged("ieee34", options)


def ieee37(**options) -> MultiphaseFeeder:
    """The IEEE 37-node test feeder, shipped with the package: a three-wire delta system
    whose loads, DERs and ports are all line to line (117 phase pairs). `options` go to
    [`neogrid_jax.from_opendss`][]."""
    return _packaged("ieee37", options)


def ieee123(**options) -> MultiphaseFeeder:
    """The IEEE 123-node test feeder, shipped with the package (278 nodes, 91 loads, seven
    regulators frozen at OpenDSS's taps). `options` go to [`neogrid_jax.from_opendss`][]."""
    return _packaged("ieee123", options)


def _source(c, index: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """The Vsource's terminal nodes and its admittance block there (from its Yprim)."""
    c.Vsources.First  # noqa: B018 - the property activates the first source
    e = c.ActiveCktElement
    bus = e.BusNames[0].split(".")[0].lower()
    n_cond = e.NumConductors
    nodes = list(e.NodeOrder)[:n_cond]
    yprim = np.asarray(e.Yprim).view(complex).reshape(2 * n_cond, 2 * n_cond)[:n_cond, :n_cond]
    return np.array([index[f"{bus}.{k}"] for k in nodes], dtype=np.int64), yprim


def _scenario_circuit(path, taps):
    """The engine with `path` compiled, its regulator `taps` set and its PVSystems and
    Generators (DER sites: a scenario gives their output) disabled."""
    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    for name, tap in taps or ():
        dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    if c.PVSystems.Count or c.Generators.Count:
        dss.Text.Command = "batchedit pvsystem..* enabled=false"
        dss.Text.Command = "batchedit generator..* enabled=false"
    return dss


def opendss_voltages(path, *, taps=None, load_scale=None, der=None, der_p=None, der_q=None,
                     tol: float = 1e-12,
                     tolerance: float | None = None) -> tuple[list[str], np.ndarray]:  # fmt: skip
    """OpenDSS's own snap solution of the same scenario, for cross-checks and benchmarks.

    Compiles `path`, sets the regulator `taps` (`(name, tap)` pairs, e.g. a feeder's
    `taps`), turns controls off, disables PVSystems and Generators (DER sites here),
    scales each load's kW and kvar, adds each DER as a single-phase constant-power load
    with negative power (node to ground for `"bus.p"`, line to line for `"bus.p.q"`;
    Vminpu = Vlowpu = 0, Vmaxpu = 1e3, so it never reverts to an impedance), and solves
    to `tol` (OpenDSS's convergence tolerance on the voltage update, per unit; the power
    flows' `tol`). `tolerance` is the deprecated old name of `tol`.

    **Returns:**

    `(node_names, voltage)`: OpenDSS's node order and complex node voltages (V).
    """
    tol = renamed(tol, tolerance, "tolerance", "tol", 1e-12)
    dss = _scenario_circuit(path, taps)
    c = dss.ActiveCircuit
    dss.Text.Command = "set controlmode=off"
    dss.Text.Command = f"set tolerance={tol!r}"
    dss.Text.Command = "set maxiterations=500"
    if load_scale is not None:
        ld = c.Loads
        i, k = ld.First, 0
        while i:
            ld.kW, ld.kvar = ld.kW * float(load_scale[k]), ld.kvar * float(load_scale[k])
            i, k = ld.Next, k + 1
    for k, node in enumerate(der or ()):
        bus, *phases = node.split(".")
        c.SetActiveBus(bus)
        kv = float(c.ActiveBus.kVBase * (np.sqrt(3.0) if len(phases) == 2 else 1.0))
        conn = "delta" if len(phases) == 2 else "wye"
        dss.Text.Command = (
            f"new load.der_{k} bus1={node} phases=1 conn={conn} model=1 kv={kv!r} "
            f"kw={-1e3 * float(der_p[k])!r} kvar={-1e3 * float(der_q[k])!r} "
            "vminpu=0 vlowpu=0 vmaxpu=1000"
        )
    c.Solution.Solve()
    if not c.Solution.Converged:
        raise RuntimeError("OpenDSS did not converge.")
    return [n.lower() for n in c.YNodeOrder], np.asarray(c.YNodeVarray).view(complex)


def _run_setup(dss, setup: Sequence[str]) -> None:
    """Run OpenDSS commands (a `redirect` may change the working directory: restored)."""
    cwd = os.getcwd()
    try:
        for command in setup:
            dss.Text.Command = command
    except Exception as e:
        raise ValueError(f"`setup`: OpenDSS refused a command: {e}") from e
    finally:
        os.chdir(cwd)


class ControlRun(NamedTuple):
    """What OpenDSS's own control loop settled on (see [`opendss_control`][]).

    `node_names` and `v` (complex node voltages, V) in OpenDSS's node order per step;
    `kw`, `kvar` the named elements' output per step (generation positive, kW / kvar);
    `converged` per step, False where the power flow or the control loop did not settle
    (dss-python's error 485, "Max Control Iterations Exceeded", included); `iterations`
    the control iterations OpenDSS took per step; `message` the first error, if any.
    """

    node_names: list[str]
    v: np.ndarray
    kw: np.ndarray
    kvar: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    message: str


def opendss_control(path, setup: Sequence[str], *, read: Sequence[str],
                    steps: Sequence[Sequence[str]] = ((),), taps=(), tol: float = 1e-12,
                    max_control_iter: int = 1000) -> ControlRun:  # fmt: skip
    """Run a circuit through OpenDSS's own solution and control loop (`ControlMode=STATIC`).

    Compiles `path`, sets the regulator `taps` (`(name, tap)` pairs) and disables every
    `RegControl` (taps frozen), disables the circuit's own PVSystems and Generators (DER
    sites, whose output the setup re-creates), runs the `setup` commands (for example a
    `redirect` of an exported settings script), then for each step runs its commands and
    solves with OpenDSS's control loop, `MaxControlIter=max_control_iter`, its power flow
    to `tol` (per unit).

    **Arguments:**

    - `path`: the circuit's master file.
    - `setup`: OpenDSS commands run once, after the circuit.
    - `read`: full names of elements (`"pvsystem.x"`) whose output is read per step.
    - `steps`: per step, the commands that set it up (a one-step snapshot by default).
    - `taps`, `tol`, `max_control_iter`: as above.

    **Returns:**

    A [`ControlRun`][].
    """
    dss = _scenario_circuit(path, taps)
    c = dss.ActiveCircuit
    dss.Text.Command = "batchedit regcontrol..* enabled=false"
    dss.Text.Command = f"set tolerance={tol!r}"
    dss.Text.Command = "set maxiterations=500"
    _run_setup(dss, setup)
    dss.Text.Command = "set controlmode=static"
    dss.Text.Command = f"set maxcontroliter={int(max_control_iter)}"
    volts, kw, kvar, ok, iters, message = [], [], [], [], [], ""
    for commands in steps:
        for command in commands:
            dss.Text.Command = command
        try:
            c.Solution.Solve()
            good = bool(c.Solution.Converged)
        except Exception as e:  # DSSException (#485) when MaxControlIter is hit
            good, message = False, message or str(e)
        ok.append(good)
        iters.append(int(c.Solution.ControlIterations))
        volts.append(np.asarray(c.YNodeVarray).view(complex).copy())
        p_row, q_row = [], []
        for element in read:
            c.SetActiveElement(element)
            s = np.asarray(c.ActiveCktElement.Powers).reshape(-1, 2)
            p_row.append(-float(s[:, 0].sum()))
            q_row.append(-float(s[:, 1].sum()))
        kw.append(p_row)
        kvar.append(q_row)
    return ControlRun([n.lower() for n in c.YNodeOrder], np.array(volts), np.array(kw),
                      np.array(kvar), np.array(ok), np.array(iters), message)  # fmt: skip


# ---- the circuit's own time series ------------------------------------------------------

# Packaged circuits with a year: name -> (script redirected after the master, the PV shape
# of the DER sites that are not PVSystems).
CIRCUIT_YEARS = {"ieee123": ("123Bus/IEEE123Year.dss", "pvshape")}
PV_SHAPE = "pvshape"  # a circuit's load shape of this name is its DER sites' PV by default
YEAR_START = "2001-01-01T01:00"  # OpenDSS's hour 1 (a year of 8,760 hours has no date)
PMPP_PER_VAR = 1 / 0.44  # default PV rating per var of capacity (Category B, 0.44 var/VA)


def year_script(name: str) -> Path | None:
    """The packaged year script of circuit `name` (see `CIRCUIT_YEARS`), or `None`."""
    return CIRCUITS_DIR / CIRCUIT_YEARS[name][0] if name in CIRCUIT_YEARS else None


def circuit_has_year(path, setup: Sequence[str] = ()) -> bool:
    """Whether any load of the circuit (after `setup`) has a yearly or daily load shape."""
    dss = _engine()
    _compile(dss, path)
    _run_setup(dss, setup)
    ld = dss.ActiveCircuit.Loads
    i = ld.First
    while i:
        if ld.Yearly or ld.daily:
            return True
        i = ld.Next
    return False


def shape_at(mult: np.ndarray, interval_hours: float, hours: np.ndarray) -> np.ndarray:
    """A fixed-interval load shape's multiplier at simulation times `hours`, as OpenDSS
    reads it: point `round(hours / interval)` (1-based), wrapping around the shape."""
    n = len(mult)
    idx = np.rint(np.asarray(hours) / interval_hours).astype(np.int64) % n
    return np.asarray(mult)[np.where(idx == 0, n, idx) - 1]


def _shape(c, name: str, what: str, qmult: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """`(pmult, qmult, interval in hours)` of load shape `name` (`qmult=False`: a shape
    whose Qmult does not matter, such as a PVSystem's irradiance)."""
    ls = c.LoadShapes
    try:
        ls.Name = name
    except Exception:  # the engine's DSSException: no such load shape
        raise ValueError(f"{what} names load shape {name!r}, which the circuit does not "
                         "define.") from None  # fmt: skip
    if ls.Name.lower() != name.lower():
        raise ValueError(f"{what} names load shape {name!r}, which the circuit does not define.")
    if ls.UseActual:
        raise ValueError(f"Load shape {name!r} holds actual kW (UseActual=yes); only "
                         "multipliers are supported.")  # fmt: skip
    if not ls.HrInterval > 0:
        raise ValueError(f"Load shape {name!r} has a variable interval; only fixed-interval "
                         "shapes are supported.")  # fmt: skip
    p = np.asarray(ls.Pmult, float)
    q = np.asarray(ls.Qmult, float)
    if qmult and len(q) == len(p) and not np.array_equal(q, p):
        raise ValueError(f"Load shape {name!r} has a Qmult of its own; the library scales a "
                         "load's P and Q by one multiplier.")  # fmt: skip
    return p, p, float(ls.HrInterval)


def check_pmpp(feeder, pmpp_kw) -> np.ndarray:
    """Each DER site's PV rating (kW): `pmpp_kw` broadcast to the sites (default
    `q_hat / 0.44`); `ValueError` naming `pmpp_kw` unless finite, non-negative and of one
    value or one per site."""
    if pmpp_kw is None:
        return np.asarray(feeder.q_hat) * 1e3 * PMPP_PER_VAR
    try:
        pmpp = np.broadcast_to(np.asarray(pmpp_kw, float), (feeder.n_der,))
    except (ValueError, TypeError):
        raise ValueError(f"`pmpp_kw` must be one rating or one per DER site ({feeder.n_der}), "
                         f"got {pmpp_kw!r}.") from None  # fmt: skip
    if not np.all(np.isfinite(pmpp) & (pmpp >= 0)):
        raise ValueError(f"`pmpp_kw` must be finite and non-negative (kW), got {pmpp_kw!r}.")
    return pmpp


class PVElement(NamedTuple):
    """A circuit's own PVSystem, as its active power over a year needs it (kW, kVA, per
    unit of irradiance, percent, degrees C; shape and curve names, empty where unset)."""

    name: str
    pmpp: float
    irradiance: float
    pct_pmpp: float
    kva: float
    cutin: float
    cutout: float
    yearly: str
    daily: str
    tyearly: str
    tdaily: str
    temperature: float
    pt_curve: str
    eff_curve: str


def _prop(dss, element: str, prop: str) -> str:
    dss.Text.Command = f"? {element}.{prop}"
    return dss.Text.Result.strip()


def pv_elements(dss, names: Sequence[str]) -> dict[str, PVElement]:
    """The PVSystems `names` (`"pvsystem.x"`) of the compiled circuit, read for their year.

    **Raises:**

    `ValueError` for an element that is not a PVSystem (a Generator's output over a year is
    not read yet), one with an inverter efficiency curve (`EffCurve`: its per-unit power
    axis is the inverter's kVA, which the exported settings re-rate) or with a cut-in
    differing from its cut-out (a hysteresis whose state carries from step to step).
    """
    out = {}
    for name in dict.fromkeys(names):
        if not name.startswith("pvsystem."):
            raise ValueError(f"The DER site {name!r} is not a PVSystem: the yearly output of "
                             "Generators is not read yet; give `pv_shape`, a load shape their "
                             "output follows, or read the feeder with `der=` sites.")  # fmt: skip
        q = {k: _prop(dss, name, k) for k in (
            "Pmpp", "irradiance", "%Pmpp", "kVA", "%cutin", "%cutout", "yearly", "daily",
            "Tyearly", "Tdaily", "temperature", "P-TCurve", "EffCurve")}  # fmt: skip
        el = PVElement(name, float(q["Pmpp"]), float(q["irradiance"]), float(q["%Pmpp"]),
                       float(q["kVA"]), float(q["%cutin"]), float(q["%cutout"]),
                       *(q[k].lower() for k in ("yearly", "daily", "Tyearly", "Tdaily")),
                       float(q["temperature"]), q["P-TCurve"].lower(), q["EffCurve"].lower())  # fmt: skip
        if el.eff_curve not in ("", "none"):
            raise ValueError(f"{name} has an inverter efficiency curve (EffCurve={el.eff_curve}), "
                             "which is not supported yet: its axis is the inverter's kVA, which "
                             "the exported settings raise so that no var is curtailed.")  # fmt: skip
        if el.cutin != el.cutout:
            raise ValueError(f"{name} cuts in at {el.cutin:g} % and out at {el.cutout:g} % of its "
                             "kVA: a hysteresis is not supported; give both the same value.")  # fmt: skip
        out[name] = el
    return out


def read_pv_elements(path, setup: Sequence[str], names: Sequence[str]) -> dict[str, PVElement]:
    """`pv_elements` of the circuit at `path` after `setup` (the names that are
    PVSystems; other sites are left out)."""
    dss = _engine()
    _compile(dss, path)
    _run_setup(dss, setup)
    return pv_elements(dss, [n for n in names if n.startswith("pvsystem.")])


def xy_value(x: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """An OpenDSS XYCurve's value: linear between its points, and extrapolated linearly
    along its first and last segments beyond them."""
    x, y, at = np.asarray(x, float), np.asarray(y, float), np.asarray(at, float)
    if x.size == 1:
        return np.full(at.shape, y[0])
    k = np.clip(np.searchsorted(x, at, side="right") - 1, 0, x.size - 2)
    return y[k] + (y[k + 1] - y[k]) * (at - x[k]) / (x[k + 1] - x[k])


def _temperature(dss, name: str, hours: np.ndarray) -> np.ndarray:
    """TShape `name`'s temperature (degrees C) at simulation times `hours`."""
    values = np.array(_prop(dss, f"tshape.{name}", "temp").strip("[]()").replace(",", " ")
                      .split(), float)  # fmt: skip
    interval = float(_prop(dss, f"tshape.{name}", "interval"))
    if not (values.size and interval > 0):
        raise ValueError(f"TShape {name!r} is empty or has a variable interval; only "
                         "fixed-interval temperature shapes are supported.")  # fmt: skip
    return shape_at(values, interval, hours)


def pv_output(dss, el: PVElement, hours: np.ndarray) -> np.ndarray:
    """A PVSystem's active power (kW) at simulation times `hours`, as OpenDSS's PVSystem
    computes it in `yearly` mode without controls: panel power `irradiance x mult(t) x
    Pmpp x PT(T(t))` (the yearly irradiance shape, else the daily one, else 1; the
    temperature from `Tyearly`, else `Tdaily`, else `temperature`, through `P-TCurve` if
    set), zero below the cut-in (`%cutin` of kVA), at most `%Pmpp` of Pmpp and the kVA."""
    c = dss.ActiveCircuit
    shape = el.yearly or el.daily
    mult = np.ones(len(hours))
    if shape:
        m, _, interval = _shape(c, shape, f"{el.name}'s irradiance shape", qmult=False)
        mult = shape_at(m, interval, hours)
    factor = np.ones(len(hours))
    if el.pt_curve not in ("", "none"):
        t_shape = el.tyearly or el.tdaily
        temp = (_temperature(dss, t_shape, hours) if t_shape
                else np.full(len(hours), el.temperature))  # fmt: skip
        xy = c.XYCurves
        xy.Name = el.pt_curve
        factor = xy_value(np.asarray(xy.Xarray), np.asarray(xy.Yarray), temp)
    panel = el.irradiance * mult * el.pmpp * factor
    on = panel >= el.cutin / 100.0 * el.kva
    return np.where(on, np.minimum(np.minimum(panel, el.pmpp * el.pct_pmpp / 100.0), el.kva), 0.0)


def _year_axis(c, feeder) -> tuple[list, dict, int, float]:
    """The compiled circuit's year: each load's `(kind, shape)`, the shapes read, the
    number of steps and the step (hours), the finest interval of its yearly shapes."""
    names, kinds = [], []
    ld = c.Loads
    i = ld.First
    while i:
        yearly, daily = ld.Yearly, ld.daily
        names.append(ld.Name.lower())
        kinds.append(("yearly", yearly) if yearly else ("daily", daily) if daily else None)
        i = ld.Next
    missing = [n for n, k in zip(names, kinds) if k is None]
    if missing:
        raise ValueError(f"The circuit's loads {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                         "have no yearly or daily load shape, so the circuit has no year of its "
                         "own: give them shapes (`batchedit load..* yearly=...`), or use random "
                         "snapshots.")  # fmt: skip
    if list(names) != list(feeder.load_names):
        raise ValueError("`feeder` was not read from this circuit (its loads differ).")
    shapes = {}
    for kind, shape in kinds:
        if shape.lower() not in shapes:
            shapes[shape.lower()] = (kind, *_shape(c, shape, f"A load's {kind} shape"))
    yearly = [s for s in shapes.values() if s[0] == "yearly"]
    span = max(len(s[1]) * s[3] for s in (yearly or shapes.values()))
    step = min(s[3] for s in (yearly or shapes.values()))
    return kinds, shapes, int(round(span / step)), step


def year_length(path, feeder, *, setup: Sequence[str] = ()) -> tuple[int, int]:
    """`(steps, step_seconds)` of the circuit's own year (as
    [`neogrid_jax.profiles_from_opendss`][] reads it)."""
    dss = _engine()
    _compile(dss, path)
    _run_setup(dss, setup)
    _, _, n_t, step = _year_axis(dss.ActiveCircuit, feeder)
    return n_t, int(round(step * 3600))


def opendss_year(path, feeder, *, setup: Sequence[str] = (), pv_shape: str | None = None,
                 pmpp_kw: np.ndarray | None = None) -> dict:  # fmt: skip
    """The circuit's own time series (see [`neogrid_jax.profiles_from_opendss`][]):
    `load_scale` `(T, L)`, `der_p` `(T, d)` (MW) and `step_seconds`."""
    dss = _engine()
    _compile(dss, path)
    c = dss.ActiveCircuit
    _run_setup(dss, setup)
    kinds, shapes, n_t, step = _year_axis(c, feeder)
    hours = (np.arange(n_t) + 1) * step  # OpenDSS's time after each step's increment
    sampled = {k: shape_at(s[1], s[3], hours) for k, s in shapes.items()}
    scale = np.stack([sampled[s.lower()] for _, s in kinds], axis=1)
    der_p = np.zeros((n_t, feeder.n_der))
    elements = list(feeder.der_elements) or [""] * feeder.n_der
    own = np.array([e.startswith("pvsystem.") for e in elements], bool)
    if own.any() and pv_shape is None:  # the sites are the circuit's own PVSystems
        pv = pv_elements(dss, elements)
        sites = {e: elements.count(e) for e in pv}
        for k in np.nonzero(own)[0]:
            e = elements[k]
            der_p[:, k] = pv_output(dss, pv[e], hours) / sites[e] / 1e3
        return dict(load_scale=scale, der_p=der_p, step_seconds=int(round(step * 3600)))
    if pv_shape is None and (c.PVSystems.Count or c.Generators.Count):
        raise ValueError("The circuit's own PVSystems or Generators are not this feeder's DER "
                         "sites (read with `der=`) or are Generators, whose yearly output is "
                         "not read yet: give `pv_shape`, a load shape the DER sites' PV "
                         "follows.")  # fmt: skip
    if pv_shape is None and any(n.lower() == PV_SHAPE for n in c.LoadShapes.AllNames):
        pv_shape = PV_SHAPE
    if pv_shape is not None:
        mult, _, interval = _shape(c, pv_shape, "`pv_shape`")
        rating = np.broadcast_to(np.asarray(pmpp_kw, float), (feeder.n_der,))
        der_p = shape_at(mult, interval, hours)[:, None] * rating[None, :] / 1e3
    return dict(load_scale=scale, der_p=der_p, step_seconds=int(round(step * 3600)))


def profiles_from_opendss(feeder: MultiphaseFeeder, path: str | os.PathLike | None = None, *,
                          setup: Sequence[str] | None = None, pv_shape: str | None = None,
                          pmpp_kw: float | Sequence[float] | None = None) -> Profiles:  # fmt: skip
    """A circuit's own year: its loads' yearly (or daily) load shapes and its DERs' PV.

    Each load element follows its `yearly` shape (or, without one, its `daily` shape), in
    the circuit's own time step (the finest interval of the yearly shapes), sampled as
    OpenDSS samples it in `yearly` mode: step `k` is OpenDSS's time `(k + 1)` steps, point
    `round(t / interval)` of a shape, wrapping around (a daily shape repeats every day).
    DER sites on load nodes produce `pmpp_kw x pv_shape(t)`; sites on the circuit's own
    PVSystems (`feeder.der_elements`, without `pv_shape`) produce each element's output
    in OpenDSS's `yearly` mode, split evenly over its phases (`pv_output`: its
    irradiance shape, temperature derating through `P-TCurve`, cut-in, `%Pmpp` and kVA).

    **Arguments:**

    - `feeder`: the feeder read from the circuit.
    - `path`: the circuit's master file (default: the packaged circuit of `feeder.name`).
    - `setup`: OpenDSS commands run after the circuit, before the shapes are read
        (default, for the packaged IEEE 123: `redirect IEEE123Year.dss`, which gives every
        load `PaperLoadShape.txt` and defines `PVShape.dss`).
    - `pv_shape`: the load shape the DER sites' PV follows (default: the circuit's own
        PVSystems' shapes where they are the sites; else the circuit's load shape named
        `pvshape` if it defines one, as IEEE 123's `PVShape.dss` does; otherwise no PV).
    - `pmpp_kw`: each DER's PV rating under `pv_shape` (kW; default `q_hat / 0.44`).

    **Returns:**

    A [`neogrid_jax.Profiles`][] with `load_scale` `(T, L)` (each load element's
    multiplier per step), `der_p` `(T, d)` (each DER's PV, MW) and `p`, `q` the per-port
    net loads at nominal voltage: the
    elements' change `(scale - 1) S0` at the ports they draw from, minus each DER's PV at
    its port (what a surrogate sees; the exact power flow and closed loop, given
    `load_scale`, scale the elements with their own models instead). Steps run from
    `2001-01-01T01:00` (OpenDSS's hour 1).

    **Raises:**

    `ValueError` for a circuit whose loads have no yearly or daily shape, a shape the
    circuit does not define, one with actual kW, a variable interval or a Qmult of its
    own, a feeder not read from this circuit, and, without `pv_shape`, DER sites on
    Generators or on PVSystems with an `EffCurve` or a cut-in other than their cut-out, or
    PVSystems of the circuit's that are not the feeder's sites (read with `der=`);
    `ImportError` without `dss-python`.
    """
    if not isinstance(feeder, MultiphaseFeeder):
        raise ValueError(f"`feeder` must be a MultiphaseFeeder read from OpenDSS, got "
                         f"{type(feeder).__name__}.")  # fmt: skip
    if path is None:
        if feeder.name not in CIRCUITS:
            raise ValueError(f"`path`: give the circuit file of feeder {feeder.name!r}.")
        path = circuit_path(feeder.name)
    packaged = feeder.name in CIRCUIT_YEARS and Path(path) == circuit_path(feeder.name)
    if setup is None:
        setup = [f'redirect "{year_script(feeder.name)}"'] if packaged else []
    if pv_shape is None and packaged:
        pv_shape = CIRCUIT_YEARS[feeder.name][1]
    pmpp = check_pmpp(feeder, pmpp_kw)
    year = opendss_year(path, feeder, setup=setup, pv_shape=pv_shape, pmpp_kw=pmpp)
    scale = year["load_scale"]
    change = np.asarray(load_change(feeder, jnp.asarray(scale)))  # (scale - 1) S0 per port
    p, q = change.real.copy(), change.imag.copy()
    np.add.at(p.T, np.asarray(feeder.der_port), -year["der_p"].T)
    return Profiles(jnp.asarray(p), jnp.asarray(q), jnp.arange(scale.shape[0]),
                    year["step_seconds"], YEAR_START, feeder.name, feeder.fingerprint(),
                    jnp.asarray(scale), der_p=jnp.asarray(year["der_p"]))  # fmt: skip
