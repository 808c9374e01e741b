"""What every exact power flow gives the rest of the library, whatever the feeder kind.

Two operations, each registered by the kind's power flow (`radial.py`, `multiphase.py`)
with `functools.singledispatch`:

- [`exact_power_flow`][]`(feeder, p, q)`: the exact voltages at per-bus net loads, a
    solution with `v` (|V| in p.u. per bus or port) and `converged`;
- [`power_flow_map`][]`(feeder)`: one step of the exact power flow as a map on its own
    iterate, for the closed loop, which iterates the power flow and the volt-var rule as
    one fixed point.

[`ExactPowerFlow`][] is the exact power flow as a model `v = model(p, q)`, like the
surrogates, for any feeder.
"""

from __future__ import annotations

import abc
import functools

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from .._errors import deprecated
from .._fixed_point import RESULTS
from .._grids.base import AbstractFeeder


def physical_result(result: RESULTS, v: Complex[Array, "*batch n"]) -> RESULTS:
    """`result`, or a failure where a voltage is non-finite or collapsed (< 1e-3 p.u.)."""
    finite = jnp.all(jnp.isfinite(v), axis=-1)
    collapsed = jnp.any(jnp.abs(v) <= 1e-3, axis=-1)
    ok = result == RESULTS.successful
    return RESULTS.where(
        ok & ~finite,
        RESULTS.nonfinite,
        RESULTS.where(ok & collapsed, RESULTS.nonphysical, result),
    )


@functools.singledispatch
def exact_power_flow(
    feeder: AbstractFeeder, p, q, *, tol: float | None = None, mesh=None, load_scale=None
):
    """The exact AC power flow of any feeder at per-bus net loads `p`, `q`.

    **Arguments:**

    - `feeder`: a [`neogrid_jax.Feeder`][] or a [`neogrid_jax.MultiphaseFeeder`][] (its own
        loads at nominal, `p`, `q` constant-power net loads at every port).
    - `p`, `q`: net loads (MW / MVAr, consumption positive), `(N,)` or `(B, N)`.
    - `tol`: the power flow's tolerance on the voltage update, p.u. (default: the kind's
        power flow's own).
    - `mesh`: devices sharing the batch (default: every local device).
    - `load_scale`: on a feeder with its own load elements (multiphase), one multiplier
        per element, `(L,)` or `(B, L)`: the elements then draw `scale x` their nominal
        power with their own voltage models, and `p`, `q` stay the per-port net loads at
        nominal voltage (the elements' change `(scale - 1) S0` counted in them). A radial
        feeder's loads are `p`, `q` themselves: `ValueError` there.

    **Returns:**

    The kind's solution ([`neogrid_jax.PowerFlowSolution`][] or
    [`neogrid_jax.MultiphaseSolution`][]): `v` is |V| in p.u. per bus (port), `converged`
    per scenario.
    """
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


class AbstractPowerFlowMap(eqx.Module):
    """One step of an exact power flow as a map on its iterate `x` (a real vector)."""

    @abc.abstractmethod
    def start(self) -> Float[Array, " m"]:
        """The flat start (the no-load voltages)."""

    @abc.abstractmethod
    def step(self, x, p, q, scale=None) -> Float[Array, " m"]:
        """The next iterate at per-bus net loads `p`, `q` (MW / MVAr), with the feeder's
        own load elements scaled by `scale` (default 1; see `n_scale`)."""

    @property
    def n_scale(self) -> int:
        """How many own load elements the step can scale (0: the loads are `p`, `q`)."""
        return 0

    @abc.abstractmethod
    def volts(self, x) -> Float[Array, " n"]:
        """|V| in p.u. per bus (port) at iterate `x`."""

    @abc.abstractmethod
    def result(self, result: RESULTS, x) -> RESULTS:
        """`result`, or a failure where the voltages at `x` are not physical."""


@functools.singledispatch
def power_flow_map(feeder: AbstractFeeder) -> AbstractPowerFlowMap:
    """The exact power flow's step of any feeder, for the fused closed loop."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


class ExactPowerFlow(eqx.Module):
    """The exact AC power flow as a model `v = model(p, q)` on per-bus net loads, like the
    surrogates, for any kind of feeder (a multiphase feeder's own loads stay at nominal).

    Non-converged scenarios give NaN voltages. `tol`: the power flow's tolerance on the
    voltage update (p.u.; default the kind's own).
    """

    feeder: AbstractFeeder
    tol: float | None = eqx.field(static=True, default=None)

    @property
    def n_bus(self) -> int:
        """Number of buses (ports) of the feeder."""
        return self.feeder.n_bus

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        return exact_power_flow(self.feeder, p, q, tol=self.tol).v


def exact_voltages(feeder: AbstractFeeder, p, q, *, mesh=None):
    """Deprecated: `(v, converged)` of [`neogrid_jax.exact_power_flow`][], which returns the
    solution itself."""
    deprecated("exact_voltages", "exact_power_flow (its .v and .converged)")
    sol = exact_power_flow(feeder, p, q, mesh=mesh)
    return sol.v, sol.converged
