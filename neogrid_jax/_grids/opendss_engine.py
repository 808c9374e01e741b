"""The OpenDSS engine (dss-python): compiling a circuit, walking its collections, and
OpenDSS's own solutions of a scenario (`opendss_voltages`) and control loop
(`opendss_control`), for cross-checks."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .._errors import renamed

OPENDSS_INSTALL = 'pip install "neogrid-jax[opendss]"'


def _engine():
    try:
        from dss import DSS
    except ImportError as e:
        raise ImportError(f"OpenDSS circuits need `dss-python`: {OPENDSS_INSTALL}") from e
    return DSS


def _each(collection):
    """Make each element of an OpenDSS collection (`Loads`, `Lines`, ...) the active one in
    turn, from `First` to the last `Next`, yielding its position."""
    k, i = 0, collection.First
    while i:
        yield k
        k, i = k + 1, collection.Next


def _open(path, setup: Sequence[str] = ()):
    """The OpenDSS engine with the circuit at `path` compiled and the `setup` commands run
    (`ValueError` naming `path` if it cannot be compiled)."""
    dss = _engine()
    _compile(dss, path)
    _run_setup(dss, setup or ())
    return dss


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


def opendss_control(
    path,
    setup: Sequence[str],
    *,
    read: Sequence[str],
    steps: Sequence[Sequence[str]] = ((),),
    taps=(),
    tol: float = 1e-12,
    max_control_iter: int = 1000,
) -> ControlRun:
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
    return ControlRun(
        [n.lower() for n in c.YNodeOrder],
        np.array(volts),
        np.array(kw),
        np.array(kvar),
        np.array(ok),
        np.array(iters),
        message,
    )


def _scenario_circuit(path, taps):
    """The engine with `path` compiled, its regulator `taps` set and its PVSystems and
    Generators (DER sites: a scenario gives their output) disabled."""
    dss = _open(path)
    c = dss.ActiveCircuit
    for name, tap in taps or ():
        dss.Text.Command = f"Transformer.{name}.wdg=2 tap={tap!r}"
    if c.PVSystems.Count or c.Generators.Count:
        dss.Text.Command = "batchedit pvsystem..* enabled=false"
        dss.Text.Command = "batchedit generator..* enabled=false"
    return dss


def opendss_voltages(
    path,
    *,
    taps=None,
    load_scale=None,
    der=None,
    der_p=None,
    der_q=None,
    tol: float = 1e-12,
    tolerance: float | None = None,
) -> tuple[list[str], np.ndarray]:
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
        for k in _each(ld):
            ld.kW, ld.kvar = ld.kW * float(load_scale[k]), ld.kvar * float(load_scale[k])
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
