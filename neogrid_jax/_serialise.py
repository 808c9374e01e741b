"""save_model / load_model: equinox leaf serialisation plus JSON metadata, no pickle.

Each model kind registers how it is described (its shapes, as JSON) and how a zero model
of those shapes is built (the skeleton `eqx.tree_deserialise_leaves` fills).
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._grids.base import AbstractFeeder
from ._io import array_digest, atomic_savez, read_npz
from ._powerflow.linear import LinDistFlow, MultiphaseLinear
from ._rules import VoltVarRule
from ._surrogates import MLP, LeastSquares
from ._tree_mlp import TreeIndex, TreeMLP

FORMAT_VERSION = 1


def _mlp_skeleton(meta: dict, h: str) -> MLP:
    n = int(meta["n_bus"])
    sizes = [2 * n, *meta["hidden"], n]
    ws = tuple(jnp.zeros((b, a)) for a, b in zip(sizes[:-1], sizes[1:]))
    bs = tuple(jnp.zeros(b) for b in sizes[1:])
    return MLP(ws, bs, jnp.zeros(2 * n), jnp.ones(2 * n), jnp.zeros(n), jnp.ones(n), h)


def _tree_skeleton(meta: dict, h: str) -> TreeMLP:
    n, k, w, u = (int(meta[key]) for key in ("n_bus", "blocks", "width", "hidden"))
    i = lambda *s: jnp.zeros(s, dtype=int)  # noqa: E731
    tree = TreeIndex(i(n), i(n), i(n), i(2 * n), jnp.zeros(2 * n), i(n), i(k, w), i(n))
    linear = LeastSquares(jnp.zeros((n, 2 * n)), jnp.zeros(n), meta.get("linear_hash", h))
    return TreeMLP(
        linear,
        tree,
        jnp.zeros(2 * n),
        jnp.zeros(2 * n),
        jnp.zeros((k, u, 2 * w)),
        jnp.zeros((k, u)),
        jnp.zeros((k, w, u)),
        jnp.zeros(()),
        h,
    )


def _zeros(meta: dict, *shape: str):
    return jnp.zeros(tuple(int(meta[k]) for k in shape))


# kind -> (describe(model) -> JSON fields, skeleton(meta, feeder_hash) -> a zero model)
_KINDS: dict[str, tuple[Callable, Callable]] = {
    "LinDistFlow": (
        lambda m: dict(n_bus=m.n_bus, v0=m.v0),
        lambda meta, h: LinDistFlow(
            R=_zeros(meta, "n_bus", "n_bus"),
            X=_zeros(meta, "n_bus", "n_bus"),
            v0=meta["v0"],
            feeder_hash=h,
        ),
    ),
    "MultiphaseLinear": (
        lambda m: dict(n_bus=m.n_bus),
        lambda meta, h: MultiphaseLinear(
            v0=_zeros(meta, "n_bus"),
            R=_zeros(meta, "n_bus", "n_bus"),
            X=_zeros(meta, "n_bus", "n_bus"),
            feeder_hash=h,
        ),
    ),
    "LeastSquares": (
        lambda m: dict(n_bus=m.n_bus),
        lambda meta, h: LeastSquares(
            jnp.zeros((int(meta["n_bus"]), 2 * int(meta["n_bus"]))), _zeros(meta, "n_bus"), h
        ),
    ),
    "MLP": (lambda m: dict(n_bus=m.n_bus, hidden=list(m.hidden)), _mlp_skeleton),
    "TreeMLP": (
        lambda m: dict(
            n_bus=m.n_bus,
            blocks=m.n_blocks,
            width=int(m.tree.members.shape[1]),
            hidden=m.hidden,
            linear_hash=m.linear.feeder_hash,
        ),
        _tree_skeleton,
    ),
    "VoltVarRule": (
        lambda m: dict(n_der=m.n_der),
        lambda meta, h: VoltVarRule(*(_zeros(meta, "n_der") for _ in range(4))),
    ),
}


def save_model(path: str | os.PathLike, model) -> None:
    """Save a model (LinDistFlow, MultiphaseLinear, LeastSquares, MLP, TreeMLP) or a VoltVarRule,
    atomically.

    **Arguments:**

    - `path`: the file to write (`.npz`).
    - `model`: the model.
    """
    kind = type(model).__name__
    if kind not in _KINDS:
        raise ValueError(f"save_model does not know how to save a {kind}.")
    meta = dict(
        _KINDS[kind][0](model),
        kind=kind,
        kind_format=FORMAT_VERSION,
        feeder_hash=getattr(model, "feeder_hash", ""),
    )
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, model)
    leaves = np.frombuffer(buf.getvalue(), dtype=np.uint8)
    meta["digest"] = array_digest(leaves)
    atomic_savez(path, meta, leaves=leaves)


def load_model(path: str | os.PathLike, feeder: AbstractFeeder | None = None):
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
    if feeder is not None and meta.get("feeder_hash"):
        if not feeder.made_for(meta["feeder_hash"]):
            raise ValueError(
                f"{str(path)!r} holds a model for feeder hash {meta.get('feeder_hash')!r}, "
                f"not for {feeder.name!r} ({feeder.fingerprint()})."
            )
        meta["feeder_hash"] = feeder.fingerprint()  # an earlier release's stamp: today's
    kind = meta.get("kind")
    if kind not in _KINDS:
        raise ValueError(f"Unknown model kind {kind!r} in the file.")
    skeleton = _KINDS[kind][1](meta, meta.get("feeder_hash", ""))
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(arrays["leaves"].tobytes()), skeleton)
    except Exception as e:  # equinox raises several kinds on a mismatched stream
        raise ValueError(f"{str(path)!r} does not match its metadata ({kind}): {e}") from e
