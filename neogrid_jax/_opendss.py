"""Unbalanced multiphase feeders read from OpenDSS circuits (through `dss-python`).

`from_opendss(path)` compiles a circuit in the DSS C-API engine and reads what the exact
unbalanced power flow needs: the network admittance matrix with every load disabled (lines,
transformers with their taps, capacitors and the source's impedance, in OpenDSS's own node
order), the source's Norton current, and each load's branches with OpenDSS's own load
model. Regulator taps are frozen where OpenDSS's control solve settles them (or at given
values). Nothing else of OpenDSS runs afterwards.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float, Int

from ._io import fields_digest

OPENDSS_INSTALL = 'pip install "neogrid-jax[opendss]"'
CIRCUITS_DIR = Path(__file__).resolve().parent / "circuits"
# The packaged IEEE test feeders: name -> (master file, what it is).
CIRCUITS = {
    "ieee13": ("13Bus/IEEE13Nodeckt.dss", "IEEE 13-node test feeder (4.16 kV, 41 nodes)"),
    "ieee34": ("34Bus/ieee34Mod1.dss", "IEEE 34-node test feeder (24.9 kV, 95 nodes)"),
    "ieee37": ("37Bus/ieee37.dss", "IEEE 37-node test feeder (4.8 kV three-wire delta, "
                                   "line-to-line loads and DERs, 117 ports)"),
    "ieee123": ("123Bus/IEEE123Master.dss", "IEEE 123-node test feeder (4.16 kV, 278 nodes)"),
}  # fmt: skip
# OpenDSS load models the power flow implements (Load.pas: DoConstantPQLoad, ...).
LOAD_MODELS = {1: "constant PQ", 2: "constant Z", 4: "CVR (exponential P and Q)", 5: "constant |I|"}
# Circuit elements the importer understands; anything else with power is refused.
SUPPORTED = {"vsource", "line", "transformer", "capacitor", "load", "regcontrol", "reactor",
             "pvsystem", "generator",
             "linecode", "loadshape", "wiredata", "linegeometry", "linespacing", "xycurve",
             "energymeter", "monitor", "growthshape", "tshape", "spectrum"}  # fmt: skip


class MultiphaseFeeder(eqx.Module):
    """An unbalanced multiphase feeder: every node (bus.phase) is an unknown.

    Units: volts, amperes and siemens inside; powers at the public boundary in MW / MVAr
    (per load branch, per DER and per port), voltages reported in per unit.

    **Fields:**

    - `name`; `node_names` (`"bus.phase"`, OpenDSS's `YNodeOrder`); `v_base` (each node's
        nominal line-to-neutral voltage, V); `distance` (km from the source, for plots).
    - `y`: the network admittance matrix with loads disabled (S), including the source's
        series impedance to its EMF; `i_source`: the source's Norton current (A), so the
        network equations read `y v = i_source + i_loads(v) + i_der(v)`;
        `v_noload`: the voltages with every load off.
    - Load branches (one per phase of every load; index `m`): `load_a`, `load_b` (the two
        nodes; `-1` for ground), `load_s` (nominal W + j var of the branch), `load_vbase`
        (the branch's base voltage, V), `load_model` (OpenDSS model 1, 2, 4 or 5; static),
        `load_vmin`, `load_vmax`, `load_vlow` (per unit), `load_cvr` (CVR exponents for P
        and Q), `load_element` (which load element: per-load scalings act on these),
        `load_names` (the elements').
    - Ports (index `k`): where the per-port vectors of the surrogates, rules, datasets and
        metrics live, each a pair of nodes whose voltage difference is the port's voltage:
        `port_a`, `port_b` (`-1` for ground), `port_base` (the port's nominal voltage, V:
        line to neutral to ground, line to line between two phases), `port_names`
        (`"bus.p"` or `"bus.p.q"`). On a grounded feeder the ports are the nodes, to
        ground; on a three-wire delta feeder (every load line to line, as IEEE 37) they
        are the phase pairs of every bus; a DER site that is neither is a port too.
    - DER sites (single-phase inverters): `der_nodes` and `der_b` (the second node of a
        line-to-line inverter, `-1` for node to ground), `der_port` (the site's port),
        `q_hat`, `q_min`, `q_max` (MVAr), `der_names` (`"bus.p"` to ground, `"bus.p.q"`
        line to line).
    - `taps`: the frozen regulator taps `(transformer, tap)`.
    - `source_nodes`, `y_source`: the source bus's nodes and the source's own admittance
        there (its series impedance to the EMF), so that `replicate` can copy the network
        behind it.
    - `bus_tree`: the buses in breadth-first order from the source, `(slot, parent,
        levels)` (static), or `None` if the buses do not form a tree (then only the dense
        power flow applies).
    """

    name: str = eqx.field(static=True)
    node_names: tuple[str, ...] = eqx.field(static=True)
    v_base: Float[Array, " n"]
    distance: Float[Array, " n"]
    y: Complex[Array, "n n"]
    i_source: Complex[Array, " n"]
    v_noload: Complex[Array, " n"]
    load_a: Int[Array, " m"]
    load_b: Int[Array, " m"]
    load_s: Complex[Array, " m"]
    load_vbase: Float[Array, " m"]
    load_model: tuple[int, ...] = eqx.field(static=True)
    load_vmin: Float[Array, " m"]
    load_vmax: Float[Array, " m"]
    load_vlow: Float[Array, " m"]
    load_cvr: Float[Array, "m 2"]
    load_element: Int[Array, " m"]
    load_names: tuple[str, ...] = eqx.field(static=True)
    port_a: Int[Array, " k"]
    port_b: Int[Array, " k"]
    port_base: Float[Array, " k"]
    port_names: tuple[str, ...] = eqx.field(static=True)
    der_nodes: Int[Array, " d"]
    der_b: Int[Array, " d"]
    der_port: Int[Array, " d"]
    q_hat: Float[Array, " d"]
    q_min: Float[Array, " d"]
    q_max: Float[Array, " d"]
    der_names: tuple[str, ...] = eqx.field(static=True)
    taps: tuple[tuple[str, float], ...] = eqx.field(static=True)
    source_nodes: Int[Array, " s"]
    y_source: Complex[Array, "s s"]
    bus_tree: tuple | None = eqx.field(static=True, default=None)

    @property
    def n_node(self) -> int:
        return len(self.node_names)

    @property
    def n_load(self) -> int:
        return len(self.load_names)

    @property
    def n_der(self) -> int:
        return len(self.der_names)

    @property
    def n_port(self) -> int:
        return len(self.port_names)

    def summary(self) -> str:
        s = np.asarray(self.load_s)
        n_ll = int(np.sum(np.asarray(self.port_b) >= 0))
        ports = f", {n_ll} of {self.n_port} ports line to line" if n_ll else ""
        return (f"Multiphase feeder {self.name!r}: {self.n_node} nodes{ports}, {self.n_load} loads "
                f"({s.size} branches, {s.real.sum() / 1e6:.3g} MW / {s.imag.sum() / 1e6:.3g} "
                f"MVAr), {self.n_der} DERs, {len(self.taps)} frozen regulator taps")  # fmt: skip

    @property
    def port_phases(self) -> tuple[str, ...]:
        """Each port's phases: `"a"`, `"b"`, `"c"` to ground, `"ab"`, `"bc"`, `"ca"` between
        two phases (for per-phase plots)."""
        letters = {"1": "a", "2": "b", "3": "c"}
        return tuple("".join(letters.get(x, x) for x in name.split("#")[0].split(".")[1:])
                     for name in self.port_names)  # fmt: skip

    @property
    def port_distance(self) -> np.ndarray:
        """Each port's distance from the source (km): its first node's."""
        return np.asarray(self.distance)[np.asarray(self.port_a)]

    # The per-bus pipeline (datasets, surrogates, VVO, VVC) reads these names.
    @property
    def n_bus(self) -> int:
        """Number of ports (the surrogates' and rules' per-port vectors)."""
        return self.n_port

    @property
    def der_buses(self) -> Int[Array, " d"]:
        """The DERs' ports (the name the single-phase code uses)."""
        return self.der_port

    @property
    def bus_names(self) -> tuple[str, ...]:
        return self.port_names

    @property
    def X(self) -> Float[Array, "k k"]:
        """Sensitivity of the port voltages |v| (p.u.) to per-port reactive net load
        (MVAr), from [`neogrid_jax.MultiphaseLinear`][]."""
        from ._multiphase import linear_model_3ph

        return linear_model_3ph(self)[2]

    def fingerprint(self) -> str:
        """A short hash of every field of the feeder (network, loads and their laws, bases,
        ports, DERs, taps, tree)."""
        return fields_digest(self)[:16]

    def node_index(self, names: Sequence[str]) -> np.ndarray:
        """Indices of nodes named `"bus.phase"` (case-insensitive)."""
        pos = {n: i for i, n in enumerate(self.node_names)}
        missing = [n for n in names if str(n).lower() not in pos]
        if missing:
            raise ValueError(f"Unknown nodes {missing[:5]}; nodes are named like "
                             f"{self.node_names[:3]}.")  # fmt: skip
        return np.array([pos[str(n).lower()] for n in names], dtype=np.int64)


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
    import heapq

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


def branch_sites(load_a, load_b, site_a, site_b) -> np.ndarray:
    """For every load branch, the site (port or DER site) it draws from: the site across
    the same two nodes (either order) if there is one, else the site from its first node
    to ground; `-1` if neither exists.
    """
    pair = {}
    for k, (a, b) in enumerate(zip(np.asarray(site_a).tolist(), np.asarray(site_b).tolist())):
        pair.setdefault((a, b), k)
        if b >= 0:
            pair.setdefault((b, a), k)
    return np.array([pair.get((a, b), pair.get((a, -1), -1))
                     for a, b in zip(np.asarray(load_a).tolist(), np.asarray(load_b).tolist())],
                    dtype=np.int64)  # fmt: skip


def _site_capacity(loads: dict, a, b, q_ratio: float) -> np.ndarray:
    """`q_ratio x` the apparent power (MVA) of the load branches on each site."""
    which = branch_sites(loads["load_a"], loads["load_b"], a, b)
    cap = np.zeros(len(a))
    keep = which >= 0
    np.add.at(cap, which[keep], np.abs(loads["load_s"][keep]) / 1e6)
    return q_ratio * cap


def _port_base(v_base, v0, a, b) -> np.ndarray:
    """The nominal voltage of each port (V): the node's base to ground; between two phases
    the base times `|u_a - u_b|`, `u` unit phasors at the no-load angles rounded to 30
    degrees (sqrt 3 for two phases of a three-phase bus, 2 for the halves of a split-phase
    secondary)."""
    a, b = np.asarray(a), np.asarray(b)
    step = np.pi / 6
    unit = np.exp(1j * step * np.round(np.angle(v0) / step))
    ratio = np.where(b >= 0, np.abs(unit[a] - unit[np.maximum(b, 0)]), 1.0)
    return np.asarray(v_base)[a] * ratio


def _ports(order, delta: bool, der_a, der_b):
    """`(a, b)` of the ports: every node to ground on a grounded feeder; on a three-wire
    delta feeder the phase pairs (1-2, 2-3, 3-1, or the one pair of a two-phase bus) of
    every bus; then every DER site that is not a port yet."""
    if delta:
        phases: dict[str, list[tuple[int, int]]] = {}
        for k, node in enumerate(order):
            bus, _, ph = node.rpartition(".")
            if ph in ("1", "2", "3"):
                phases.setdefault(bus, []).append((int(ph), k))
        pairs = []
        for nodes in phases.values():
            idx = [k for _, k in sorted(nodes)]
            if len(idx) == 3:
                pairs += [(idx[0], idx[1]), (idx[1], idx[2]), (idx[2], idx[0])]
            elif len(idx) == 2:
                pairs.append((idx[0], idx[1]))
    else:
        pairs = [(k, -1) for k in range(len(order))]
    known = {frozenset((a, b)) if b >= 0 else (a, -1) for a, b in pairs}
    for a, b in zip(np.asarray(der_a).tolist(), np.asarray(der_b).tolist()):
        key = frozenset((a, b)) if b >= 0 else (a, -1)
        if key not in known:
            known.add(key)
            pairs.append((a, b))
    a, b = (np.array(x, dtype=np.int64) for x in zip(*pairs))
    return a, b


def site_names(order, a, b) -> tuple[str, ...]:
    """`"bus.p"` to ground, `"bus.p.q"` between two phases of a bus."""
    return tuple(order[i] + (f".{order[j].split('.')[-1]}" if j >= 0 else "")
                 for i, j in zip(np.asarray(a).tolist(), np.asarray(b).tolist()))  # fmt: skip


def _generator_sites(dss, index: dict[str, int], q_ratio: float):
    """`(a, b, q_hat, names)` of the circuit's PVSystem and Generator elements as DER sites:
    a wye element gives one node-to-ground site per phase, a delta one a line-to-line site
    per phase pair, each with `q_hat = q_ratio x` its share of the element's kVA."""
    c = dss.ActiveCircuit
    a, b, cap, names = [], [], [], []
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
                cap.append(q_ratio * coll.kVArated / 1e3 / len(pairs))
                names.append(f"{kind}.{coll.Name.lower()}")
            i = coll.Next
    return (np.array(a, dtype=np.int64), np.array(b, dtype=np.int64), np.array(cap),
            tuple(names))  # fmt: skip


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
    q_ratio: float = 0.44,
    name: str | None = None,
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
    - `q_hat`: var capacity per DER (MVAr; a scalar or one per site). Default `q_ratio x`
        the element's kVA share (PVSystem `kVA`, Generator `kVA`), or, for sites on loads
        (the default sites or those named in `der`), the apparent power of the load
        branches on the site. VVO limits are `[-q_hat, +q_hat]`.
    - `q_ratio`: see `q_hat` (0.44, IEEE 1547 Category B relative to the load).
    - `name`: a label (default: the circuit's name).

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
    if not (isinstance(q_ratio, int | float) and np.isfinite(q_ratio) and q_ratio >= 0):
        raise ValueError(f"`q_ratio` must be a non-negative number, got {q_ratio!r}.")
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
    generators = _generator_sites(dss, index, q_ratio)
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
    if der is None and generators[0].size:
        nodes, nodes_b, cap = generators[:3]
    else:
        nodes, nodes_b = _default_ders(loads) if der is None else _der_sites(der, order)
        cap = _site_capacity(loads, nodes, nodes_b, q_ratio)
    names = site_names(order, nodes, nodes_b)
    if q_hat is not None:
        cap = _per_site(q_hat, nodes.size)
    elif np.any(cap <= 0) and der is not None:
        empty = [n for n, x in zip(names, cap) if x <= 0]
        raise ValueError(f"`der` sites {empty[:5]} carry no load, so their default capacity "
                         f"(q_ratio x the kVA of their loads) is zero: give `q_hat`.")  # fmt: skip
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
    )  # fmt: skip


def _per_site(q_hat, n: int) -> np.ndarray:
    """`q_hat` as one finite non-negative value per DER site; `ValueError` otherwise."""
    try:
        qh = np.asarray(q_hat, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"`q_hat` must be a number or one number per DER site, got "
                         f"{q_hat!r}.") from None  # fmt: skip
    if qh.ndim > 1 or (qh.ndim == 1 and qh.size != n):
        raise ValueError(f"`q_hat` must be a scalar or one value per DER site ({n}); got "
                         f"shape {qh.shape}.")  # fmt: skip
    qh = np.broadcast_to(qh, (n,)).copy()
    if not np.all(np.isfinite(qh)) or np.any(qh < 0):
        raise ValueError(f"`q_hat` must be finite and non-negative, got {qh.tolist()[:5]}.")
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
    `q_ratio`, `name`)."""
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


def _bus_key(node: str) -> str:
    base, _, copy = node.partition("#")
    return base.split(".")[0] + (f"#{copy}" if copy else "")


STIFF_RATIO = 1e3
COND_MAX = 1e6


def _bfs_parents(n: int, edges, root: int) -> list[int]:
    adj = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    parent, frontier = {root: -1}, [root]
    while frontier:
        nxt = []
        for b in frontier:
            for c in adj[b]:
                if c not in parent:
                    parent[c] = b
                    nxt.append(c)
        frontier = nxt
    return [parent.get(b, -1) for b in range(n)]


def bus_tree(node_names, y, source_nodes):
    """`(slot, parent, levels)`: the tree of buses the block-LU power flow eliminates.

    Buses (up to 3 nodes each) joined by a near-zero impedance (a switch: an admittance
    more than `STIFF_RATIO` times the median branch's) are merged into one block, so that
    no pivot divides by a switch's admittance (a million siemens against tens would cost
    six digits), and so is a bus whose own block is near singular (condition number over
    `COND_MAX`: an ungrounded delta secondary) with its parent; the source's bus stays
    alone (it is eliminated last). The blocks come in breadth-first order from the source: `slot[b]` their nodes
    (padded with -1), each block's parent (-1 for the source's) and the offsets of each
    depth level. `None` if the buses do not form a tree.
    """
    keys = [_bus_key(n) for n in node_names]
    buses = list(dict.fromkeys(keys))
    pos = {b: i for i, b in enumerate(buses)}
    members = [[] for _ in buses]
    for node, key in enumerate(keys):
        members[pos[key]].append(node)
    if max(len(m) for m in members) > 3:
        return None
    bus_of = np.array([pos[k] for k in keys])
    ya = np.abs(np.asarray(y))
    nz = np.argwhere(ya > 0)
    weight: dict[tuple[int, int], float] = {}
    for i, j in nz:
        a, b = int(bus_of[i]), int(bus_of[j])
        if a != b:
            e = (min(a, b), max(a, b))
            weight[e] = max(weight.get(e, 0.0), float(ya[i, j]))
    if len(weight) != len(buses) - 1:
        return None
    # Merge the buses a switch joins (union-find over the stiff edges).
    group = list(range(len(buses)))

    def find(b):
        while group[b] != b:
            group[b] = group[group[b]]
            b = group[b]
        return b

    source = int(bus_of[int(np.asarray(source_nodes)[0])])
    cut = STIFF_RATIO * float(np.median(list(weight.values()))) if weight else np.inf
    up = _bfs_parents(len(buses), weight, source)

    def merge(child, parent):  # never into the source's block: it stays one bus wide
        if find(parent) != find(source) and find(child) != find(source):
            group[find(child)] = find(parent)

    for (a, b), w in weight.items():
        if w > cut:
            merge(*((a, b) if up[a] == b else (b, a)))
    # A bus whose own block is near singular (an ungrounded delta secondary: its
    # zero-sequence voltage hangs on line capacitance alone) joins its parent's block.
    for b in range(len(buses)):
        idx = members[b]
        if up[b] >= 0 and np.linalg.cond(np.asarray(y)[np.ix_(idx, idx)]) > COND_MAX:
            merge(b, up[b])
    roots = sorted({find(b) for b in range(len(buses))})
    gpos = {r: k for k, r in enumerate(roots)}
    gmembers = [[] for _ in roots]
    for b in range(len(buses)):
        gmembers[gpos[find(b)]] += members[b]
    adj = [set() for _ in roots]
    for a, b in weight:
        ga, gb = gpos[find(a)], gpos[find(b)]
        if ga != gb:
            adj[ga].add(gb)
            adj[gb].add(ga)
    root = gpos[find(source)]
    parent = {root: -1}
    order, levels, frontier = [], [0], [root]
    while frontier:
        order += frontier
        levels.append(len(order))
        nxt = []
        for g in frontier:
            for c in sorted(adj[g]):
                if c not in parent:
                    parent[c] = g
                    nxt.append(c)
        frontier = nxt
    if len(order) != len(roots):
        return None
    rank = {g: k for k, g in enumerate(order)}
    width = max(len(m) for m in gmembers)
    slot = -np.ones((len(order), width), dtype=np.int64)
    for k, g in enumerate(order):
        slot[k, : len(gmembers[g])] = sorted(gmembers[g])
    par = np.array([rank[parent[g]] if parent[g] >= 0 else -1 for g in order])
    return (tuple(map(tuple, slot.tolist())), tuple(par.tolist()), tuple(levels))


def _source(c, index: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """The Vsource's terminal nodes and its admittance block there (from its Yprim)."""
    c.Vsources.First  # noqa: B018 - the property activates the first source
    e = c.ActiveCktElement
    bus = e.BusNames[0].split(".")[0].lower()
    n_cond = e.NumConductors
    nodes = list(e.NodeOrder)[:n_cond]
    yprim = np.asarray(e.Yprim).view(complex).reshape(2 * n_cond, 2 * n_cond)[:n_cond, :n_cond]
    return np.array([index[f"{bus}.{k}"] for k in nodes], dtype=np.int64), yprim


def replicate(feeder: MultiphaseFeeder, copies: int) -> MultiphaseFeeder:
    """`copies` copies of the network behind the source bus, all fed by one source.

    The source is made `copies` times stiffer (its admittance and Norton current scale),
    so that each copy sees the voltages of the original: a way to grow a feeder to
    thousands of nodes with known answers, for the cost of the power flow against size.
    """
    if int(copies) != copies or copies < 1:
        raise ValueError(f"`copies` must be a positive integer, got {copies}.")
    n = feeder.n_node
    src = np.asarray(feeder.source_nodes)
    rest = np.setdiff1d(np.arange(n), src)
    y = np.asarray(feeder.y)
    ns, nr = src.size, rest.size
    big = np.zeros((ns + copies * nr,) * 2, dtype=complex)
    big[:ns, :ns] = copies * y[np.ix_(src, src)]
    new = np.empty((copies, n), dtype=np.int64)  # old node -> new node, per copy
    for k in range(copies):
        new[k, src] = np.arange(ns)
        new[k, rest] = ns + k * nr + np.arange(nr)
        sl = ns + k * nr + np.arange(nr)
        big[np.ix_(sl, sl)] = y[np.ix_(rest, rest)]
        big[np.ix_(np.arange(ns), sl)] = y[np.ix_(src, rest)]
        big[np.ix_(sl, np.arange(ns))] = y[np.ix_(rest, src)]
    names = [feeder.node_names[i] for i in src] + [
        f"{feeder.node_names[i]}#{k}" for k in range(copies) for i in rest]  # fmt: skip
    at = lambda k, idx: np.where(np.asarray(idx) >= 0, new[k, np.maximum(np.asarray(idx), 0)], -1)  # noqa: E731
    cat = lambda f: np.concatenate([np.asarray(f)] * copies)  # noqa: E731
    v0 = np.zeros(big.shape[0], complex)
    i_src = np.zeros(big.shape[0], complex)
    for k in range(copies):
        v0[new[k]] = np.asarray(feeder.v_noload)
    i_src[:ns] = copies * np.asarray(feeder.i_source)[src]
    base = np.zeros(big.shape[0])
    dist = np.zeros(big.shape[0])
    for k in range(copies):
        base[new[k]] = np.asarray(feeder.v_base)
        dist[new[k]] = np.asarray(feeder.distance)
    L = feeder.n_load
    # Ports: those on source nodes alone are shared, the others copied with their network.
    pa, pb = np.asarray(feeder.port_a), np.asarray(feeder.port_b)
    on_source = np.isin(pa, src) & ((pb < 0) | np.isin(pb, src))
    shared, copied = np.nonzero(on_source)[0], np.nonzero(~on_source)[0]
    port_of = np.empty((copies, feeder.n_port), dtype=np.int64)  # old port -> new, per copy
    port_of[:, shared] = np.arange(shared.size)
    for k in range(copies):
        port_of[k, copied] = shared.size + k * copied.size + np.arange(copied.size)
    order = [(0, i) for i in shared] + [(k, i) for k in range(copies) for i in copied]
    port_names = [feeder.port_names[i] + (f"#{k}" if on_source[i] == 0 else "")
                  for k, i in order]  # fmt: skip
    return MultiphaseFeeder(
        name=f"{feeder.name} x{copies}", node_names=tuple(names), v_base=jnp.asarray(base),
        distance=jnp.asarray(dist), y=jnp.asarray(big), i_source=jnp.asarray(i_src),
        v_noload=jnp.asarray(v0),
        load_a=jnp.asarray(np.concatenate([at(k, feeder.load_a) for k in range(copies)])),
        load_b=jnp.asarray(np.concatenate([at(k, feeder.load_b) for k in range(copies)])),
        load_s=jnp.asarray(cat(feeder.load_s)), load_vbase=jnp.asarray(cat(feeder.load_vbase)),
        load_model=tuple(feeder.load_model) * copies, load_vmin=jnp.asarray(cat(feeder.load_vmin)),
        load_vmax=jnp.asarray(cat(feeder.load_vmax)), load_vlow=jnp.asarray(cat(feeder.load_vlow)),
        load_cvr=jnp.asarray(np.concatenate([np.asarray(feeder.load_cvr)] * copies)),
        load_element=jnp.asarray(np.concatenate(
            [np.asarray(feeder.load_element) + k * L for k in range(copies)])),
        load_names=tuple(f"{n}#{k}" for k in range(copies) for n in feeder.load_names),
        port_a=jnp.asarray([at(k, pa[[i]])[0] for k, i in order]),
        port_b=jnp.asarray([at(k, pb[[i]])[0] for k, i in order]),
        port_base=jnp.asarray(np.asarray(feeder.port_base)[[i for _, i in order]]),
        port_names=tuple(port_names),
        der_nodes=jnp.asarray(np.concatenate([at(k, feeder.der_nodes) for k in range(copies)])),
        der_b=jnp.asarray(np.concatenate([at(k, feeder.der_b) for k in range(copies)])),
        der_port=jnp.asarray(np.concatenate([port_of[k, np.asarray(feeder.der_port)]
                                             for k in range(copies)])),
        q_hat=jnp.asarray(cat(feeder.q_hat)), q_min=jnp.asarray(cat(feeder.q_min)),
        q_max=jnp.asarray(cat(feeder.q_max)),
        der_names=tuple(f"{n}#{k}" for k in range(copies) for n in feeder.der_names),
        taps=feeder.taps, source_nodes=jnp.arange(ns),
        y_source=copies * feeder.y_source, bus_tree=bus_tree(names, big, np.arange(ns)),
    )  # fmt: skip
