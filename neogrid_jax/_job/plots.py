"""Figures, headless: matplotlib's figure API, no pyplot and no global backend.

[`plot_profile`][] draws a feeder's voltages the way its kind reads best (along the buses,
or per phase against the distance from the source); each kind registers its own.
"""

from __future__ import annotations

import functools
import io
import os
from collections.abc import Mapping

import numpy as np
from matplotlib import cm, colormaps, colors
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from .._grids.base import AbstractFeeder
from .._grids.multiphase import MultiphaseFeeder
from .._grids.radial import Feeder
from .._io import atomic_write_bytes


def new_figure(*, figsize, **subplots):
    """`(fig, axes)` of a new figure (no pyplot: nothing global is touched)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(**subplots)


def save_figure(fig, path: str | os.PathLike) -> None:
    """Save `fig` as a PNG, atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _finish(fig, ax, path, *, xlabel, ylabel, title, guides=(), legend=8):
    """Guide lines, labels, grid and legend; then save the PNG and close the figure."""
    for y in guides:
        ax.axhline(y, color="grey", ls="--", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=legend)
    save_figure(fig, path)


def plot_voltage_profile(
    profiles: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    title: str = "Voltage profile",
    bus_labels: list[int] | None = None,
    limits: tuple[float, float] | None = (0.95, 1.05),
) -> None:
    """Voltage magnitude against bus, one line per labelled profile; saved as PNG.

    **Arguments:**

    - `profiles`: label -> voltages (p.u.), each of shape `(N,)`.
    - `path`: the PNG file.
    - `title`: the figure title.
    - `bus_labels`: the x-axis labels (default 1..N).
    - `limits`: horizontal guide lines, or `None`.
    """
    fig, ax = new_figure(figsize=(8, 4))
    for label, v in profiles.items():
        v = np.asarray(v)
        x = np.arange(1, v.size + 1) if bus_labels is None else np.asarray(bus_labels)
        ax.plot(x, v, marker="o", ms=3, label=label)
    ax.axhline(1.0, color="black", lw=0.6)
    _finish(fig, ax, path, xlabel="bus", ylabel="|v| (p.u.)", title=title, guides=limits or ())


def plot_parity(v_true, v_pred, path, *, title="NN surrogate vs exact AC voltages", n_max=4000):
    """Scatter of predicted against exact voltages (p.u.)."""
    t = np.asarray(v_true).ravel()
    p = np.asarray(v_pred).ravel()
    if t.size > n_max * 32:
        idx = np.random.default_rng(0).choice(t.size, n_max * 32, replace=False)
        t, p = t[idx], p[idx]
    fig, ax = new_figure(figsize=(5, 5))
    ax.scatter(t, p, s=1, alpha=0.3)
    lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    ax.set_xlabel("exact |v| (p.u.)")
    ax.set_ylabel("predicted |v| (p.u.)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def plot_rules(
    rules: Mapping[str, object],
    path,
    *,
    reference: str | None = None,
    title="Volt-var curves per DER",
):
    """The rules' q(v) curves for every DER (thin lines), one panel per rule."""
    labels = list(rules)
    fig, axes = new_figure(
        figsize=(4 * len(labels), 3.5), nrows=1, ncols=len(labels), sharey=True, squeeze=False
    )
    v = np.linspace(0.85, 1.15, 301)
    for ax, label in zip(axes[0], labels):
        rule = rules[label]
        d = int(np.shape(rule.v_ref)[0])
        q = np.asarray(rule(np.repeat(v[:, None], d, axis=1)))
        ax.plot(v, q, lw=0.7, alpha=0.6)
        if reference is not None and label != reference:
            qr = np.asarray(rules[reference](np.repeat(v[:, None], d, axis=1)))
            ax.plot(v, qr[:, 0], "k--", lw=1.5, label=f"{reference} (first DER)")
            ax.legend(fontsize=7)
        ax.set_title(label)
        ax.set_xlabel("v (p.u.)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("q_g (MVAr, injection +)")
    fig.suptitle(title, y=1.04)
    save_figure(fig, path)


def plot_curves(
    curves: Mapping[str, np.ndarray],
    path,
    *,
    xlabel="epoch",
    ylabel="loss",
    title="Training curves",
    logy=True,
):
    """Loss curves, one line per label."""
    fig, ax = new_figure(figsize=(7, 4))
    for label, y in curves.items():
        ax.plot(np.arange(1, len(y) + 1), np.asarray(y), label=label)
    if logy:
        ax.set_yscale("log")
    _finish(fig, ax, path, xlabel=xlabel, ylabel=ylabel, title=title)


def plot_duration_curves(
    curves: Mapping[str, np.ndarray],
    path,
    *,
    title: str,
    limits=(1.03, 1.05),
    unit: str = "quarter-hours",
):
    """Voltage duration curves: each label's per-step maximum voltage, sorted descending.

    **Arguments:**

    - `curves`: label -> per-step maximum bus voltage (p.u.), shape `(T,)`.
    - `path`: the PNG file; `title`: its title; `limits`: horizontal guide lines;
        `unit`: the steps, in words.
    """
    fig, ax = new_figure(figsize=(8, 4))
    for label, vmax in curves.items():
        v = np.sort(np.asarray(vmax))[::-1]
        ax.plot(100 * np.arange(1, v.size + 1) / v.size, v, label=label, lw=1.2)
    _finish(
        fig,
        ax,
        path,
        xlabel=f"share of held-out {unit} (%)",
        ylabel="max bus voltage (p.u.)",
        title=title,
        guides=limits,
    )


def plot_week(
    times,
    bands: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path,
    *,
    title: str,
    limits=(0.95, 1.05),
):
    """One week's maximum and minimum bus voltage against time, one band per label.

    **Arguments:**

    - `times`: the time stamps (`numpy.datetime64`), `(T,)`.
    - `bands`: label -> `(vmax, vmin)` per step (p.u.).
    - `path`: the PNG file; `title`: its title; `limits`: horizontal guide lines.
    """
    fig, ax = new_figure(figsize=(10, 4))
    for k, (label, (vmax, vmin)) in enumerate(bands.items()):
        color = f"C{k}"
        ax.plot(times, vmax, color=color, lw=1.0, label=f"{label} (max)")
        ax.plot(times, vmin, color=color, lw=1.0, ls=":", label=f"{label} (min)")
    ax.legend(fontsize=7, ncol=2)
    fig.autofmt_xdate()
    _finish(
        fig, ax, path, xlabel="", ylabel="bus voltage (p.u.)", title=title, guides=limits, legend=0
    )


def plot_phase_profiles(
    distance, phases, profiles: Mapping[str, np.ndarray], path, *, title: str, limits=(0.95, 1.05)
):
    """Port voltages against distance from the source, one panel per phase (or phase pair).

    **Arguments:**

    - `distance`: each port's distance from the source (km), `(K,)`.
    - `phases`: each port's phase label (`"a"`, `"b"`, `"c"`, or `"ab"`, `"bc"`, `"ca"`
        between two phases), `(K,)`.
    - `profiles`: label -> port voltages (p.u.), `(K,)` each.
    - `path`: the PNG file; `title`: its title; `limits`: horizontal guide lines.
    """
    distance, phases = np.asarray(distance), np.asarray(phases)
    canon = ["a", "b", "c", "ab", "bc", "ca"]
    panels = sorted(set(phases.tolist()), key=lambda x: (canon.index(x) if x in canon else 99, x))
    fig, axes = new_figure(
        figsize=(13 * len(panels) / 3, 4), nrows=1, ncols=len(panels), sharey=True, squeeze=False
    )
    axes = axes[0]
    for ax, ph in zip(axes, panels):
        at = np.nonzero(phases == ph)[0]
        order = at[np.argsort(distance[at])]
        for k, (label, v) in enumerate(profiles.items()):
            ax.plot(
                distance[order],
                np.asarray(v)[order],
                "o+x."[k % 4],
                ms=3.5,
                mfc="none",
                alpha=0.8,
                color=f"C{k}",
                label=label,
            )
        for y in limits:
            ax.axhline(y, color="grey", ls="--", lw=0.8)
        ax.set_title(f"phase {ph}" if len(ph) == 1 else f"phases {ph[0]}-{ph[1:]}")
        ax.set_xlabel("distance from the source (km)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("|v| (p.u.)")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, y=1.03)
    save_figure(fig, path)


@functools.singledispatch
def plot_profile(
    feeder: AbstractFeeder,
    profiles: Mapping[str, np.ndarray],
    path,
    *,
    title: str,
    bus_offset: int = 0,
) -> None:
    """Per-bus (per-port) voltage profiles of `feeder`, one line per label, as its kind
    reads best; saved as PNG.

    **Arguments:**

    - `feeder`: the feeder; `profiles`: label -> voltages (p.u.), `(N,)` each.
    - `path`: the PNG file; `title`: its title.
    - `bus_offset`: added to a radial feeder's bus names (1 gives the paper's numbering).
    """
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@plot_profile.register
def _(feeder: Feeder, profiles, path, *, title: str, bus_offset: int = 0) -> None:
    plot_voltage_profile(
        profiles, path, bus_labels=[b + bus_offset for b in feeder.bus_names], title=title
    )


@plot_profile.register
def _(feeder: MultiphaseFeeder, profiles, path, *, title: str, bus_offset: int = 0) -> None:
    plot_phase_profiles(feeder.port_distance, feeder.port_phases, profiles, path, title=title)


def plot_settings(table: Mapping[str, list], path, *, title: str, distance_unit: str) -> None:
    """Every inverter's volt-var curve (Q in % of its capability against V), coloured by
    its distance from the source."""
    fig, ax = new_figure(figsize=(6.5, 4))
    dist = np.asarray(next(v for k, v in table.items() if k.startswith("distance")), float)
    span = (float(dist.min()), float(dist.max()) if dist.max() > dist.min() else dist.min() + 1)
    norm = colors.Normalize(*span)
    cmap = colormaps["viridis"]
    for k in range(len(dist)):
        v = [0.85] + [table[f"V{j}_pu"][k] for j in range(1, 5)] + [1.15]
        q = [table["Q1_pct_q_hat"][k]] + [table[f"Q{j}_pct_q_hat"][k] for j in range(1, 5)]
        ax.plot(v, q + [q[-1]], color=cmap(norm(dist[k])), lw=0.9, alpha=0.8)
    fig.colorbar(
        cm.ScalarMappable(norm=norm, cmap=cmap),
        ax=ax,
        label=f"distance from the source ({distance_unit})",
    )
    _finish(
        fig,
        ax,
        path,
        xlabel="v (p.u. of the inverter's nominal voltage)",
        ylabel="Q (% of the inverter's var capability, injection +)",
        title=title,
        legend=0,
    )


def plot_partition(parent, blocks, path, *, title: str) -> None:
    """A tree drawn from the source down (depth against leaf order), each bus coloured by
    its block of the topology-aware surrogate ([`neogrid_jax.tree_partition`][])."""
    parent = np.asarray(parent)
    n = parent.size
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for j, p in enumerate(parent.tolist()):
        (roots if p < 0 else children[p]).append(j)
    x, depth = np.zeros(n), np.zeros(n)
    leaf = 0
    stack = [(r, 0, False) for r in reversed(roots)]
    while stack:  # depth first: a leaf takes the next slot, a bus the mean of its children
        j, d, done = stack.pop()
        if done:
            x[j] = np.mean(x[children[j]])
            continue
        depth[j] = d
        if not children[j]:
            x[j], leaf = leaf, leaf + 1
            continue
        stack.append((j, d, True))
        stack.extend((c, d + 1, False) for c in reversed(children[j]))
    block = np.empty(n, dtype=int)
    for k, b in enumerate(blocks):
        block[np.asarray(b)] = k
    fig, ax = new_figure(figsize=(9, 4.5))
    segs = [
        ((x[j], depth[j]), (x[parent[j]], depth[parent[j]])) for j in range(n) if parent[j] >= 0
    ]
    ax.add_collection(LineCollection(segs, colors="0.75", linewidths=0.6, zorder=1))
    order = np.random.default_rng(0).permutation(len(blocks))  # neighbours in distinct colours
    ax.scatter(x, depth, c=order[block], cmap="tab20", s=max(2.0, 600.0 / np.sqrt(n)), zorder=2)
    ax.invert_yaxis()
    ax.set_xticks([])
    ax.set_ylabel("depth (branches from the source)")
    sizes = [len(b) for b in blocks]
    ax.set_title(f"{title}\n{len(blocks)} blocks of {min(sizes)} to {max(sizes)} buses", fontsize=9)
    save_figure(fig, path)
