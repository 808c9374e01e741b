"""Unbalanced multiphase feeders: every node (bus.phase) is an unknown.

A [`neogrid_jax.MultiphaseFeeder`][] holds the network admittance matrix with loads
disabled, the source's Norton current, each load's branches with its OpenDSS load law,
the ports (where the per-port vectors of datasets, surrogates, rules and metrics live)
and the DER sites. [`neogrid_jax.from_opendss`][] builds one from an OpenDSS circuit; this
module holds what needs no OpenDSS: the feeder, its ports, the tree of its buses for the
block-LU power flow, and `replicate`.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float, Int

from .base import AbstractFeeder
from .tree import levels, spanning_tree

# OpenDSS load models the power flow implements (Load.pas: DoConstantPQLoad, ...).
LOAD_MODELS = {1: "constant PQ", 2: "constant Z", 4: "CVR (exponential P and Q)", 5: "constant |I|"}


class MultiphaseFeeder(AbstractFeeder):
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
        line to line); `der_elements`, where the sites are the circuit's own PVSystems or
        Generators, each site's element (`"pvsystem.name"`; a three-phase element is three
        sites), else empty (sites on load nodes).
        `der_devices`: per site, `((element, name, kva),)` with the site's share of the
        element's kVA, where the sites are the circuit's elements, else empty (a label: it
        changes no result and no fingerprint).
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
    der_elements: tuple[str, ...] = eqx.field(
        static=True, default=(), metadata={"digest": "omit-default"}
    )
    der_devices: tuple[tuple[tuple[str, str, float], ...], ...] = eqx.field(
        static=True, default=(), metadata={"digest": "omit"}
    )

    @property
    def n_node(self) -> int:
        """Number of nodes (phase conductors of every bus)."""
        return len(self.node_names)

    @property
    def n_load(self) -> int:
        """Number of load branches (one per phase of every load)."""
        return len(self.load_names)

    @property
    def n_port(self) -> int:
        """Number of ports: the per-bus vectors' length (`n_bus`)."""
        return len(self.port_names)

    def summary(self) -> str:
        """A human-readable summary."""
        s = np.asarray(self.load_s)
        n_ll = int(np.sum(np.asarray(self.port_b) >= 0))
        ports = f", {n_ll} of {self.n_port} ports line to line" if n_ll else ""
        return (
            f"Multiphase feeder {self.name!r}: {self.n_node} nodes{ports}, {self.n_load} loads "
            f"({s.size} branches, {s.real.sum() / 1e6:.3g} MW / {s.imag.sum() / 1e6:.3g} "
            f"MVAr), {self.n_der} DERs, {len(self.taps)} frozen regulator taps"
        )

    @property
    def port_phases(self) -> tuple[str, ...]:
        """Each port's phases: `"a"`, `"b"`, `"c"` to ground, `"ab"`, `"bc"`, `"ca"` between
        two phases (for per-phase plots)."""
        letters = {"1": "a", "2": "b", "3": "c"}
        return tuple(
            "".join(letters.get(x, x) for x in name.split("#")[0].split(".")[1:])
            for name in self.port_names
        )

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
        """The ports' names (`port_names`): the per-bus vectors' entries."""
        return self.port_names

    def port_voltages(self, v: Complex[Array, "*batch n"]) -> Float[Array, "*batch k"]:
        """Each port's voltage magnitude over its base (p.u.) from node voltages `v` (V)."""
        pa, pb = self.port_a, self.port_b
        with jax.numpy_dtype_promotion("standard"):
            vp = v[..., pa] - jnp.where(pb >= 0, v[..., jnp.maximum(pb, 0)], 0.0)
            return jnp.abs(vp) / self.port_base

    def node_index(self, names: Sequence[str]) -> np.ndarray:
        """Indices of nodes named `"bus.phase"` (case-insensitive)."""
        pos = {n: i for i, n in enumerate(self.node_names)}
        missing = [n for n in names if str(n).lower() not in pos]
        if missing:
            raise ValueError(
                f"Unknown nodes {missing[:5]}; nodes are named like {self.node_names[:3]}."
            )
        return np.array([pos[str(n).lower()] for n in names], dtype=np.int64)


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
    return np.array(
        [
            pair.get((a, b), pair.get((a, -1), -1))
            for a, b in zip(np.asarray(load_a).tolist(), np.asarray(load_b).tolist())
        ],
        dtype=np.int64,
    )


def load_change(
    feeder: MultiphaseFeeder, scale: Float[Array, "*batch l"]
) -> Complex[Array, "*batch k"]:
    """`(scale - 1) S0` of the feeder's own loads, summed at the ports they draw from (MW
    + j MVAr): what per-port net loads at nominal voltage count of a load scaling.

    A load branch draws from the port across its two nodes if there is one, else from its
    first node's port to ground (as `multiphase_dataset` counts it); traceable.
    """
    a, b = feeder.load_a[:, None], feeder.load_b[:, None]
    pa, pb = feeder.port_a[None, :], feeder.port_b[None, :]
    pair = ((pa == a) & (pb == b)) | ((pa == b) & (pb == a) & (b >= 0))
    ground = (pa == a) & (pb < 0)
    match = jnp.where(jnp.any(pair, axis=1, keepdims=True), pair, ground)
    first = jnp.cumsum(match, axis=1) == 1  # the first matching port only
    incidence = (match & first).astype(scale.dtype)  # (branches, ports)
    per_branch = jnp.take(scale, feeder.load_element, axis=-1) - 1.0
    with jax.numpy_dtype_promotion("standard"):
        return (per_branch * feeder.load_s / 1e6) @ incidence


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
    return tuple(
        order[i] + (f".{order[j].split('.')[-1]}" if j >= 0 else "")
        for i, j in zip(np.asarray(a).tolist(), np.asarray(b).tolist())
    )


def _bus_key(node: str) -> str:
    base, _, copy = node.partition("#")
    return base.split(".")[0] + (f"#{copy}" if copy else "")


STIFF_RATIO = 1e3
COND_MAX = 1e6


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
    up = spanning_tree(len(buses), sorted(weight), source)[0]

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
    group_edges = {tuple(sorted((gpos[find(a)], gpos[find(b)]))) for a, b in weight}
    group_edges = sorted(e for e in group_edges if e[0] != e[1])
    parent, loop = spanning_tree(len(roots), group_edges, gpos[find(source)])
    if loop is not None or np.any(parent == -2):
        return None
    order, depth = levels(parent.tolist())
    rank = {g: k for k, g in enumerate(order)}
    width = max(len(m) for m in gmembers)
    slot = -np.ones((len(order), width), dtype=np.int64)
    for k, g in enumerate(order):
        slot[k, : len(gmembers[g])] = sorted(gmembers[g])
    par = np.array([rank[parent[g]] if parent[g] >= 0 else -1 for g in order])
    return (tuple(map(tuple, slot.tolist())), tuple(par.tolist()), tuple(depth))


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
        f"{feeder.node_names[i]}#{k}" for k in range(copies) for i in rest
    ]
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
    port_names = [feeder.port_names[i] + (f"#{k}" if on_source[i] == 0 else "") for k, i in order]
    return MultiphaseFeeder(
        name=f"{feeder.name} x{copies}",
        node_names=tuple(names),
        v_base=jnp.asarray(base),
        distance=jnp.asarray(dist),
        y=jnp.asarray(big),
        i_source=jnp.asarray(i_src),
        v_noload=jnp.asarray(v0),
        load_a=jnp.asarray(np.concatenate([at(k, feeder.load_a) for k in range(copies)])),
        load_b=jnp.asarray(np.concatenate([at(k, feeder.load_b) for k in range(copies)])),
        load_s=jnp.asarray(cat(feeder.load_s)),
        load_vbase=jnp.asarray(cat(feeder.load_vbase)),
        load_model=tuple(feeder.load_model) * copies,
        load_vmin=jnp.asarray(cat(feeder.load_vmin)),
        load_vmax=jnp.asarray(cat(feeder.load_vmax)),
        load_vlow=jnp.asarray(cat(feeder.load_vlow)),
        load_cvr=jnp.asarray(np.concatenate([np.asarray(feeder.load_cvr)] * copies)),
        load_element=jnp.asarray(
            np.concatenate([np.asarray(feeder.load_element) + k * L for k in range(copies)])
        ),
        load_names=tuple(f"{n}#{k}" for k in range(copies) for n in feeder.load_names),
        port_a=jnp.asarray([at(k, pa[[i]])[0] for k, i in order]),
        port_b=jnp.asarray([at(k, pb[[i]])[0] for k, i in order]),
        port_base=jnp.asarray(np.asarray(feeder.port_base)[[i for _, i in order]]),
        port_names=tuple(port_names),
        der_nodes=jnp.asarray(np.concatenate([at(k, feeder.der_nodes) for k in range(copies)])),
        der_b=jnp.asarray(np.concatenate([at(k, feeder.der_b) for k in range(copies)])),
        der_port=jnp.asarray(
            np.concatenate([port_of[k, np.asarray(feeder.der_port)] for k in range(copies)])
        ),
        q_hat=jnp.asarray(cat(feeder.q_hat)),
        q_min=jnp.asarray(cat(feeder.q_min)),
        q_max=jnp.asarray(cat(feeder.q_max)),
        der_names=tuple(f"{n}#{k}" for k in range(copies) for n in feeder.der_names),
        taps=feeder.taps,
        source_nodes=jnp.arange(ns),
        y_source=copies * feeder.y_source,
        bus_tree=bus_tree(names, big, np.arange(ns)),
    )
