"""save_model / load_model: equinox leaf serialisation plus JSON metadata, no pickle."""

from __future__ import annotations

import io
import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._feeder import Feeder
from ._io import array_digest, atomic_savez, read_npz
from ._multiphase import MultiphaseLinear
from ._rules import VoltVarRule
from ._surrogates import MLP, LeastSquares, LinDistFlow

FORMAT_VERSION = 1


def _describe(model) -> dict:
    if isinstance(model, LinDistFlow):
        return dict(kind="LinDistFlow", n_bus=model.n_bus, v0=model.v0)
    if isinstance(model, LeastSquares):
        return dict(kind="LeastSquares", n_bus=model.n_bus)
    if isinstance(model, MLP):
        return dict(kind="MLP", n_bus=model.n_bus, hidden=list(model.hidden))
    if isinstance(model, VoltVarRule):
        return dict(kind="VoltVarRule", n_der=model.n_der)
    if isinstance(model, MultiphaseLinear):
        return dict(kind="MultiphaseLinear", n_bus=model.n_bus)
    raise ValueError(f"save_model does not know how to save a {type(model).__name__}.")


def _skeleton(meta: dict):
    if meta.get("kind") == "VoltVarRule":
        d = int(meta["n_der"])
        return VoltVarRule(*(jnp.zeros(d) for _ in range(4)))
    n = int(meta["n_bus"])
    h = meta.get("feeder_hash", "")
    kind = meta.get("kind")
    if kind == "LinDistFlow":
        return LinDistFlow(R=jnp.zeros((n, n)), X=jnp.zeros((n, n)), v0=meta["v0"], feeder_hash=h)
    if kind == "MultiphaseLinear":
        return MultiphaseLinear(v0=jnp.zeros(n), R=jnp.zeros((n, n)), X=jnp.zeros((n, n)),
                                feeder_hash=h)  # fmt: skip
    if kind == "LeastSquares":
        return LeastSquares(jnp.zeros((n, 2 * n)), jnp.zeros(n), h)
    if kind == "MLP":
        sizes = [2 * n, *meta["hidden"], n]
        ws = tuple(jnp.zeros((b, a)) for a, b in zip(sizes[:-1], sizes[1:]))
        bs = tuple(jnp.zeros(b) for b in sizes[1:])
        return MLP(ws, bs, jnp.zeros(2 * n), jnp.ones(2 * n), jnp.zeros(n), jnp.ones(n), h)
    raise ValueError(f"Unknown model kind {kind!r} in the file.")


def save_model(path: str | os.PathLike, model) -> None:
    """Save a surrogate (LinDistFlow, LeastSquares, MLP) or a VoltVarRule atomically.

    **Arguments:**

    - `path`: the file to write (`.npz`).
    - `model`: the model.
    """
    meta = _describe(model)
    meta.update(kind_format=FORMAT_VERSION, feeder_hash=getattr(model, "feeder_hash", ""))
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, model)
    leaves = np.frombuffer(buf.getvalue(), dtype=np.uint8)
    meta["digest"] = array_digest(leaves)
    atomic_savez(path, meta, leaves=leaves)


def load_model(path: str | os.PathLike, feeder: Feeder | None = None):
    """Load a model saved by [`neogrid_jax.save_model`][].

    **Arguments:**

    - `path`: the file.
    - `feeder`: if given, the model must have been built for this feeder.

    **Returns:**

    The model.

    **Raises:**

    `ValueError` for a truncated, corrupted or mismatched file.
    """
    meta, arrays = read_npz(path, "model")
    if "leaves" not in arrays or array_digest(arrays["leaves"]) != meta.get("digest"):
        raise ValueError(f"{str(path)!r} is corrupted: its data does not match its digest.")
    if (
        feeder is not None
        and meta.get("feeder_hash")
        and meta["feeder_hash"] != feeder.fingerprint()
    ):
        raise ValueError(
            f"{str(path)!r} holds a model for feeder hash {meta.get('feeder_hash')!r}, "
            f"not for {feeder.name!r} ({feeder.fingerprint()})."
        )
    skeleton = _skeleton(meta)
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(arrays["leaves"].tobytes()), skeleton)
    except Exception as e:  # equinox raises several kinds on a mismatched stream
        raise ValueError(f"{str(path)!r} does not match its metadata ({meta['kind']}): {e}") from e
