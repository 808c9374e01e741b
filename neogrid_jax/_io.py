"""Atomic file writes and safe `.npz` reading (no pickle anywhere)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` through a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """As [`atomic_write_bytes`][] for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path: str | os.PathLike, meta: dict[str, Any], **arrays: np.ndarray) -> Path:
    """Save arrays and JSON metadata to `.npz` atomically, without pickle."""
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def read_npz(path: str | os.PathLike, what: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read an `.npz` written by [`atomic_savez`][]; clear errors for bad files."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"No {what} file at {str(path)!r}.")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise ValueError(
            f"{str(path)!r} is not a readable {what} file (truncated or corrupted?): {e}"
        ) from e
    if "__meta__" not in arrays:
        raise ValueError(f"{str(path)!r} is not a neogrid-jax {what} file (no metadata).")
    try:
        meta = json.loads(str(arrays.pop("__meta__")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{str(path)!r} has corrupted metadata: {e}") from e
    return meta, arrays


def array_digest(*arrays: np.ndarray) -> str:
    """A SHA-256 digest of array bytes (to detect silent corruption)."""

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def file_digest(path: str | os.PathLike) -> str:
    """The SHA-256 digest of a file's bytes."""

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fields_digest(module) -> str:
    """A SHA-256 digest of every field of a dataclass (an `eqx.Module`): each field's name,
    then its array's dtype, shape and bytes, or its static value's `repr`.

    Any field added later is covered without a change here, so a cache keyed on it can
    never miss a field that changes a result. A field declared with
    `metadata={"digest": "omit-default"}` is left out while it holds its default, so that
    adding it keeps the fingerprints (and files) of everything that does not use it; one
    declared with `metadata={"digest": "omit"}` (a label that changes no result: device
    names, nominal kV) is always left out.
    """

    h = hashlib.sha256(type(module).__name__.encode())
    for f in dataclasses.fields(module):
        value = getattr(module, f.name)
        if f.metadata.get("digest") == "omit" or (
            f.metadata.get("digest") == "omit-default" and value == f.default
        ):
            continue
        h.update(f"\0{f.name}\0".encode())
        if hasattr(value, "dtype") and hasattr(value, "shape"):
            a = np.ascontiguousarray(np.asarray(value))
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


def json_digest(record: dict) -> str:
    """The SHA-256 digest of a JSON record (keys sorted), to detect edits and corruption."""

    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def read_checked(path, what: str, kind: str, names, feeder=None, optional: tuple[str, ...] = ()):
    """Read a neogrid-jax `.npz` of `kind`: its arrays `names` (and those of `optional`
    present in the file) must match the metadata's digest, and (if `feeder` is given) it
    must have been made for that feeder. `names` is a tuple, or a function of the
    metadata giving one (a file whose layout its metadata names: the file is read once).

    **Returns:**

    `(meta, arrays)`, `arrays` in the order of `names`, then `optional` (`None` where
    absent).

    **Raises:**

    `ValueError` naming the file for a wrong kind, a missing array, a digest mismatch (a
    truncated, corrupted or altered file) or another feeder.
    """
    meta, arrays = read_npz(path, what)
    if meta.get("kind") != kind:
        raise ValueError(f"{str(path)!r} is not a neogrid-jax {what} (kind={meta.get('kind')!r}).")
    if callable(names):
        names = names(meta)
    try:
        out = [arrays[k] for k in names]
    except KeyError as e:
        raise ValueError(f"{str(path)!r} is missing array {e}.") from e
    extra = [arrays.get(k) for k in optional]
    if array_digest(*out, *(a for a in extra if a is not None)) != meta.get("digest"):
        raise ValueError(f"{str(path)!r} is corrupted: its arrays do not match their digest.")
    if feeder is not None:
        if not feeder.made_for(meta.get("feeder_hash")):
            raise ValueError(
                f"{str(path)!r} was made for feeder {meta.get('feeder_name')!r} "
                f"(hash {meta.get('feeder_hash')}), not for {feeder.name!r} "
                f"(hash {feeder.fingerprint()})."
            )
        meta["feeder_hash"] = feeder.fingerprint()  # an earlier release's stamp: today's
    return meta, out + extra
