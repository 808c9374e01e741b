"""Metrics and result tables."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._data import Dataset


@dataclasses.dataclass(frozen=True)
class Table:
    """A results table: `columns`, and `rows` of (label, values)."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, tuple[float, ...]], ...]
    formats: tuple[str, ...]

    def as_dict(self) -> dict:
        return {
            "title": self.title,
            "columns": list(self.columns),
            "rows": [
                dict(model=label, **dict(zip(self.columns, vals))) for label, vals in self.rows
            ],
        }

    def markdown(self) -> str:
        head = "| model | " + " | ".join(c.replace("|", "\\|") for c in self.columns) + " |"
        sep = "|---|" + "---:|" * len(self.columns)
        body = [
            f"| {label} | " + " | ".join(format(v, f) for v, f in zip(vals, self.formats)) + " |"
            for label, vals in self.rows
        ]
        return "\n".join([head, sep, *body])


def surrogate_table(models: dict, test: Dataset) -> Table:
    """Test-set voltage MSE (p.u.^2) and max abs error of each surrogate (paper Table 1).

    **Arguments:**

    - `models`: label -> model (`model(p, q) -> v`).
    - `test`: the test [`neogrid_jax.Dataset`][].

    **Returns:**

    A [`neogrid_jax.Table`][].
    """
    if len(test) == 0:
        raise ValueError("`test` is empty.")
    rows = []
    for label, m in models.items():
        err = np.asarray(m(test.p, test.q)) - np.asarray(test.v)
        rows.append((label, (float(np.mean(err**2)), float(np.max(np.abs(err))))))
    return Table("Test-set voltage error", ("voltage MSE (p.u.^2)", "max |error| (p.u.)"),
                 tuple(rows), (".3e", ".2e"))  # fmt: skip


def deviation_stats(v, thresholds=(0.01, 0.03, 0.05)) -> dict:
    """Mean |v - 1| (%) and the % of entries above each threshold, over all entries."""
    d = np.abs(np.asarray(v) - 1.0)
    if not np.all(np.isfinite(d)):
        raise ValueError("`v` contains NaN (an unconverged solve?); refusing to summarise it.")
    out = {"mean_deviation_pct": 100 * float(d.mean())}
    for t in thresholds:
        out[f"pct_above_{100 * t:g}"] = 100 * float((d > t).mean())
    return out
