"""The main job's cache: the key of everything a result depends on, and the stage records.

Each stage writes its artefacts atomically, then a `stage_<name>.json` record with its key,
the SHA-256 digest of every artefact file, and a digest of the record itself. The key of
the first stage covers everything that changes a result ([`cache_key`][]): the settings,
the feeder's complete fingerprint, a digest of the profiles, the library's version and a
digest of its own files, the versions of its numerical dependencies, and the devices
(platform, kind and count: sums over several devices add in another order); every later
stage's key chains the one before it with the digests of the files the stages before it
wrote. A rerun reuses a stage only if its record is intact, its key matches and every
artefact matches its digest and loads; otherwise the stage and everything after it are
recomputed. An interrupted (even killed) run therefore resumes after the last finished
stage, and can never pair a later stage's old record with an earlier stage's new files.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from .._grids.catalogue import Grid
from .._io import array_digest, atomic_write_text, file_digest, json_digest
from .._profiles import Profiles

# Packages whose versions can change a result (the library itself first).
VERSIONED = (
    "neogrid-jax",
    "jax",
    "jaxlib",
    "equinox",
    "optax",
    "optimistix",
    "lineax",
    "numpy",
    "pandapower",
    "cvxpy",
    "highspy",
    "simbench",
    "dss-python",
)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _versions() -> dict:
    out = {pkg: _version(pkg) for pkg in VERSIONED}
    out["python"] = platform.python_version()
    return out


def _devices() -> dict:
    """The devices a run computes on: a stage's numbers can depend on their platform and
    kind, and on their count (training sums its losses over the devices, and a host's
    chunks are shared among its CPU devices)."""
    d = jax.devices()[0]
    return dict(
        platform=d.platform, kind=getattr(d, "device_kind", str(d)), count=jax.device_count()
    )


@functools.cache
def _code_digest() -> str:
    """A SHA-256 digest of the package's own files (its code and packaged circuits), so
    that an edited checkout never reuses results of other code under the same version."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.suffix != ".pyc"):
        h.update(str(path.relative_to(root)).encode())
        h.update(file_digest(path).encode())
    return h.hexdigest()


def _profiles_digest(profiles: Profiles | None) -> str | None:
    if profiles is None:
        return None
    if profiles.factors is not None:  # the factors: never the dense year of a large grid
        f = profiles.factors
        arrays = (
            np.asarray(f.basis),
            np.asarray(f.p_weights),
            np.asarray(f.q_weights),
            np.asarray(profiles.step),
        )
    else:
        arrays = (np.asarray(profiles.p), np.asarray(profiles.q), np.asarray(profiles.step))
    if profiles.load_scale is not None:
        arrays += (np.asarray(profiles.load_scale),)
    if profiles.der_p is not None:
        arrays += (np.asarray(profiles.der_p),)
    return json_digest(
        dict(
            arrays=array_digest(*arrays),
            start=profiles.start,
            step_seconds=int(profiles.step_seconds),
        )
    )


def cache_key(target: Grid, settings: dict) -> dict:
    """Everything a run's results depend on, as the first stage's cache key.

    **Returns:**

    A JSON-ready dict: `settings`, `feeder` (the feeder's complete fingerprint), `profiles`
    (a digest of the year's arrays and time axis, `None` without profiles), `code` (a
    digest of the package's files), `versions` (the library's and its numerical
    dependencies') and `devices` (platform, kind and count).
    """
    return dict(
        settings=settings,
        feeder=target.feeder.fingerprint(),
        profiles=_profiles_digest(target.profiles),
        code=_code_digest(),
        versions=_versions(),
        devices=_devices(),
    )


def _changed(old: dict, new: dict) -> list[str]:
    """The fields (and settings) in which two cache keys differ."""
    out = []
    for k in sorted(set(old) | set(new)):
        if old.get(k) != new.get(k):
            a, b = old.get(k), new.get(k)
            if isinstance(a, dict) and isinstance(b, dict):
                out += [f"{k}.{sub}" for sub in sorted(set(a) | set(b)) if a.get(sub) != b.get(sub)]
            else:
                out.append(k)
    return out


def _reset_peak_rss() -> None:
    """Reset this process's peak resident memory (Linux: `VmHWM`); elsewhere a no-op."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def peak_rss_bytes() -> int | None:
    """This process's peak resident memory since the last reset (Linux), or `None`."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


class StageCache:
    """Runs the stages in order, reusing a stage's stored results where they are intact.

    Owns the cache state: once a stage is recomputed, every later stage is too. Each
    stage's key chains the previous key, the stage's name and the digests of every file
    the earlier stages wrote (their inputs). Temporary files that a killed run left behind
    are removed when the cache opens.
    """

    def __init__(self, out: Path, key: dict, force: bool, log: Callable[[str], None] = print):
        self.out, self.force, self.log = out, force, log
        self.key = json.loads(json.dumps(key, sort_keys=True))  # as stored in the records
        self.chain = json_digest(self.key)
        self.invalidated = False
        self.timings: dict[str, float] = {}
        self.peak_rss: dict[str, int | None] = {}  # per computed stage, this process
        self.cached: dict[str, bool] = {}
        self.files: dict[str, str] = {}  # every file the stages so far wrote, with digests
        stale = [p for p in out.glob(".*.tmp") if p.is_file()]
        for p in stale:
            p.unlink(missing_ok=True)
        if stale:
            log(f"[cache] removed {len(stale)} temporary file(s) a killed run left behind")

    def _record_path(self, name: str) -> Path:
        return self.out / f"stage_{name}.json"

    def _lookup(self, name: str, key: str, load: Callable[[dict], object]):
        path = self._record_path(name)
        if self.force or self.invalidated or not path.exists():
            return None
        try:
            record = json.loads(path.read_text())
            if not isinstance(record, dict):
                raise ValueError("the stage record is not a JSON object")
            digest = record.pop("record_digest", None)
            if digest != json_digest(record):
                raise ValueError("the stage record was edited or corrupted")
            if record.get("key") != key:
                old = record.get("cache_key")
                changed = _changed(old, self.key) if isinstance(old, dict) else []
                self.log(
                    f"[{name}] inputs changed ({', '.join(changed) or 'earlier stages'}); "
                    "recomputing it"
                )
                return None
            for file, expected in record.get("files", {}).items():
                if file_digest(self.out / file) != expected:
                    raise ValueError(f"{file} does not match its digest")
            return record, load(record)
        except (ValueError, KeyError, OSError, TypeError, AttributeError) as e:
            self.log(f"[{name}] cache unusable ({e}); recomputing it")
            return None

    def run(
        self, name: str, compute: Callable[[], tuple[dict, object]], load: Callable[[dict], object]
    ) -> tuple[dict, object]:
        """`(record, value)` of stage `name`: reused from the cache, or computed and stored.

        `compute()` returns `(record, value)`; the record's `files` (names in the output
        folder) get their digests, its `summary` is the stage's log line.
        """
        self.chain = hashlib.sha256(
            json.dumps([self.chain, name, self.files], sort_keys=True).encode()
        ).hexdigest()
        t0 = time.perf_counter()
        hit = self._lookup(name, self.chain, load)
        if hit is not None:
            record, value = hit
            self.files.update(record.get("files", {}))
            self.cached[name], self.timings[name] = True, record.get("seconds", float("nan"))
            self.log(f"[{name}] reused from cache: {record['summary']}")
            return record, value
        self.invalidated = True
        # An interrupted stage must not leave its old record beside half-written files.
        self._record_path(name).unlink(missing_ok=True)
        _reset_peak_rss()
        record, value = compute()
        peak = peak_rss_bytes()
        record = dict(
            record,
            key=self.chain,
            cache_key=self.key,
            stage=name,
            seconds=time.perf_counter() - t0,
            peak_rss_bytes=peak,
        )
        record["files"] = {f: file_digest(self.out / f) for f in record.get("files", ())}
        record["record_digest"] = json_digest(record)
        atomic_write_text(self._record_path(name), json.dumps(record, indent=2, sort_keys=True))
        self.files.update(record["files"])
        self.cached[name], self.timings[name] = False, record["seconds"]
        self.peak_rss[name] = peak
        memory = "" if peak is None else f", peak RSS {peak / 2**30:.2f} GiB"
        self.log(f"[{name}] {record['summary']} ({record['seconds']:.1f} s{memory})")
        return record, value
