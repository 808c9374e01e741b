"""The `neogrid` command."""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import jax
import numpy as np

from ._devices import use_every_core
from ._errors import OutputError, SolveError
from ._grids.base import AbstractFeeder
from ._grids.catalogue import FEEDERS, MULTIPHASE_NAMES, feeder_by_name
from ._grids.multiphase import MultiphaseFeeder
from ._grids.radial import Feeder
from ._job.cache import _versions
from ._job.plots import plot_phase_profiles, plot_voltage_profile
from ._job.reproduce import run_reproduce
from ._powerflow.multiphase import power_flow_3ph
from ._powerflow.radial import power_flow


def _feeder(name: str):
    try:
        return feeder_by_name(name)
    except ValueError as e:
        raise SystemExit(f"neogrid: {e}") from None


def _write_plot(out: Path, draw) -> Path | None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        return draw(out)
    except OSError as e:
        print(f"neogrid: cannot write to {str(out)!r}: {e}", file=sys.stderr)
        return None


@functools.singledispatch
def _powerflow(feeder: AbstractFeeder, out: Path) -> int:
    """Print the nominal power flow of `feeder` and plot its profile (per kind)."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@_powerflow.register
def _(feeder: MultiphaseFeeder, out: Path) -> int:
    sol = power_flow_3ph(feeder)
    if not bool(sol.converged):
        print("neogrid: the nominal power flow did not converge", file=sys.stderr)
        return 1
    v, vport = np.asarray(sol.v_node), np.asarray(sol.v)
    print(feeder.summary())
    print(f"power flow: converged in {int(sol.steps)} steps, residual {float(sol.residual):.1e}")
    print(
        f"ports: mean |v - 1| = {100 * np.mean(np.abs(vport - 1)):.2f} %, min v = "
        f"{vport.min():.4f} p.u. at {feeder.port_names[int(vport.argmin())]}, max v = "
        f"{vport.max():.4f} p.u. at {feeder.port_names[int(vport.argmax())]}"
    )
    print()
    print("| node | v (p.u.) | angle (deg) | distance (km) |")
    print("|---|---:|---:|---:|")
    ang = np.degrees(np.angle(np.asarray(sol.voltage)))
    dist = np.asarray(feeder.distance)
    for i, name in enumerate(feeder.node_names):
        print(f"| {name} | {v[i]:.5f} | {ang[i]:.3f} | {dist[i]:.3f} |")

    def draw(folder):
        png = folder / f"{feeder.name}_nominal_profile.png"
        plot_phase_profiles(
            feeder.port_distance,
            feeder.port_phases,
            {"nominal load": vport},
            png,
            title=f"{feeder.name}: exact unbalanced port voltages at nominal load",
        )
        return png

    return _wrote(_write_plot(out, draw))


@_powerflow.register
def _(feeder: Feeder, out: Path) -> int:
    sol = power_flow(feeder, feeder.p_nom, feeder.q_nom)
    if not bool(sol.converged):
        print("neogrid: the nominal power flow did not converge", file=sys.stderr)
        return 1
    v = np.asarray(sol.v)
    print(feeder.summary())
    print(f"power flow: converged in {int(sol.steps)} sweeps, residual {float(sol.residual):.1e}")
    print(
        f"mean |v - 1| = {100 * np.mean(np.abs(v - 1)):.2f} %, "
        f"min v = {v.min():.4f} p.u. at bus {feeder.bus_names[int(v.argmin())]}"
    )
    print()
    print("| bus | v (p.u.) | angle (deg) | p (MW) | q (MVAr) |")
    print("|---:|---:|---:|---:|---:|")
    ang = np.degrees(np.asarray(sol.angle))
    for i in range(feeder.n_bus):
        print(
            f"| {feeder.bus_names[i]} | {v[i]:.5f} | {ang[i]:.3f} | "
            f"{float(feeder.p_nom[i]):.4f} | {float(feeder.q_nom[i]):.4f} |"
        )

    def draw(folder):
        png = folder / f"{feeder.name}_nominal_profile.png"
        plot_voltage_profile(
            {"nominal load": v},
            png,
            bus_labels=list(feeder.bus_names),
            title=f"{feeder.name}: exact AC voltage profile at nominal load",
        )
        return png

    return _wrote(_write_plot(out, draw))


def _wrote(png: Path | None) -> int:
    if png is None:
        return 1
    print(f"\nwrote {png}")
    return 0


def _cmd_powerflow(args) -> int:
    jax.config.update("jax_enable_x64", True)
    return _powerflow(_feeder(args.feeder), Path(args.out))


def _cmd_reproduce(args) -> int:
    jax.config.update("jax_enable_x64", True)
    try:
        run_reproduce(
            args.feeder,
            args.out,
            seed=args.seed,
            quick=args.quick,
            force=args.force,
            progress=False if args.no_progress else None,
            profiles=args.profiles,
            source=args.scenarios,
        )
    except (ValueError, ImportError, OutputError, SolveError) as e:
        print(f"neogrid: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"\nneogrid: interrupted; finished stages are kept in {str(args.out)!r}. "
            "Run the same command again to resume.",
            file=sys.stderr,
        )
        return 130
    return 0


def _cmd_info(args) -> int:
    for pkg, version in _versions().items():  # the packages a job's results record
        print(f"{pkg}: {version or 'not installed'}")
    print(f"devices: {jax.local_device_count()} x {jax.devices()[0].platform} ({args.devices})")
    return 0


def _packaged(args) -> bool:
    """Whether the command runs on one of the packaged feeders (by name)."""
    return getattr(args, "feeder", None) in (*FEEDERS, *MULTIPHASE_NAMES)


def main(argv: list[str] | None = None) -> int:
    """The `neogrid` command. Before JAX starts it gives JAX one CPU device per core
    ([`neogrid_jax.use_every_core`][]), unless the user set the count, JAX is already
    running, or the command runs on a packaged feeder: their batches are small, and the
    IEEE 33 job took 217 s on two CPU devices against 183 s on one (the tables identical
    to the printed digits; docs/parallel.md)."""
    parser = argparse.ArgumentParser(prog="neogrid", description="neogrid-jax command line")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="versions and the devices JAX runs on")
    info.set_defaults(func=_cmd_info)
    pf = sub.add_parser("powerflow", help="nominal power flow of a feeder: table and PNG")
    pf.add_argument(
        "--feeder",
        default="ieee33",
        help=f"{', '.join(FEEDERS)}, {', '.join(MULTIPHASE_NAMES)} (multiphase, "
        "OpenDSS), simbench:CODE or opendss:PATH (default ieee33)",
    )
    pf.add_argument("--out", default="results")
    pf.set_defaults(func=_cmd_powerflow)
    rp = sub.add_parser("reproduce", help="regenerate the paper's three tables with plots")
    rp.add_argument(
        "--feeder",
        default="ieee33",
        help="ieee33 (default; a DER at every load bus), ieee33-paper8 (8 DERs), "
        "cigre-mv or cigre-lv (var limits scaled to load), simbench:CODE "
        "(a SimBench grid with its year of profiles), ieee13, ieee34, ieee37 "
        "or ieee123 (the packaged unbalanced IEEE feeders, OpenDSS), "
        "pandapower:PATH (a network saved by pandapower.to_json; with "
        "--profiles, its year), or opendss:PATH (any unbalanced OpenDSS "
        "circuit)",
    )
    rp.add_argument(
        "--profiles",
        default=None,
        help="with --feeder pandapower:PATH: a CSV or Parquet table, a 'time' "
        "column and one column per element and quantity named like "
        "load.p_mw.3 (MW / MVAr)",
    )
    rp.add_argument(
        "--scenarios",
        choices=("year", "random"),
        default=None,
        help="for an OpenDSS circuit: its own year of load shapes (the default "
        "where it has them, as ieee123) or random per-port snapshots",
    )
    rp.add_argument("--out", default="results", help="output and cache directory")
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--quick", action="store_true", help="small data, few epochs (< 3 min)")
    rp.add_argument("--force", action="store_true", help="recompute every stage")
    rp.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (they show only on a terminal anyway)",
    )
    rp.set_defaults(func=_cmd_reproduce)
    args = parser.parse_args(argv)
    if _packaged(args):
        args.devices = "a packaged feeder: JAX's default CPU devices"
    else:
        args.devices = use_every_core()
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
