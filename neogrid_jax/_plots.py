"""Figures (matplotlib, headless)."""

from __future__ import annotations

import io
import os
from collections.abc import Mapping

import numpy as np

from ._io import atomic_write_bytes


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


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
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, v in profiles.items():
        v = np.asarray(v)
        x = np.arange(1, v.size + 1) if bus_labels is None else np.asarray(bus_labels)
        ax.plot(x, v, marker="o", ms=3, label=label)
    if limits is not None:
        for y in limits:
            ax.axhline(y, color="grey", ls="--", lw=0.8)
    ax.axhline(1.0, color="black", lw=0.6)
    ax.set_xlabel("bus")
    ax.set_ylabel("|v| (p.u.)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)
    plt.close(fig)
