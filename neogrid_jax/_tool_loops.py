"""The tools' own control loops: OpenDSS's (`opendss_loop`, `opendss_year_loop`: its
InvControls on the exported script) and pandapower's (`pandapower_loop`,
`pandapower_closed_loop`: its DERControllers), each against the library's closed loop."""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_pq
from ._errors import deprecated
from ._field import _check_dss_feeder, _circuit, _dss_names, _pv_names, _script, invcontrol_script
from ._grids.multiphase import MultiphaseFeeder, branch_sites
from ._grids.opendss_engine import opendss_control
from ._grids.opendss_year import check_pmpp, year_defaults, year_length
from ._grids.pandapower_control import add_der_controller
from ._grids.radial import Feeder
from ._rules import (
    VoltVarRule,
)
from ._vvc import ClosedLoopSolution, _check_rule_feeder, tool_solution


def _pandapower_der_net(net, feeder: Feeder, rule: VoltVarRule, *, damping: float):
    """A copy of `net` with one load per feeder bus and a `DERController` per DER (its
    convergence test absolute: `AbsoluteDERController`)."""
    import pandapower as pp

    net = copy.deepcopy(net)
    # Every element that injects or draws power is replaced by the per-bus net loads:
    # loads, static generators and storage (a storage unit left in place would count
    # twice, since the per-bus loads already include it).
    for element in ("load", "sgen", "storage"):
        net[element] = net[element].iloc[0:0]
    if "controller" in net:
        net.controller = net.controller.iloc[0:0]
    loads = [pp.create_load(net, bus=b, p_mw=0.0, q_mvar=0.0) for b in feeder.bus_names]
    vp, qp = (np.asarray(a) for a in rule.curve())
    sgens = []
    for k, i in enumerate(np.asarray(feeder.der_buses)):
        sg = pp.create_sgen(net, bus=feeder.bus_names[int(i)], p_mw=0.0, q_mvar=0.0, sn_mva=1.0)
        add_der_controller(net, [sg], vp[k], qp[k], damping=damping, max_q_error=1e-10)
        sgens.append(sg)
    return net, loads, sgens


def _controllers_converged(net) -> bool:
    """Whether every controller of `net` reports convergence after `run_control`."""
    return all(bool(ctrl.is_converged(net)) for ctrl in net.controller.object)


def pandapower_loop(
    net, feeder: Feeder, rule: VoltVarRule, p, q, *, damping: float = 1.5, max_steps: int = 300
) -> ClosedLoopSolution:
    """The same closed loop run by pandapower's own `DERController` with a `QVCurve`.

    An independent cross-check of [`neogrid_jax.closed_loop`][] with `model="ac"`: DERs
    become static generators (p = 0, sn_mva = 1 so curve values are MVAr) at the feeder's
    DER buses; the network's loads, static generators and storage are replaced by one load
    per feeder bus carrying its net load; and pandapower iterates its controllers with
    Newton power flows (tolerance 1e-10 MVA, `init="auto"`, which also converges behind
    phase-shifting transformers) to convergence.

    **Arguments:**

    - `net`: the pandapower network the (radial) feeder was built from.
    - `feeder`, `rule`: as for `closed_loop`.
    - `p`, `q`: net loads (MW / MVAr), `(N,)` for one scenario or `(T, N)` for several,
        each solved from pandapower's own start.
    - `damping`, `max_steps`: pandapower's controller damping and iteration limit.

    **Returns:**

    A [`neogrid_jax.ClosedLoopSolution`][]: pandapower's equilibrium voltages in feeder
    order and its DERs' vars, `(N,)` or `(T, N)`; `result` `successful` where pandapower's
    controllers converged, `max_steps_reached` where they did not (with `steps` pandapower's
    own count, not kept: zero).
    """
    import pandapower as pp

    _check_rule_feeder(rule, feeder)
    p, q = check_pq(p, q, feeder.n_bus, numpy=True, what=f"feeder {feeder.name!r}")
    net, loads, sgens = _pandapower_der_net(net, feeder, rule, damping=damping)
    volts, vars_, ok = [], [], []
    for pk, qk in zip(np.atleast_2d(p), np.atleast_2d(q)):
        net.load.loc[loads, "p_mw"] = pk
        net.load.loc[loads, "q_mvar"] = qk
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pp.runpp(
                net,
                algorithm="nr",
                tolerance_mva=1e-10,
                init="auto",
                max_iteration=50,
                run_control=True,
                max_iter=max_steps,
            )
        volts.append(net.res_bus.vm_pu.loc[list(feeder.bus_names)].to_numpy())
        vars_.append(net.res_sgen.q_mvar.loc[sgens].to_numpy())
        ok.append(bool(net.converged) and _controllers_converged(net))
    pick = (lambda a: a[0]) if p.ndim == 1 else np.stack
    return tool_solution(pick(volts), pick(vars_), pick(ok), pick([0] * len(ok)))


def pandapower_closed_loop(
    net, feeder: Feeder, rule: VoltVarRule, p, q, *, damping: float = 1.5, max_steps: int = 300
) -> np.ndarray:
    """Deprecated: [`neogrid_jax.pandapower_loop`][] returns a `ClosedLoopSolution`; this
    returns only its voltages, as an array."""
    deprecated("pandapower_closed_loop", "pandapower_loop")
    return np.asarray(
        pandapower_loop(net, feeder, rule, p, q, damping=damping, max_steps=max_steps).v
    )


def _net_load_commands(feeder: MultiphaseFeeder, p, q) -> list[str]:
    """Constant-power loads carrying per-port net loads (MW / MVAr, drawn positive)."""
    out = []
    base = np.asarray(feeder.port_base) / 1e3
    for k, port in enumerate(feeder.port_names):
        if p[k] == 0 and q[k] == 0:
            continue
        conn = "delta" if port.count(".") == 2 else "wye"
        out.append(
            f"new load.ng_net_{k} bus1={port} phases=1 conn={conn} model=1 "
            f"kv={float(base[k])!r} kw={1e3 * float(p[k])!r} kvar={1e3 * float(q[k])!r} "
            "vminpu=0 vlowpu=0 vmaxpu=1000"
        )
    return out


def level_scenarios(feeder: MultiphaseFeeder, levels) -> tuple[np.ndarray, ...]:
    """Per-port snapshots `(p, q, der_p)` of a multiphase feeder, one row per `(load, pv)`
    level: every port's load at `load` x its nominal (as a constant-power change on top of
    the feeder's own loads), each DER producing `pv` x the apparent power of its port's
    loads (`pv = 0`: night), `der_p` already subtracted from `p` at the DER's port."""
    which = branch_sites(feeder.load_a, feeder.load_b, feeder.port_a, feeder.port_b)
    s0 = np.zeros(feeder.n_port, complex)
    np.add.at(s0, which[which >= 0], np.asarray(feeder.load_s)[which >= 0] / 1e6)
    port = np.asarray(feeder.der_port)
    rows = []
    for load, pv in levels:
        der_p = pv * np.abs(s0[port])
        p, q = (load - 1) * s0.real, (load - 1) * s0.imag
        np.add.at(p, port, -der_p)
        rows.append((p, q, der_p))
    return tuple(np.array(x) for x in zip(*rows))


def opendss_loop(
    feeder: MultiphaseFeeder,
    rule: VoltVarRule,
    p: Float[Array, "*batch k"],
    q: Float[Array, "*batch k"],
    *,
    der_p: Float[Array, "*batch d"] | None = None,
    path=None,
    pmpp_kw=None,
    script: str | None = None,
) -> ClosedLoopSolution:
    """The closed loop run by OpenDSS's own control loop with the exported settings.

    The cross-check of [`neogrid_jax.closed_loop`][] with `model="ac"` in the tool that
    runs the user's studies: the circuit (its regulators frozen at the feeder's taps, its
    loads at nominal with their own models), plus constant-power loads carrying each
    port's net load, plus the [`invcontrol_script`][] of the rule (one PVSystem per DER
    producing `der_p`, one InvControl each), solved with `ControlMode=STATIC`.

    **Arguments:**

    - `feeder`, `rule`: as for `closed_loop`.
    - `p`, `q`: per-port net loads (MW / MVAr), `(K,)` or `(B, K)`, as `closed_loop` takes
        them: `der_p` already subtracted at the DER's port.
    - `der_p`: each DER's active power (MW), which its PVSystem produces (default zero);
        it is added back to the net load at its port, so the scenario is the same.
    - `path`: the circuit file (default: the packaged circuit of that name).
    - `pmpp_kw`: PV ratings, as for the script.
    - `script`: the settings script to redirect (default: [`invcontrol_script`][] of the
        rule), for trying other InvControl settings; its PVSystems must keep the names
        and ratings of the default one.

    **Returns:**

    A [`neogrid_jax.ClosedLoopSolution`][]: OpenDSS's port voltages (p.u.) and its
    inverters' vars (MVAr, injection positive); `result` `successful` where OpenDSS's
    loop settled within `MaxControlIter`, `max_steps_reached` where not; `steps` OpenDSS's
    control iterations.
    """
    feeder = _check_dss_feeder(feeder)
    _check_rule_feeder(rule, feeder)
    p, q = check_pq(p, q, feeder.n_port, numpy=True, what=f"feeder {feeder.name!r}")
    one = p.ndim == 1
    p, q = np.atleast_2d(p), np.atleast_2d(q)
    dp = (
        np.zeros((p.shape[0], feeder.n_der))
        if der_p is None
        else np.atleast_2d(np.asarray(der_p, float))
    )
    if dp.shape != (p.shape[0], feeder.n_der) or not np.all(np.isfinite(dp) & (dp >= 0)):
        raise ValueError(
            f"`der_p` must be finite, non-negative and of shape "
            f"({p.shape[0]}, {feeder.n_der}), got {dp.shape}."
        )
    pmpp = check_pmpp(feeder, pmpp_kw)
    if np.any((1e3 * dp > pmpp + 1e-9) & (pmpp >= 0)):
        pmpp = np.maximum(pmpp, 1e3 * dp.max(axis=0))
    names = _dss_names(feeder)
    if script is None:  # a new PVSystem at every site: the scenario sets its output
        script = _script(rule, feeder, pmpp_kw=pmpp, label="rule", pv=None)
    circuit = _circuit(feeder, path)
    port = np.asarray(feeder.der_port)
    vs, qs, ok, iters = [], [], [], []
    for k in range(p.shape[0]):  # each scenario from the circuit's own start
        pk = p[k].copy()
        np.add.at(pk, port, dp[k])
        steps = [
            _net_load_commands(feeder, pk, q[k])
            + [
                f"PVSystem.{n}.irradiance={float(1e3 * dp[k, i] / pmpp[i]) if pmpp[i] else 0.0!r}"
                for i, n in enumerate(names)
            ]
        ]
        run = opendss_control(
            circuit,
            script.splitlines(),
            read=[f"pvsystem.{n}" for n in names],
            steps=steps,
            taps=feeder.taps,
        )
        vs.append(_port_voltages(feeder, run)[0])
        qs.append(run.kvar[0] / 1e3)
        ok.append(bool(run.converged[0]))
        iters.append(int(run.iterations[0]))
    pick = (lambda a: a[0]) if one else np.stack
    return tool_solution(pick(vs), pick(qs), pick(ok), pick(iters))


def _port_voltages(feeder: MultiphaseFeeder, run) -> np.ndarray:
    """The port voltages (p.u.) per step of an OpenDSS `ControlRun`."""
    pos = {n: i for i, n in enumerate(run.node_names)}
    order = [pos[n] for n in feeder.node_names]
    return np.stack([np.asarray(feeder.port_voltages(jnp.asarray(x[order]))) for x in run.v])


def opendss_year_loop(
    feeder: MultiphaseFeeder,
    rule: VoltVarRule,
    steps,
    *,
    path=None,
    setup: Sequence[str] | None = None,
    pv_shape: str | None = None,
    pmpp_kw=None,
    script: str | None = None,
) -> ClosedLoopSolution:
    """OpenDSS's own `yearly` solution with the exported settings, over steps of the
    circuit's year: the cross-check of `ng.closed_loop("ac", ..., load_scale=...)` on
    [`neogrid_jax.profiles_from_opendss`][]`(feeder)`.

    The circuit (regulators frozen at the feeder's taps), its year's `setup` (for the
    packaged IEEE 123: `IEEE123Year.dss`), the [`invcontrol_script`][] of the rule with
    every PVSystem following `pv_shape`, in `yearly` mode with the circuit's step; each
    step is solved in OpenDSS's control loop (`ControlMode=STATIC`) from the time before it.

    **Arguments:**

    - `feeder`, `rule`: the feeder read from the circuit and the rule.
    - `steps`: indices into the year (`Profiles.step` of `profiles_from_opendss`).
    - `path`, `setup`, `pv_shape`, `pmpp_kw`: as for `profiles_from_opendss` (the same
        defaults).
    - `script`: another settings script (default: the rule's).

    **Returns:**

    A [`neogrid_jax.ClosedLoopSolution`][] over the steps: OpenDSS's port voltages (p.u.)
    and inverter vars (MVAr); `result` `max_steps_reached` where OpenDSS's loop did not
    settle; `steps` OpenDSS's control iterations.
    """
    feeder = _check_dss_feeder(feeder)
    _check_rule_feeder(rule, feeder)
    circuit = _circuit(feeder, path)
    setup, pv_shape = year_defaults(feeder, circuit, setup, pv_shape)
    steps = _year_steps(steps, *year_length(circuit, feeder, setup=setup))
    names = _pv_names(feeder, pv_shape is None)
    if script is None and pv_shape is not None:  # every site's PV follows `pv_shape`
        script = _script(rule, feeder, pmpp_kw=pmpp_kw, label="rule", pv=None)
    elif script is None:
        script = invcontrol_script(rule, feeder, pmpp_kw=pmpp_kw, circuit=circuit, setup=setup)
    # Sites on the circuit's own PVSystems follow their elements' shapes (in the script).
    own = [
        e.startswith("pvsystem.") and pv_shape is None
        for e in (feeder.der_elements or [""] * feeder.n_der)
    ]
    plain = [n for n, o in zip(names, own) if not o]
    follow = (
        [f"PVSystem.{n}.irradiance=0" for n in plain]
        if pv_shape is None
        else [f"PVSystem.{n}.yearly={pv_shape}" for n in plain]
    )
    commands = [*setup, *script.splitlines(), *follow, "set mode=yearly number=1"]
    run = opendss_control(
        circuit,
        commands,
        read=[f"pvsystem.{n}" for n in names],
        steps=[[f"set hour={int(k)} sec=0"] for k in steps],
        taps=feeder.taps,
    )
    return tool_solution(_port_voltages(feeder, run), run.kvar / 1e3, run.converged, run.iterations)


def _year_steps(steps, n_steps: int, step_seconds: int) -> np.ndarray:
    """`steps` as indices into a year of `n_steps` hourly steps; `ValueError` naming
    `steps` for a fraction, a negative index or one past the year's end (OpenDSS would
    wrap its shapes round, or run step 1.7 as step 1, without a word)."""
    raw = np.atleast_1d(np.asarray(steps))
    if (
        raw.ndim != 1
        or raw.size == 0
        or not (
            np.issubdtype(raw.dtype, np.integer)
            or (
                np.issubdtype(raw.dtype, np.floating)
                and np.all(np.isfinite(raw))
                and np.all(raw == np.round(raw))
            )
        )
    ):
        raise ValueError(
            "`steps` must be a non-empty list of whole indices into the year, got "
            f"{raw.tolist()!r}."
        )
    out = raw.astype(np.int64)
    if np.any((out < 0) | (out >= n_steps)):
        bad = out[(out < 0) | (out >= n_steps)]
        raise ValueError(
            f"`steps` {bad[:5].tolist()} lie outside the circuit's year of "
            f"{n_steps} steps (0 ... {n_steps - 1})."
        )
    if step_seconds != 3600:
        raise ValueError(
            f"The circuit's year steps by {step_seconds} s; OpenDSS's yearly loop "
            "is run in hourly steps here, so only hourly years are supported."
        )
    return out
