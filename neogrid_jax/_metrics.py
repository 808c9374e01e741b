"""Metrics and result tables."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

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
        """A JSON-ready dict (`title`, `columns`, `formats`, `rows`); see `from_dict`."""
        return {
            "title": self.title,
            "columns": list(self.columns),
            "formats": list(self.formats),
            "rows": [
                dict(model=label, **dict(zip(self.columns, vals))) for label, vals in self.rows
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Table:
        """The table back from [`neogrid_jax.Table.as_dict`][]'s output."""
        cols = tuple(d["columns"])
        rows = tuple((r["model"], tuple(float(r[c]) for c in cols)) for r in d["rows"])
        return cls(d["title"], cols, rows, tuple(d.get("formats", [".4g"] * len(cols))))

    def column(self, name: str) -> dict[str, float]:
        """label -> value of one column."""
        k = self.columns.index(name)
        return {label: vals[k] for label, vals in self.rows}

    def markdown(self, extra: tuple[str, Mapping[str, str]] | None = None) -> str:
        """The table in Markdown; `extra = (header, label -> text)` adds a last column."""
        head = "| model | " + " | ".join(c.replace("|", "\\|") for c in self.columns) + " |"
        sep = "|---|" + "---:|" * len(self.columns)
        if extra is not None:
            head += f" {extra[0]} |"
            sep += "---|"
        body = []
        for label, vals in self.rows:
            line = f"| {label} | " + " | ".join(format(v, f) for v, f in zip(vals, self.formats))
            line += " |" if extra is None else f" | {extra[1].get(label, '-')} |"
            body.append(line)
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
    return Table(
        "Test-set voltage error",
        ("voltage MSE (p.u.^2)", "max |error| (p.u.)"),
        tuple(rows),
        (".3e", ".2e"),
    )


def deviation_stats(v, thresholds=(0.01, 0.03, 0.05)) -> dict:
    """Mean |v - 1| (%) and the % of entries above each threshold, over all entries."""
    d = np.asarray(v) - 1.0
    np.abs(d, out=d)  # in place: one array the size of `v` (383 MB a Table 3 row on MV+LV)
    if not np.all(np.isfinite(d)):
        raise ValueError("`v` contains NaN (an unconverged solve?); refusing to summarise it.")
    out = {"mean_deviation_pct": 100 * float(d.mean())}
    for t in thresholds:
        out[f"pct_above_{100 * t:g}"] = 100 * float((d > t).mean())
    return out


# Extra columns of the tables on grids with over-voltage (CONVENTIONS.md section 8).
LIMITS = ((">", 1.03), (">", 1.05), ("<", 0.97), ("<", 0.95))
LIMIT_COLUMNS = ("max v (p.u.)", *(f"{s} {b:g} p.u. (%)" for s, b in LIMITS))


def limit_stats(v) -> tuple[float, ...]:
    """Max v (p.u.) and the % of entries above 1.03 / 1.05 and below 0.97 / 0.95 p.u."""
    v = np.asarray(v)
    shares = [100 * float(np.mean(v > b if s == ">" else v < b)) for s, b in LIMITS]
    return (float(np.max(v)), *shares)


def deviation_table(
    title: str,
    voltages: Mapping[str, np.ndarray],
    *,
    thresholds: Sequence[float] = (0.05, 0.07),
    limits: bool = False,
    extra: tuple[Sequence[str], Sequence[str], Mapping[str, Sequence[float]]] | None = None,
) -> Table:
    """The deviation table of Tables 2 and 3: one row per label of exact voltages.

    **Arguments:**

    - `title`: the table title.
    - `voltages`: label -> voltages (p.u.), any shape; every entry counts.
    - `thresholds`: the deviations whose exceedance (%) gets a column.
    - `limits`: add max v and the shares above 1.03 / 1.05 and below 0.97 / 0.95 p.u.
    - `extra`: `(columns, formats, values)` of further columns, `values[label]` per row
        (rows without an entry get NaN).

    **Returns:**

    A [`neogrid_jax.Table`][]: mean |v-1| (%), the exceedance columns, then the rest.
    """
    cols = ["mean |v-1| (%)", *(f"> {100 * t:g} % (%)" for t in thresholds)]
    fmts = [".2f"] * len(cols)
    if limits:
        cols += LIMIT_COLUMNS
        fmts += [".4f"] + [".2f"] * (len(LIMIT_COLUMNS) - 1)
    if extra is not None:
        cols += list(extra[0])
        fmts += list(extra[1])
    rows = []
    for label, v in voltages.items():
        s = deviation_stats(v, thresholds)
        vals = [s["mean_deviation_pct"], *(s[f"pct_above_{100 * t:g}"] for t in thresholds)]
        if limits:
            vals += limit_stats(v)
        if extra is not None:
            vals += list(extra[2].get(label, [np.nan] * len(extra[0])))
        rows.append((label, tuple(float(x) for x in vals)))
    return Table(title, tuple(cols), tuple(rows), tuple(fmts))
