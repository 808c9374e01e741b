"""The main job: regenerate the paper's three tables (and plots) from scratch, with a cache.

Stages: data -> surrogates (Table 1) -> vvo (Table 2) -> vvc (Table 3) -> report. Each
stage writes its artefacts atomically, then a `stage_<name>.json` record with its key, the
SHA-256 digest of every artefact file, and a digest of the record itself. The key of the
first stage covers everything that changes a result ([`cache_key`][]): the settings, the
feeder's complete fingerprint, a digest of the profiles, the library's version and a
digest of its own files, and the versions of its numerical dependencies; every later
stage's key chains the one before it with the digests of the files the stages before it
wrote. A rerun reuses a stage only if its record is intact, its key matches and every
artefact matches its digest and loads; otherwise the stage and everything after it are
recomputed. An interrupted (even killed) run therefore resumes after the last finished
stage, and can never pair a later stage's old record with an earlier stage's new files.

Two kinds of target share the stages after `data`: the paper's setting (IEEE 33 and the
other built-in feeders, with synthetic +-10 % loads) and SimBench grids (`simbench:CODE`,
a year of real profiles split into training and held-out weeks).
"""

from __future__ import annotations

import dataclasses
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

from ._data import Dataset, load_dataset, make_dataset, multiphase_dataset, profile_dataset
from ._feeder import (
    FEEDERS,
    MULTIPHASE_NAMES,
    OPENDSS_PREFIX,
    SIMBENCH_PREFIX,
    Feeder,
    der_load_scale,
    feeder_by_name,
)
from ._io import (
    array_digest,
    atomic_savez,
    atomic_write_text,
    file_digest,
    json_digest,
    read_npz,
)
from ._metrics import SolveError, Table, surrogate_table
from ._multiphase import MultiphaseLinear
from ._opendss import MultiphaseFeeder
from ._powerflow import power_flow
from ._profiles import Profiles, simbench
from ._rules import check_rule, ieee1547_default, spectral_radius
from ._serialise import load_model, save_model
from ._surrogates import LinDistFlow, fit_least_squares, fit_mlp
from ._vvc import active_constraints, evaluate_vvc, train_vvc
from ._vvo import AC_REFERENCE, evaluate_vvo

CACHE_FORMAT = 4
PAPER_TABLE1 = {"LinDistFlow": 1.95e-4, "Linear Regression (LS)": 3.16e-5, "NEO-Grid (NN)": 1.81e-6}
PAPER_TABLE2 = {
    "NEO-Grid (NN)": (0.94, 28.13, 5.47, 0.00),
    "Linear Regression (LS)": (0.97, 31.25, 10.78, 0.00),
    "LinDistFlow": (1.04, 30.47, 11.72, 0.00),
    "No correction": (5.32, 84.38, 71.88, 65.31),
}
PAPER_TABLE3 = {
    "NEO-Grid (NN)": (3.63, 38.59, 0.00),
    "LinDistFlow": (4.66, 53.12, 28.12),
    "Linear Regression (LS)": (4.55, 50.00, 26.56),
    "Initial weights": (4.76, 53.12, 18.75),
    "No correction": (5.32, 65.31, 43.59),
}
NN, LS, LIN = "NEO-Grid (NN)", "Linear Regression (LS)", "LinDistFlow"
SURROGATES = (LIN, LS, NN)
_FILE_KEYS = {LIN: "lin", LS: "ls", NN: "nn"}
# Trained rules and their file keys (`rule_<key>.npz`): one per surrogate plus the exact AC.
RULE_KEYS = {**_FILE_KEYS, AC_REFERENCE: "ac"}
PAPER_DEFAULT = "Initial weights"
SIMBENCH_DEFAULT = "IEEE 1547 default (initial weights)"
MULTIPHASE_LINEAR = "Linear (fixed point)"
MSE_COLUMN = "mean (v-1)^2 (p.u.^2)"


# ---- targets, settings and the output folder ---------------------------------------------


@dataclasses.dataclass(frozen=True)
class Target:
    """What `neogrid reproduce --feeder NAME` runs on.

    **Fields:** `name`, `feeder`, `description`, `paper` (compare with the paper's tables),
    `scaled_perturbation` (see [`neogrid_jax._feeder.FeederSpec`]), `bus_offset` (added to
    pandapower bus indices in plots), `profiles` (SimBench: the year, else `None`).
    """

    name: str
    feeder: Feeder | MultiphaseFeeder
    description: str
    paper: bool
    scaled_perturbation: bool
    bus_offset: int
    profiles: Profiles | None = None

    @property
    def default_rule(self) -> str:
        return PAPER_DEFAULT if self.profiles is None and not self.multiphase else SIMBENCH_DEFAULT

    @property
    def multiphase(self) -> bool:
        return isinstance(self.feeder, MultiphaseFeeder)

    @property
    def linear_label(self) -> str:
        """The linear model's row: LinDistFlow, or its multiphase counterpart."""
        return MULTIPHASE_LINEAR if self.multiphase else LIN


def _file_key(label: str) -> str:
    """The file key (`model_<key>.npz`, `rule_<key>.npz`) of a row label."""
    return {NN: "nn", LS: "ls", AC_REFERENCE: "ac"}.get(label, "lin")


def resolve_target(name: str) -> Target:
    """A built-in feeder (`ng.feeder_by_name`'s names: the radial ones, the packaged
    multiphase IEEE feeders), `simbench:CODE` or `opendss:PATH` (any OpenDSS circuit).

    **Raises:**

    `ValueError` naming the known feeders for an unknown name.
    """
    if name.startswith(OPENDSS_PREFIX) or name in MULTIPHASE_NAMES:
        feeder = feeder_by_name(name)
        return Target(name, feeder, _multiphase_description(feeder), False, False, 0)
    if name.startswith(SIMBENCH_PREFIX):
        code = name[len(SIMBENCH_PREFIX) :]
        feeder, profiles = simbench(code)
        desc = (f"SimBench {code} ({feeder.n_bus} buses), a DER at each of the {feeder.n_der} "
                "buses with generators, q_hat = 0.44 x their sn_mva")  # fmt: skip
        return Target(name, feeder, desc, False, False, 0, profiles)
    if name not in FEEDERS:
        raise ValueError(
            f"unknown feeder {name!r}; known: {', '.join(FEEDERS)}, "
            f"{', '.join(MULTIPHASE_NAMES)}, {SIMBENCH_PREFIX}CODE, or {OPENDSS_PREFIX}PATH"
        )
    spec = FEEDERS[name]
    return Target(name, spec.build(), spec.description, spec.paper, spec.scaled_perturbation,
                  spec.bus_offset)  # fmt: skip


def _multiphase_description(feeder: MultiphaseFeeder) -> str:
    n_ll = int(np.sum(np.asarray(feeder.port_b) >= 0))
    ports = f"{feeder.n_node} nodes" + (f", {n_ll} of its {feeder.n_port} ports line to line"
                                        if n_ll else "")  # fmt: skip
    sites = ("node to ground" if np.all(np.asarray(feeder.der_b) < 0) else "line to line"
             if np.all(np.asarray(feeder.der_b) >= 0) else "node to ground or line to line")  # fmt: skip
    return (
        f"OpenDSS circuit {feeder.name} ({ports}), {feeder.n_der} single-phase DERs "
        f"({sites}) where the loads connect, q_hat = 0.44 x their kVA, with PV"
    )


def settings_for(feeder_name: str, seed: int, quick: bool) -> dict:
    """All settings of a run (what the cache is keyed on)."""
    s = dict(
        cache_format=CACHE_FORMAT, feeder=feeder_name, seed=int(seed), quick=bool(quick),
        mlp_hidden=64, mlp_steps=3000 if quick else 20_000, mlp_batch=512, mlp_lr=1e-3,
        vvc_lr=1e-3, vvc_eps=0.1,
    )  # fmt: skip
    if feeder_name.startswith(SIMBENCH_PREFIX):
        s.update(
            n_train_steps=3000 if quick else 20_000,  # surrogate data, from training weeks
            n_test_steps=1000 if quick else 4000,  # Table 1, from held-out weeks
            hold_out_every=4, hold_out_offset=3,
            vvo_hot_steps=12 if quick else 96, vvo_random_steps=12 if quick else 96,
            vvo_workers=1 if quick else 2,
            vvc_train_steps=128 if quick else 512, vvc_epochs=4 if quick else 60, vvc_batch=32,
        )  # fmt: skip
    elif feeder_name.startswith(OPENDSS_PREFIX) or feeder_name in MULTIPHASE_NAMES:
        s.update(
            n_dataset1=3000 if quick else 20_000, n_dataset2=100, load_spread=0.5, pv_ratio=1.0,
            vvo_scenarios=4 if quick else 20, vvo_workers=1 if quick else 2,
            vvc_epochs=5 if quick else 60, vvc_batch=16,
        )  # fmt: skip
    else:
        s.update(
            n_dataset1=3000 if quick else 20_000, n_dataset2=100, vvo_scenarios=4 if quick else 20,
            vvo_workers=1, vvc_epochs=20 if quick else 500, vvc_batch=16,
        )  # fmt: skip
    return s


class OutputError(OSError):
    """The output directory cannot be created or written."""


def prepare_output(out: str | Path) -> Path:
    """Create the output directory and check that it is writable (the one probe)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"cannot write to output directory {str(out)!r}: {e}") from e
    return out


# ---- the stage driver --------------------------------------------------------------------


# Packages whose versions can change a result (the library itself first).
VERSIONED = ("neogrid-jax", "jax", "jaxlib", "equinox", "optax", "optimistix", "lineax",
             "numpy", "pandapower", "cvxpy", "highspy", "simbench", "dss-python")  # fmt: skip


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _versions() -> dict:
    out = {pkg: _version(pkg) for pkg in VERSIONED}
    out["python"] = platform.python_version()
    return out


@functools.cache
def _code_digest() -> str:
    """A SHA-256 digest of the package's own files (its code and packaged circuits), so
    that an edited checkout never reuses results of other code under the same version."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.suffix != ".pyc"):
        h.update(str(path.relative_to(root)).encode())
        h.update(file_digest(path).encode())
    return h.hexdigest()


def _profiles_digest(profiles: Profiles | None) -> str | None:
    if profiles is None:
        return None
    arrays = (np.asarray(profiles.p), np.asarray(profiles.q), np.asarray(profiles.step))
    return json_digest(dict(arrays=array_digest(*arrays), start=profiles.start,
                            step_seconds=int(profiles.step_seconds)))  # fmt: skip


def cache_key(target: Target, settings: dict) -> dict:
    """Everything a run's results depend on, as the first stage's cache key.

    **Returns:**

    A JSON-ready dict: `settings`, `feeder` (the feeder's complete fingerprint), `profiles`
    (a digest of the year's arrays and time axis, `None` without profiles), `code` (a
    digest of the package's files) and `versions` (the library's and its numerical
    dependencies').
    """
    return dict(settings=settings, feeder=target.feeder.fingerprint(),
                profiles=_profiles_digest(target.profiles), code=_code_digest(),
                versions=_versions())  # fmt: skip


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
                self.log(f"[{name}] inputs changed ({', '.join(changed) or 'earlier stages'}); "
                         "recomputing it")  # fmt: skip
                return None
            for file, expected in record.get("files", {}).items():
                if file_digest(self.out / file) != expected:
                    raise ValueError(f"{file} does not match its digest")
            return record, load(record)
        except (ValueError, KeyError, OSError, TypeError, AttributeError) as e:
            self.log(f"[{name}] cache unusable ({e}); recomputing it")
            return None

    def run(self, name: str, compute: Callable[[], tuple[dict, object]],
            load: Callable[[dict], object]) -> tuple[dict, object]:  # fmt: skip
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
        record, value = compute()
        record = dict(record, key=self.chain, cache_key=self.key, stage=name,
                      seconds=time.perf_counter() - t0)  # fmt: skip
        record["files"] = {f: file_digest(self.out / f) for f in record.get("files", ())}
        record["record_digest"] = json_digest(record)
        atomic_write_text(self._record_path(name), json.dumps(record, indent=2, sort_keys=True))
        self.files.update(record["files"])
        self.cached[name], self.timings[name] = False, record["seconds"]
        self.log(f"[{name}] {record['summary']} ({record['seconds']:.1f} s)")
        return record, value


@dataclasses.dataclass(frozen=True)
class Run:
    """The context every stage reads: target, settings, output folder, progress bars."""

    target: Target
    settings: dict
    out: Path
    progress: bool | None

    @property
    def feeder(self) -> Feeder:
        return self.target.feeder

    @property
    def seed(self) -> int:
        return self.settings["seed"]


@dataclasses.dataclass(frozen=True)
class Scenarios:
    """What the data stage hands on: surrogate data, and the VVO and VVC scenarios.

    `vvc_test_steps` (SimBench) are the held-out rows' time steps; `profile_vvo` and
    `profile_vvc` index the scenario whose voltage profile is plotted.
    """

    train1: Dataset
    test1: Dataset
    vvo: tuple[np.ndarray, np.ndarray]
    vvc_train: tuple[np.ndarray, np.ndarray]
    vvc_test: tuple[np.ndarray, np.ndarray]
    note: str
    profile_vvo: int = 0
    profile_vvc: int = 0
    vvc_test_steps: np.ndarray | None = None


# ---- stage: data ---------------------------------------------------------------------------


def _data_paper(run: Run) -> tuple[dict, Scenarios]:
    s, feeder = run.settings, run.feeder
    if run.target.multiphase:  # per-node load variation and PV, exact unbalanced voltages
        kw = dict(load_spread=s["load_spread"], pv_ratio=s["pv_ratio"])
        d1 = multiphase_dataset(feeder, s["n_dataset1"], seed=run.seed, **kw)
        d2 = multiphase_dataset(feeder, s["n_dataset2"], seed=run.seed + 1, random_vars=False,
                                **kw)  # fmt: skip
    else:
        q_scale = der_load_scale(feeder) if run.target.scaled_perturbation else None
        d1 = make_dataset(feeder, s["n_dataset1"], seed=run.seed, q_scale=q_scale)
        d2 = make_dataset(feeder, s["n_dataset2"], seed=run.seed + 1, q_perturbation=None)
    d1.save(run.out / "dataset1.npz")
    d2.save(run.out / "dataset2.npz")
    rec = dict(summary=f"dataset 1: {len(d1)} scenarios, dataset 2: {len(d2)} scenarios",
               files=["dataset1.npz", "dataset2.npz"])  # fmt: skip
    return rec, _paper_scenarios(run, d1, d2)


def _paper_scenarios(run: Run, d1: Dataset, d2: Dataset) -> Scenarios:
    train1, test1 = d1.split(int(round(0.8 * len(d1))))
    train2, test2 = d2.split(80)
    if run.settings["quick"]:
        test2 = test2.subset(slice(0, run.settings["vvo_scenarios"]))
    pq = (np.asarray(test2.p), np.asarray(test2.q))
    note = f"{len(test2)} test scenarios of dataset 2 (samples 80..{79 + len(test2)})"
    return Scenarios(train1, test1, pq, (np.asarray(train2.p), np.asarray(train2.q)), pq, note)


def _load_paper(run: Run, record: dict) -> Scenarios:
    feeder = run.feeder
    return _paper_scenarios(run, load_dataset(run.out / "dataset1.npz", feeder),
                            load_dataset(run.out / "dataset2.npz", feeder))  # fmt: skip


def _uncontrolled_vmax(feeder, rows: Profiles, what: str) -> np.ndarray:
    """The highest uncontrolled bus voltage of every row; a `SolveError` naming the steps
    whose power flow fails (a NaN must never be taken for the hottest step)."""
    sol = power_flow(feeder, rows.p, rows.q)
    ok = np.asarray(sol.converged)
    if not ok.all():
        bad = np.asarray(rows.step)[~ok]
        raise SolveError(
            f"The uncontrolled power flow of {bad.size} {what} quarter-hours does not converge "
            f"(steps {bad[:5].tolist()}{' ...' if bad.size > 5 else ''}); every held-out "
            "step is evaluated, so the year cannot be used as it is."
        )
    return np.max(np.asarray(sol.v), axis=1)


def _select_simbench(run: Run, train: Profiles, test: Profiles) -> dict[str, np.ndarray]:
    """Row indices (into the year) of every scenario set the later stages use."""
    s, feeder = run.settings, run.feeder
    rng = np.random.default_rng(run.seed + 3)
    pick = lambda prof, n: np.sort(rng.choice(np.asarray(prof.step), n, replace=False))  # noqa: E731
    vmax = _uncontrolled_vmax(feeder, test, "held-out")
    days = test.day()
    hot_day = days[int(np.argmax(vmax))]
    in_day = days == hot_day
    hot = np.asarray(test.step)[in_day]
    hot = hot[np.argsort(-vmax[in_day])][: s["vvo_hot_steps"]] if s["quick"] else hot
    others = test.subset(~in_day)
    return dict(
        train1=pick(train, s["n_train_steps"]), test1=pick(test, s["n_test_steps"]),
        vvo=np.concatenate([np.sort(hot), pick(others, s["vvo_random_steps"])]),
        vvc_train=pick(train, s["vvc_train_steps"]), vvc_test=np.asarray(test.step),
        hot_day=np.array([hot_day]),
    )  # fmt: skip


def _simbench_scenarios(run: Run, sel: dict, train1: Dataset, test1: Dataset) -> Scenarios:
    year = run.target.profiles
    pq = lambda idx: (np.asarray(year.p)[idx], np.asarray(year.q)[idx])  # noqa: E731
    hot = int(np.argmax(_uncontrolled_vmax(run.feeder, year.subset(sel["vvo"]), "VVO")))
    n_hot = len(sel["vvo"]) - run.settings["vvo_random_steps"]
    note = (f"{len(sel['vvo'])} held-out quarter-hours: {n_hot} of day {int(sel['hot_day'][0])} "
            f"(the held-out day with the highest uncontrolled voltage) and "
            f"{run.settings['vvo_random_steps']} random others")  # fmt: skip
    return Scenarios(train1, test1, pq(sel["vvo"]), pq(sel["vvc_train"]), pq(sel["vvc_test"]),
                     note, hot, int(np.searchsorted(sel["vvc_test"], sel["vvo"][hot])),
                     sel["vvc_test"])  # fmt: skip


def _data_simbench(run: Run) -> tuple[dict, Scenarios]:
    s, feeder, year = run.settings, run.feeder, run.target.profiles
    train, test = year.split_weeks(s["hold_out_every"], s["hold_out_offset"])
    sel = _select_simbench(run, train, test)
    d1 = profile_dataset(feeder, year.subset(sel["train1"]), seed=run.seed)
    t1 = profile_dataset(feeder, year.subset(sel["test1"]), seed=run.seed + 1)
    d1.save(run.out / "dataset1.npz")
    t1.save(run.out / "test1.npz")
    atomic_savez(run.out / "selection.npz", {"kind": "neogrid-selection"}, **sel)
    summary = (f"{len(train)} training / {len(test)} held-out quarter-hours; surrogate data "
               f"{len(d1)} + {len(t1)} with random DER vars; VVO {len(sel['vvo'])}, VVC "
               f"training {len(sel['vvc_train'])}, VVC test {len(sel['vvc_test'])} quarter-hours")  # fmt: skip
    rec = dict(summary=summary, files=["dataset1.npz", "test1.npz", "selection.npz"])
    return rec, _simbench_scenarios(run, sel, d1, t1)


def _load_simbench(run: Run, record: dict) -> Scenarios:
    _, sel = read_npz(run.out / "selection.npz", "selection")
    return _simbench_scenarios(run, sel, load_dataset(run.out / "dataset1.npz", run.feeder),
                               load_dataset(run.out / "test1.npz", run.feeder))  # fmt: skip


# ---- stage: surrogates (Table 1) ---------------------------------------------------------


def _surrogates(run: Run, sc: Scenarios) -> tuple[dict, dict]:
    s = run.settings
    linear = MultiphaseLinear(run.feeder) if run.target.multiphase else LinDistFlow(run.feeder)
    models = {run.target.linear_label: linear, LS: fit_least_squares(sc.train1)}
    models[NN], hist = fit_mlp(sc.train1, hidden=s["mlp_hidden"], key=jax.random.PRNGKey(run.seed),
                               steps=s["mlp_steps"], batch_size=s["mlp_batch"],
                               learning_rate=s["mlp_lr"], progress=run.progress,
                               return_history=True)  # fmt: skip
    for label, m in models.items():
        save_model(run.out / f"model_{_file_key(label)}.npz", m)
    table = surrogate_table(models, sc.test1)
    mse = table.column("voltage MSE (p.u.^2)")
    rec = dict(table=table.as_dict(), nn_history=[float(h) for h in hist],
               files=[f"model_{k}.npz" for k in _FILE_KEYS.values()],
               summary="test MSE " + ", ".join(f"{k} {v:.2e}" for k, v in mse.items()))  # fmt: skip
    return rec, models


def _load_surrogates(run: Run, record: dict) -> dict:
    labels = (run.target.linear_label, LS, NN)
    return {label: load_model(run.out / f"model_{_file_key(label)}.npz", run.feeder)
            for label in labels}  # fmt: skip


# ---- stage: VVO (Table 2) ----------------------------------------------------------------


def _vvo(run: Run, sc: Scenarios, models: dict) -> tuple[dict, dict]:
    simbench_run = run.target.profiles is not None
    lin = run.target.linear_label
    table, details = evaluate_vvo(run.feeder, {lin: models[lin], LS: models[LS], NN: models[NN]},
                                  *sc.vvo, workers=run.settings["vvo_workers"],
                                  limits=simbench_run, progress=run.progress)  # fmt: skip
    arrays = {}
    for i, dd in enumerate(details.values()):
        arrays[f"q_g_{i}"], arrays[f"v_{i}"] = np.asarray(dd["q_g"]), np.asarray(dd["v"])
    atomic_savez(run.out / "vvo.npz", {"labels": list(details)}, **arrays)
    mean = table.column("mean |v-1| (%)")
    nn = details[NN]
    rec = dict(table=table.as_dict(), scenarios=sc.note, files=["vvo.npz"],
               gap_to_reference_pct={k: mean[k] - mean[AC_REFERENCE] for k in mean},
               binaries=dict(interval=float(np.mean(nn["n_binary_interval"])),
                             solved=float(np.mean(nn["n_binary"]))),
               fallbacks={k: d["fallbacks"] for k, d in details.items()},
               summary="mean |v-1| " + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()))  # fmt: skip
    return rec, {label: details[label]["v"] for label in details}


def _load_vvo(run: Run, record: dict) -> dict:
    meta, arrays = read_npz(run.out / "vvo.npz", "VVO results")
    return {label: arrays[f"v_{i}"] for i, label in enumerate(meta["labels"])}


# ---- stage: VVC (Table 3) ----------------------------------------------------------------


def _vvc_rules(run: Run, sc: Scenarios, models: dict) -> tuple[dict, dict, dict]:
    s = run.settings
    lin = run.target.linear_label
    rule_models = {NN: models[NN], LS: models[LS], lin: models[lin], AC_REFERENCE: "ac"}
    rules, histories, seconds = {}, {}, {}
    for label, m in rule_models.items():
        rules[label], hist = train_vvc(m, run.feeder, sc.vvc_train, epochs=s["vvc_epochs"],
                                       batch_size=s["vvc_batch"], learning_rate=s["vvc_lr"],
                                       eps=s["vvc_eps"], key=jax.random.PRNGKey(run.seed + 2),
                                       progress=run.progress)  # fmt: skip
        histories[label], seconds[label] = hist["loss"], hist["seconds"]
        save_model(run.out / f"rule_{_file_key(label)}.npz", rules[label])
    rules[run.target.default_rule] = ieee1547_default(run.feeder, s["vvc_eps"])
    return rules, histories, seconds


def _vvc(run: Run, sc: Scenarios, models: dict) -> tuple[dict, dict]:
    eps, simbench_run = run.settings["vvc_eps"], run.target.profiles is not None
    rules, histories, seconds = _vvc_rules(run, sc, models)
    stats = {label: dict(spectral_radius=float(spectral_radius(r, run.feeder)),
                         violations=check_rule(r, run.feeder, eps),
                         active=active_constraints(r, run.feeder, eps))
             for label, r in rules.items()}  # fmt: skip
    for label, st in stats.items():
        if any(st["violations"].values()):
            raise RuntimeError(f"Rule {label!r} violates its constraints: {st['violations']}")
    table, volts = evaluate_vvc(run.feeder, rules, sc.vvc_test, eps=eps, limits=simbench_run)
    if simbench_run:  # the training loss beside the reported metric
        mse = {k: (float(np.mean((v - 1) ** 2)),) for k, v in volts.items()}
        table = dataclasses.replace(
            table, columns=(*table.columns, MSE_COLUMN), formats=(*table.formats, ".3e"),
            rows=tuple((k, (*vals, *mse[k])) for k, vals in table.rows),
        )  # fmt: skip
    bands = {f"vmax_{i}": v.max(axis=1) for i, v in enumerate(volts.values())}
    bands.update({f"vmin_{i}": v.min(axis=1) for i, v in enumerate(volts.values())})
    bands.update({f"profile_{i}": v[sc.profile_vvc] for i, v in enumerate(volts.values())})
    atomic_savez(run.out / "vvc.npz", {"labels": list(volts)}, **bands)
    mean = table.column("mean |v-1| (%)")
    rec = dict(table=table.as_dict(), histories=histories, train_seconds=seconds, rules=stats,
               gap_to_ac_trained_pct={k: mean[k] - mean[AC_REFERENCE] for k in mean},
               files=[f"rule_{k}.npz" for k in RULE_KEYS.values()] + ["vvc.npz"],
               summary="trained in " + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items())
               + "; mean |v-1| " + ", ".join(f"{k} {v:.2f}%" for k, v in mean.items()))  # fmt: skip
    return rec, (rules, _bands(volts.keys(), bands))


def _bands(labels, arrays) -> dict:
    return {label: {k: arrays[f"{k}_{i}"] for k in ("vmax", "vmin", "profile")}
            for i, label in enumerate(labels)}  # fmt: skip


def _load_vvc(run: Run, record: dict) -> tuple[dict, dict]:
    labels = (NN, LS, run.target.linear_label, AC_REFERENCE)
    rules = {label: load_model(run.out / f"rule_{_file_key(label)}.npz") for label in labels}
    rules[run.target.default_rule] = ieee1547_default(run.feeder, run.settings["vvc_eps"])
    meta, arrays = read_npz(run.out / "vvc.npz", "VVC results")
    return rules, _bands(meta["labels"], arrays)


# ---- the run -------------------------------------------------------------------------------


def run_reproduce(feeder_name: str = "ieee33", out: str | Path = "results", *, seed: int = 0,
                  quick: bool = False, force: bool = False, progress: bool | None = None,
                  log: Callable[[str], None] = print) -> dict:  # fmt: skip
    """Run the whole pipeline; returns the `results.json` content.

    **Arguments:**

    - `feeder_name`: a built-in feeder (`"ieee33"`, ...) or `"simbench:CODE"`.
    - `out`: the output directory (cache, `results.json`, `report.md`, PNG plots).
    - `seed`: the single integer every dataset and key derives from.
    - `quick`: smaller data and fewer epochs, the same code paths.
    - `force`: recompute every stage.
    - `progress`: progress bars (default: only on a terminal).
    - `log`: where the one line per stage (and the summary) goes.

    **Raises:**

    `ValueError` for an unknown feeder; [`OutputError`][] if `out` is not writable.
    """
    t_start = time.perf_counter()
    target = resolve_target(feeder_name)
    out = prepare_output(out)
    settings = settings_for(feeder_name, seed, quick)
    run = Run(target, settings, out, progress)
    cache = StageCache(out, cache_key(target, settings), force, log)
    paper = target.profiles is None
    _, sc = cache.run("data", lambda: (_data_paper if paper else _data_simbench)(run),
                      lambda r: (_load_paper if paper else _load_simbench)(run, r))  # fmt: skip
    rec1, models = cache.run("surrogates", lambda: _surrogates(run, sc),
                             lambda r: _load_surrogates(run, r))  # fmt: skip
    rec2, vvo_v = cache.run("vvo", lambda: _vvo(run, sc, models), lambda r: _load_vvo(run, r))
    rec3, (rules, bands) = cache.run("vvc", lambda: _vvc(run, sc, models),
                                     lambda r: _load_vvc(run, r))  # fmt: skip
    t0 = time.perf_counter()
    from ._reporting import plots, report, results_json

    plots(run, sc, models, vvo_v, rules, bands, rec1, rec3)
    results = results_json(run, rec1, rec2, rec3, cache, _versions(), _device())
    results["timings"]["report"] = time.perf_counter() - t0
    results["wall_seconds"] = time.perf_counter() - t_start
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True))
    text = report(results)
    atomic_write_text(out / "report.md", text)
    log(f"[report] wrote {out / 'results.json'}, {out / 'report.md'} and the plots "
        f"({results['wall_seconds']:.1f} s in all)")  # fmt: skip
    for key in ("table1", "table2", "table3"):
        log("\n" + Table.from_dict(results["tables"][key]).markdown())
    return results


def _device() -> dict:
    d = jax.devices()[0]
    return dict(platform=d.platform, kind=getattr(d, "device_kind", str(d)),
                count=jax.device_count(), host=platform.node(), cpu=platform.processor())  # fmt: skip
