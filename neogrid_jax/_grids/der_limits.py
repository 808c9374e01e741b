"""DER sites and their var limits on pandapower networks: one inverter per bus of static
generators rated by their `sn_mva` (`sgen_feeder`, SimBench's and a utility's DERs), or
limits scaled to the buses' loads in IEEE 33's shape (`load_scaled_limits`)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import pandas as pd

from .._checks import check_positive
from .._errors import renamed
from .pandapower import PandapowerImport, element_label, import_pandapower, place_ders
from .radial import IEEE33_Q_HAT, Feeder, _make_feeder

logger = logging.getLogger("neogrid_jax")


# Var capacity per MVA of DER-bus load: IEEE 33's 0.6 MVAr per DER over its mean bus
# apparent load, 0.142142 MVA (so `load_scaled_limits` gives IEEE 33 its paper limits on
# average).
IEEE33_MEAN_BUS_MVA = 0.14214206199367133


VAR_PER_LOAD_MVA = IEEE33_Q_HAT / IEEE33_MEAN_BUS_MVA


def der_load_scale(feeder: Feeder) -> np.ndarray:
    """Per bus: the DER bus's nominal apparent load over IEEE 33's mean (0 off the DERs).

    **Returns:**

    A numpy array of shape `(N,)`; `|p_nom + j q_nom| / 0.142142 MVA` at DER buses.
    """
    if not isinstance(feeder, Feeder):
        raise ValueError(f"`feeder` must be a Feeder, got {type(feeder).__name__}.")
    s = np.abs(np.asarray(feeder.p_nom) + 1j * np.asarray(feeder.q_nom)) / IEEE33_MEAN_BUS_MVA
    out = np.zeros(feeder.n_bus)
    der = np.asarray(feeder.der_buses)
    out[der] = s[der]
    return out


def load_scaled_limits(
    net,
    der_buses: Sequence[int],
    *,
    var_per_load: float = VAR_PER_LOAD_MVA,
    name: str,
    var_ratio: float | None = None,
) -> Feeder:
    """A feeder from pandapower with DER var limits proportional to each DER bus's load.

    Per DER at a bus of nominal apparent load `|S|` (MVA): `q_hat = q_max = var_per_load
    |S|` and `q_min = -q_hat / 6`, the IEEE 33 defaults' shape (-0.1 / +0.6 MVAr) and, with
    the default `var_per_load = 0.6 / 0.142142 = 4.22` MVAr per MVA, their size on average.

    **Arguments:**

    - `net`: a radial pandapower network (see [`neogrid_jax.from_pandapower`][]).
    - `der_buses`: pandapower bus indices of the DERs; each must carry a nonzero load.
    - `var_per_load`: MVAr of var capacity per MVA of the bus's nominal load.
    - `name`: the feeder's label.
    - `var_ratio`: the deprecated old name of `var_per_load` (`var_ratio` is a rating's
        var share, 0.44, everywhere else).

    **Returns:**

    A [`neogrid_jax.Feeder`][].
    """
    var_per_load = renamed(
        var_per_load,
        var_ratio,
        "load_scaled_limits(var_ratio=...)",
        "load_scaled_limits(var_per_load=...)",
        VAR_PER_LOAD_MVA,
    )
    return load_scaled(import_pandapower(net), der_buses, var_per_load, name)


def load_scaled(imp: PandapowerImport, der_buses, var_per_load: float, name: str) -> Feeder:
    check_positive(var_per_load, "var_per_load")
    der = np.asarray(place_ders(imp, der_buses), dtype=np.int64)
    s = np.abs(imp.fields["p_nom"] + 1j * imp.fields["q_nom"])[der]
    if np.any(s == 0):
        bad = [imp.fields["bus_names"][i] for i in der[s == 0]]
        raise ValueError(f"`der_buses` {bad} carry no load; their var limits would be zero.")
    q_hat = var_per_load * s
    return _make_feeder(
        name=name, **imp.fields, der_buses=der, q_min=-q_hat / 6, q_max=q_hat, q_hat=q_hat
    )


def idle_sgens(net) -> list[int]:
    """The in-service static generators that are no DER site: rated zero (`sn_mva = 0`)
    and producing nothing (`p_mw = q_mvar = 0`), as a placeholder in a data set is."""
    sgen = net.sgen[net.sgen.in_service.astype(bool)]
    if len(sgen) == 0:
        return []
    sn, p, q = (sgen[c].to_numpy(float) for c in ("sn_mva", "p_mw", "q_mvar"))
    return [int(g) for g in sgen.index[(sn == 0) & (p == 0) & (q == 0)]]


def sgen_feeder(
    net,
    *,
    name: str,
    var_ratio: float = 0.44,
    der_buses: Sequence[int] | None = None,
    q_hat: float | Sequence[float] | None = None,
) -> Feeder:
    """A feeder with one inverter at every bus with in-service static generators (buses
    fused by closed bus-bus switches share one), `q_hat = var_ratio x` their `sn_mva`, VVO
    limits `[-q_hat, +q_hat]`: SimBench's and a user network's DERs.

    A generator rated zero that produces nothing (`idle_sgens`: a placeholder) is no
    DER site: it is left out, with one logged line naming it.

    **Arguments:**

    - `net`: the radial pandapower network.
    - `name`: the feeder's label.
    - `var_ratio`: var capability per MVA of generation (0.44 for IEEE 1547 Category B).
    - `der_buses`: the DER sites (pandapower bus indices), where the data's generators
        are poor (default: every bus with rated in-service generators).
    - `q_hat`: each DER's var capability (MVAr; a scalar broadcasts; default `var_ratio x`
        its generators' `sn_mva`, which must then be positive).

    **Raises:**

    `ValueError` for a network without rated in-service static generators (and no
    `der_buses`), a generator at the slack bus or outside the feeder, one that produces
    with a rating that is zero, negative or not finite (named), a DER site without a
    rating and no `q_hat`, or what [`neogrid_jax.from_pandapower`][] refuses.
    """
    return sgen_feeder_and_map(net, name, var_ratio, der_buses=der_buses, q_hat=q_hat)[0]


def sgen_feeder_and_map(
    net, name: str, var_ratio: float, *, der_buses=None, q_hat=None
) -> tuple[Feeder, dict]:
    """`sgen_feeder` and the network's bus map (pandapower bus -> feeder bus)."""
    var_ratio = check_positive(var_ratio, "var_ratio")
    idle = idle_sgens(net)
    if idle:
        logger.warning(
            "%s: static generators %s rated zero and producing nothing are no DER sites; left out.",
            name,
            idle,
        )
    sgen = net.sgen[net.sgen.in_service.astype(bool) & ~net.sgen.index.isin(idle)]
    if len(sgen) == 0 and der_buses is None:
        raise ValueError(
            f"{name!r} has no rated in-service static generators (DERs); give "
            "`der_buses` and `q_hat`."
        )
    imp = import_pandapower(net)
    at = sgen.bus.map(lambda b: imp.bus_map.get(int(b), -1))
    if bool((at < 0).any()):
        bad = sgen.index[(at < 0).to_numpy()].tolist()
        raise ValueError(f"static generators {bad[:5]} sit at the slack bus or outside the feeder")
    sn = sgen.sn_mva.to_numpy(float)
    bad = ~(np.isfinite(sn) & (sn > 0))
    if bad.any():
        idx = sgen.index[bad].tolist()
        raise ValueError(
            f"every static generator needs a positive, finite sn_mva (its "
            f"rating): sgen {idx[:5]}{' ...' if len(idx) > 5 else ''} has "
            f"{sn[bad][:5].tolist()}"
        )
    capacity = sgen.sn_mva.groupby(at).sum()
    if der_buses is None:
        der = [int(i) for i in capacity.index]
    else:
        der = place_ders(imp, der_buses)
        if len(set(der)) != len(der):
            raise ValueError(
                f"`der_buses` {list(der_buses)} name one feeder bus twice (buses "
                "fused by a closed bus-bus switch are one)."
            )
    if q_hat is None:
        rated = capacity.reindex(der, fill_value=0.0).to_numpy(float)
        if np.any(rated <= 0):
            bad = [imp.fields["bus_names"][i] for i, r in zip(der, rated) if r <= 0]
            raise ValueError(
                f"`der_buses` {bad[:5]} have no rated static generator: give "
                "`q_hat`, their var capability."
            )
        q_hat = var_ratio * rated
    else:
        try:
            q_hat = np.broadcast_to(np.asarray(q_hat, float), (len(der),)).copy()
        except (ValueError, TypeError):
            raise ValueError(
                f"`q_hat` must be one value or one per DER site ({len(der)}), got {q_hat!r}."
            ) from None
        if not np.all(np.isfinite(q_hat) & (q_hat > 0)):
            raise ValueError(f"`q_hat` must be positive and finite (MVAr), got {q_hat.tolist()}.")
    feeder = _make_feeder(
        name=name,
        **imp.fields,
        der_buses=der,
        q_min=-q_hat,
        q_max=q_hat,
        q_hat=q_hat,
        der_devices=_sgen_devices(sgen, at, der),
    )
    return feeder, imp.bus_map


def _sgen_devices(sgen, at, der) -> tuple:
    """Per DER site, its static generators as `("sgen.<index>", name, kVA)`."""
    names = sgen.name if "name" in sgen else pd.Series("", index=sgen.index)
    sites: dict[int, list] = {int(i): [] for i in der}
    for g, site, nm, sn in zip(sgen.index, at, names, sgen.sn_mva.to_numpy(float)):
        if int(site) in sites:
            label = element_label(nm)
            sites[int(site)].append((f"sgen.{int(g)}", label, 1e3 * float(sn)))
    return tuple(tuple(sites[int(i)]) for i in der)
