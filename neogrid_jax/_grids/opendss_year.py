"""PVSystems and the year of an OpenDSS circuit: its load and irradiance shapes, each
PVSystem's output (temperature derating, limits, cut-in), and the year as `Profiles`
(`profiles_from_opendss`)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .._profiles import Profiles
from .multiphase import (
    MultiphaseFeeder,
    load_change,
)
from .opendss import CIRCUITS, CIRCUITS_DIR, circuit_path
from .opendss_engine import _each, _open

# Packaged circuits with a year: name -> (script redirected after the master, the PV shape
# of the DER sites that are not PVSystems).
CIRCUIT_YEARS = {"ieee123": ("123Bus/IEEE123Year.dss", "pvshape")}


PV_SHAPE = "pvshape"  # a circuit's load shape of this name is its DER sites' PV by default


YEAR_START = "2001-01-01T01:00"  # OpenDSS's hour 1 (a year of 8,760 hours has no date)


PMPP_PER_VAR = 1 / 0.44  # default PV rating per var of capacity (Category B, 0.44 var/VA)


def year_defaults(feeder, path, setup, pv_shape) -> tuple[list[str], str | None]:
    """`(setup, pv_shape)` of a circuit's year: what the caller gave, else, for the packaged
    circuit of a packaged year (`CIRCUIT_YEARS`), its year script and PV shape."""
    packaged = feeder.name in CIRCUIT_YEARS and Path(path) == circuit_path(feeder.name)
    if setup is None:
        setup = [f'redirect "{year_script(feeder.name)}"'] if packaged else []
    if pv_shape is None and packaged:
        pv_shape = CIRCUIT_YEARS[feeder.name][1]
    return list(setup), pv_shape


def year_script(name: str) -> Path | None:
    """The packaged year script of circuit `name` (see `CIRCUIT_YEARS`), or `None`."""
    return CIRCUITS_DIR / CIRCUIT_YEARS[name][0] if name in CIRCUIT_YEARS else None


def circuit_has_year(path, setup: Sequence[str] = ()) -> bool:
    """Whether any load of the circuit (after `setup`) has a yearly or daily load shape."""
    dss = _open(path, setup)
    ld = dss.ActiveCircuit.Loads
    for _ in _each(ld):
        if ld.Yearly or ld.daily:
            return True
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
        raise ValueError(
            f"{what} names load shape {name!r}, which the circuit does not define."
        ) from None
    if ls.Name.lower() != name.lower():
        raise ValueError(f"{what} names load shape {name!r}, which the circuit does not define.")
    if ls.UseActual:
        raise ValueError(
            f"Load shape {name!r} holds actual kW (UseActual=yes); only multipliers are supported."
        )
    if not ls.HrInterval > 0:
        raise ValueError(
            f"Load shape {name!r} has a variable interval; only fixed-interval "
            "shapes are supported."
        )
    p = np.asarray(ls.Pmult, float)
    q = np.asarray(ls.Qmult, float)
    if qmult and len(q) == len(p) and not np.array_equal(q, p):
        raise ValueError(
            f"Load shape {name!r} has a Qmult of its own; the library scales a "
            "load's P and Q by one multiplier."
        )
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
        raise ValueError(
            f"`pmpp_kw` must be one rating or one per DER site ({feeder.n_der}), got {pmpp_kw!r}."
        ) from None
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
            raise ValueError(
                f"The DER site {name!r} is not a PVSystem: the yearly output of "
                "Generators is not read yet; give `pv_shape`, a load shape their "
                "output follows, or read the feeder with `der=` sites."
            )
        q = {
            k: _prop(dss, name, k)
            for k in (
                "Pmpp",
                "irradiance",
                "%Pmpp",
                "kVA",
                "%cutin",
                "%cutout",
                "yearly",
                "daily",
                "Tyearly",
                "Tdaily",
                "temperature",
                "P-TCurve",
                "EffCurve",
            )
        }
        el = PVElement(
            name,
            float(q["Pmpp"]),
            float(q["irradiance"]),
            float(q["%Pmpp"]),
            float(q["kVA"]),
            float(q["%cutin"]),
            float(q["%cutout"]),
            *(q[k].lower() for k in ("yearly", "daily", "Tyearly", "Tdaily")),
            float(q["temperature"]),
            q["P-TCurve"].lower(),
            q["EffCurve"].lower(),
        )
        if el.eff_curve not in ("", "none"):
            raise ValueError(
                f"{name} has an inverter efficiency curve (EffCurve={el.eff_curve}), "
                "which is not supported yet: its axis is the inverter's kVA, which "
                "the exported settings raise so that no var is curtailed."
            )
        if el.cutin != el.cutout:
            raise ValueError(
                f"{name} cuts in at {el.cutin:g} % and out at {el.cutout:g} % of its "
                "kVA: a hysteresis is not supported; give both the same value."
            )
        out[name] = el
    return out


def read_pv_elements(path, setup: Sequence[str], names: Sequence[str]) -> dict[str, PVElement]:
    """`pv_elements` of the circuit at `path` after `setup` (the names that are
    PVSystems; other sites are left out)."""
    dss = _open(path, setup)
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
    values = np.array(
        _prop(dss, f"tshape.{name}", "temp").strip("[]()").replace(",", " ").split(), float
    )
    interval = float(_prop(dss, f"tshape.{name}", "interval"))
    if not (values.size and interval > 0):
        raise ValueError(
            f"TShape {name!r} is empty or has a variable interval; only "
            "fixed-interval temperature shapes are supported."
        )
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
        temp = _temperature(dss, t_shape, hours) if t_shape else np.full(len(hours), el.temperature)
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
    for _ in _each(ld):
        yearly, daily = ld.Yearly, ld.daily
        names.append(ld.Name.lower())
        kinds.append(("yearly", yearly) if yearly else ("daily", daily) if daily else None)
    missing = [n for n, k in zip(names, kinds) if k is None]
    if missing:
        raise ValueError(
            f"The circuit's loads {missing[:5]}{' ...' if len(missing) > 5 else ''} "
            "have no yearly or daily load shape, so the circuit has no year of its "
            "own: give them shapes (`batchedit load..* yearly=...`), or use random "
            "snapshots."
        )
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
    dss = _open(path, setup)
    _, _, n_t, step = _year_axis(dss.ActiveCircuit, feeder)
    return n_t, int(round(step * 3600))


def opendss_year(
    path,
    feeder,
    *,
    setup: Sequence[str] = (),
    pv_shape: str | None = None,
    pmpp_kw: np.ndarray | None = None,
) -> dict:
    """The circuit's own time series (see [`neogrid_jax.profiles_from_opendss`][]):
    `load_scale` `(T, L)`, `der_p` `(T, d)` (MW) and `step_seconds`."""
    dss = _open(path, setup)
    c = dss.ActiveCircuit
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
        raise ValueError(
            "The circuit's own PVSystems or Generators are not this feeder's DER "
            "sites (read with `der=`) or are Generators, whose yearly output is "
            "not read yet: give `pv_shape`, a load shape the DER sites' PV "
            "follows."
        )
    if pv_shape is None and any(n.lower() == PV_SHAPE for n in c.LoadShapes.AllNames):
        pv_shape = PV_SHAPE
    if pv_shape is not None:
        mult, _, interval = _shape(c, pv_shape, "`pv_shape`")
        rating = np.broadcast_to(np.asarray(pmpp_kw, float), (feeder.n_der,))
        der_p = shape_at(mult, interval, hours)[:, None] * rating[None, :] / 1e3
    return dict(load_scale=scale, der_p=der_p, step_seconds=int(round(step * 3600)))


def profiles_from_opendss(
    feeder: MultiphaseFeeder,
    path: str | os.PathLike | None = None,
    *,
    setup: Sequence[str] | None = None,
    pv_shape: str | None = None,
    pmpp_kw: float | Sequence[float] | None = None,
) -> Profiles:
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
        raise ValueError(
            f"`feeder` must be a MultiphaseFeeder read from OpenDSS, got {type(feeder).__name__}."
        )
    if path is None:
        if feeder.name not in CIRCUITS:
            raise ValueError(f"`path`: give the circuit file of feeder {feeder.name!r}.")
        path = circuit_path(feeder.name)
    setup, pv_shape = year_defaults(feeder, path, setup, pv_shape)
    pmpp = check_pmpp(feeder, pmpp_kw)
    year = opendss_year(path, feeder, setup=setup, pv_shape=pv_shape, pmpp_kw=pmpp)
    scale = year["load_scale"]
    change = np.asarray(load_change(feeder, jnp.asarray(scale)))  # (scale - 1) S0 per port
    p, q = change.real.copy(), change.imag.copy()
    np.add.at(p.T, np.asarray(feeder.der_port), -year["der_p"].T)
    return Profiles(
        jnp.asarray(p),
        jnp.asarray(q),
        jnp.arange(scale.shape[0]),
        year["step_seconds"],
        YEAR_START,
        feeder.name,
        feeder.fingerprint(),
        jnp.asarray(scale),
        der_p=jnp.asarray(year["der_p"]),
    )
