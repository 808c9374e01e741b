"""Linear power-flow models `v = v0 - R p - X q`: one base for every kind of feeder.

[`LinDistFlow`][] is the radial feeder's (common-path sensitivities), [`MultiphaseLinear`][]
the multiphase feeder's (the fixed-point linearisation of Bernstein & Dall'Anese 2017);
both are [`LinearModel`][]s, so VVO, VVC and serialisation treat them alike.
[`linear_model`][]`(feeder)` builds the one of any feeder, [`der_row_sums`][] the
stability set's row sums and [`der_x`][] its `X` among the DERs; each kind registers all
three here.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._checks import check_pq
from .._grids.base import AbstractFeeder
from .._grids.multiphase import MultiphaseFeeder
from .._grids.radial import Feeder
from .multiphase import load_currents


class LinearModel(eqx.Module):
    """A linear power-flow model `v = v0 - R p - X q` on per-bus net loads (p.u., MW, MVAr).

    **Fields:** `v0` (the voltage at zero net load: a number or one per bus), `R`, `X`
    (p.u. per MW and per MVAr), `feeder_hash` (the feeder it was built for).
    """

    v0: eqx.AbstractVar[float | Float[Array, " n"]]
    R: eqx.AbstractVar[Float[Array, "n n"]]
    X: eqx.AbstractVar[Float[Array, "n n"]]
    feeder_hash: eqx.AbstractVar[str]

    @property
    def n_bus(self) -> int:
        """Number of buses (ports) N."""
        return int(self.R.shape[0])

    def __call__(self, p: Float[Array, "*batch n"], q: Float[Array, "*batch n"]):
        p, q = check_pq(p, q, self.n_bus, leading=True)
        return self.v0 - p @ self.R.T - q @ self.X.T


class LinDistFlow(LinearModel):
    """The LinDistFlow model `v = v0 - R p - X q` built from a radial feeder alone.

    **Arguments:**

    - `feeder`: the [`neogrid_jax.Feeder`][]; `R`, `X` are its common-path sensitivities
        (or give `R`, `X`, `v0` and `feeder_hash` directly).
    """

    R: Float[Array, "n n"]
    X: Float[Array, "n n"]
    v0: float = eqx.field(static=True)
    feeder_hash: str = eqx.field(static=True)

    def __init__(self, feeder: Feeder | None = None, *, R=None, X=None, v0=1.0, feeder_hash=""):
        if feeder is not None:
            R, X, v0, feeder_hash = feeder.R, feeder.X, feeder.v0, feeder.fingerprint()
        if R is None or X is None:
            raise ValueError("LinDistFlow needs a `feeder` (or `R` and `X`).")
        self.R = jnp.asarray(R)
        self.X = jnp.asarray(X)
        self.v0 = float(v0)
        self.feeder_hash = feeder_hash


@eqx.filter_jit
def linear_model_3ph(feeder: MultiphaseFeeder):
    """`(v0, R, X)` of the fixed-point linearisation around the no-load voltages.

    Bernstein & Dall'Anese, "Linear power-flow models in multiphase distribution networks"
    (IEEE ISGT Europe 2017): the first Z-bus step from the no-load voltages `w`,
    `V ~ w + Z (I_loads(w) + I_net(w))`, with the current of a constant-power net load
    `s` at port `k` (nodes `a`, `b`) linearised as `-conj(s) / conj(u_k)`, `u = P w` the
    ports' no-load voltages (`P` their incidence). Its magnitude at every port, linearised
    in the net loads, is `|v| = v0 - R p - X q` per unit, `p`, `q` in MW / MVAr
    (consumption positive) per port; `v0` includes the feeder's own loads at their
    nominal power.
    """
    with jax.numpy_dtype_promotion("standard"):
        w = feeder.v_noload
        n = feeder.n_node
        inc = jax.nn.one_hot(feeder.port_a, n) - jax.nn.one_hot(feeder.port_b, n)  # P (k, n)
        z = jnp.linalg.inv(feeder.y)
        base = inc @ (w + z @ load_currents(feeder, w, jnp.ones(feeder.n_load)))
        unit = jnp.conj(base) / jnp.abs(base)
        k = unit[:, None] * (inc @ z @ inc.T) / jnp.conj(inc @ w)[None, :]
        v0 = jnp.abs(base) / feeder.port_base
        scale = 1e6 / feeder.port_base[:, None]
        return v0, scale * k.real, scale * k.imag


class MultiphaseLinear(LinearModel):
    """The multiphase linear model `v = v0 - R p - X q` on per-port net loads (p.u.).

    It stands where LinDistFlow stands for single-phase feeders: built from the feeder
    alone ([`neogrid_jax.linear_model_3ph`][]: Bernstein & Dall'Anese's fixed-point
    linearisation).
    """

    v0: Float[Array, " n"]
    R: Float[Array, "n n"]
    X: Float[Array, "n n"]
    feeder_hash: str = eqx.field(static=True, default="")

    def __init__(
        self,
        feeder: MultiphaseFeeder | None = None,
        *,
        v0=None,
        R=None,
        X=None,
        feeder_hash: str = "",
    ):
        if feeder is not None:
            v0, R, X = linear_model_3ph(feeder)
            feeder_hash = feeder.fingerprint()
        if v0 is None or R is None or X is None:
            raise ValueError("MultiphaseLinear needs a `feeder` (or `v0`, `R` and `X`).")
        self.v0, self.R, self.X = jnp.asarray(v0), jnp.asarray(R), jnp.asarray(X)
        self.feeder_hash = feeder_hash


@functools.singledispatch
def linear_model(feeder: AbstractFeeder) -> LinearModel:
    """The linear power-flow model of any feeder: [`neogrid_jax.LinDistFlow`][] for a radial
    one, [`neogrid_jax.MultiphaseLinear`][] for a multiphase one."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


linear_model.register(Feeder, LinDistFlow)
linear_model.register(MultiphaseFeeder, MultiphaseLinear)


@functools.singledispatch
def der_row_sums(feeder: AbstractFeeder) -> Float[Array, " d"]:
    """`sum_{j in D} |X_ij|` for each DER `i` (p.u. per MVAr): the stability set's row sums,
    with `X` the linear model's reactive sensitivities restricted to the DER buses."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@eqx.filter_jit
def _radial_row_sums(feeder: Feeder) -> Float[Array, " d"]:
    # O(N) tree passes: `X_ij >= 0` is the reactance of the path shared by buses i and j,
    # so the row sum is `sum_{branches e on the path of i} x_e * (number of DERs below e)
    # / base_mva`: DER counts from the leaves up, then path sums from the root down.
    parent = np.asarray(feeder.parent_static)
    order = np.asarray(feeder.order)
    levels = feeder.levels
    cnt = jnp.zeros(feeder.n_bus, feeder.x.dtype).at[feeder.der_buses].add(1.0)
    for k in reversed(range(1, len(levels) - 1)):
        idx = order[levels[k] : levels[k + 1]]
        cnt = cnt.at[parent[idx]].add(cnt[idx])
    acc = feeder.x * cnt / feeder.base_mva
    for k in range(1, len(levels) - 1):
        idx = order[levels[k] : levels[k + 1]]
        acc = acc.at[idx].add(acc[parent[idx]])
    return acc[feeder.der_buses]


@eqx.filter_jit
def _multiphase_row_sums(feeder: MultiphaseFeeder) -> Float[Array, " d"]:
    return jnp.sum(jnp.abs(_multiphase_x(feeder)), axis=1)


der_row_sums.register(Feeder, _radial_row_sums)
der_row_sums.register(MultiphaseFeeder, _multiphase_row_sums)


@functools.singledispatch
def der_x(feeder: AbstractFeeder) -> Float[Array, "d d"]:
    """`X_DD`: the linear model's reactive sensitivities among the DER buses (p.u. per
    MVAr), `linear_model(feeder).X[d][:, d]` without building the `(N, N)` model."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


def _radial_x(feeder: Feeder) -> Float[Array, "d d"]:
    return feeder._common_path(feeder.x, feeder.der_buses)  # O(d N) memory, not N x N


def _multiphase_x(feeder: MultiphaseFeeder) -> Float[Array, "d d"]:
    d = feeder.der_port
    return linear_model_3ph(feeder)[2][d][:, d]


der_x.register(Feeder, _radial_x)
der_x.register(MultiphaseFeeder, _multiphase_x)
