"""The feeder protocol: what every kind of feeder gives the per-bus pipeline.

A feeder is an `eqx.Module` with per-bus vectors (`n_bus` of them: the buses of a radial
feeder, the ports of a multiphase one) and DERs at some of those buses with their var
limits. Everything downstream (datasets, surrogates, rules, VVO, VVC, metrics) reads only
this protocol; what differs between kinds (the exact power flow, the linear model, the
fused closed loop, the default dataset recipe, the profile plot) is an operation that
each kind registers with `functools.singledispatch` where it is implemented, as lineax
does for its operators. A new kind of feeder is a new module that subclasses
[`AbstractFeeder`][] and registers those operations; no caller branches on the kind.
"""

import abc
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._io import fields_digest

FEEDER_KINDS: dict[str, type] = {}  # class name -> class, for rebuilding a feeder from its fields


def feeder_fields(feeder) -> tuple[str, dict]:
    """`(kind, fields)`: a feeder's class name and its fields, arrays as numpy (to hand
    to another process; [`feeder_from_fields`][] rebuilds it)."""
    fields = {f.name: getattr(feeder, f.name) for f in dataclasses.fields(feeder)}
    return type(feeder).__name__, {
        k: np.asarray(v) if isinstance(v, jax.Array) else v for k, v in fields.items()
    }


def feeder_from_fields(kind: str, fields: dict):
    """The feeder of [`feeder_fields`][]'s `(kind, fields)`, arrays back on the device."""
    fields = {k: jnp.asarray(v) if isinstance(v, np.ndarray) else v for k, v in fields.items()}
    return FEEDER_KINDS[kind](**fields)  # the feeder's own class, by name


class AbstractFeeder(eqx.Module):
    """The protocol of a feeder.

    **Fields every kind provides:** `name` (a label), `bus_names` (a name per bus or
    port), `der_buses` (each DER's bus, an index into the per-bus vectors), `q_min`, `q_max` (VVO var limits per DER, MVAr,
    injection positive), `q_hat` (VVC var capacity per DER, MVAr).

    **Properties:** `n_bus` (the length of the per-bus vectors), `n_der`.

    **Methods:** `fingerprint()` (a digest of every field), `made_for(h)` (whether a file
    or model stamped with fingerprint `h` is this feeder's), `summary()`.

    Every kind registers itself in `FEEDER_KINDS` by its class name, so that a feeder can
    be rebuilt from its fields (a worker process gets them as arrays, never pickled).
    """

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        FEEDER_KINDS[cls.__name__] = cls

    name: eqx.AbstractVar[str]
    bus_names: eqx.AbstractVar[tuple]
    der_buses: eqx.AbstractVar[Int[Array, " d"]]
    q_min: eqx.AbstractVar[Float[Array, " d"]]
    q_max: eqx.AbstractVar[Float[Array, " d"]]
    q_hat: eqx.AbstractVar[Float[Array, " d"]]

    @property
    @abc.abstractmethod
    def n_bus(self) -> int:
        """The length of the per-bus vectors (buses, or ports of a multiphase feeder)."""

    @property
    def n_der(self) -> int:
        """Number of DERs."""
        return int(self.q_hat.shape[0])

    def fingerprint(self) -> str:
        """A short hash of every field of the feeder: any change to its data changes it."""
        return fields_digest(self)[:16]

    def former_fingerprints(self) -> tuple[str, ...]:
        """What earlier releases stamped on this feeder's files and models (none here)."""
        return ()

    def made_for(self, stamp: str) -> bool:
        """Whether `stamp` (a saved dataset's, model's or profiles' `feeder_hash`) is this
        feeder's fingerprint, today's or an earlier release's (files saved then still load)."""
        return stamp == self.fingerprint() or stamp in self.former_fingerprints()

    @abc.abstractmethod
    def summary(self) -> str:
        """A human-readable summary."""
