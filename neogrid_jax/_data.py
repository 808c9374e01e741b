"""Datasets of net loads and exact voltages (CONVENTIONS.md section 3)."""

from __future__ import annotations

import functools
import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float

from ._grids.base import AbstractFeeder
from ._grids.multiphase import MultiphaseFeeder, branch_sites
from ._grids.radial import Feeder
from ._io import array_digest, atomic_savez, read_checked
from ._powerflow.base import exact_power_flow
from ._profiles import Profiles
from ._sharding import gather

FORMAT_VERSION = 1


class Scenarios(eqx.Module):
    """Scenarios of net loads: the one form the VVC functions take.

    **Fields:**

    - `p`, `q`: net loads (MW / MVAr, consumption positive), `(B, N)`.
    - `load_scale`: `(B, L)` multipliers of a multiphase feeder's own load elements, for
        the exact power flow (see [`neogrid_jax.exact_power_flow`][]); `None` elsewhere.

    [`Scenarios.of`][neogrid_jax.Scenarios.of] makes one from the other forms the
    functions accept as well: a [`neogrid_jax.Dataset`][] (its `p`, `q`), a `(p, q)` pair,
    a `(p, q, load_scale)` triple, or a [`neogrid_jax.Profiles`][] (its rows).
    """

    p: Float[Array, "batch n"]
    q: Float[Array, "batch n"]
    load_scale: Float[Array, "batch l"] | None = None

    @classmethod
    def of(cls, scenarios) -> Scenarios:
        """`scenarios` as `Scenarios`: itself, a `Dataset`'s or `Profiles`' loads, or a
        `(p, q)` pair or `(p, q, load_scale)` triple; `ValueError` naming `scenarios` for
        anything else."""
        if isinstance(scenarios, Scenarios):
            return scenarios
        if isinstance(scenarios, Dataset):
            return cls(scenarios.p, scenarios.q)
        if isinstance(scenarios, Profiles):
            return cls(scenarios.p, scenarios.q, scenarios.load_scale)
        try:
            p, q, *rest = scenarios
        except (TypeError, ValueError):
            rest = [None, None]
        if len(rest) > 1:
            raise ValueError(
                "`scenarios` must be a Scenarios, a Dataset, a Profiles, a (p, q) "
                "pair or a (p, q, load_scale) triple."
            )
        return cls(p, q, rest[0] if rest else None)


class Dataset(eqx.Module):
    """Scenarios of net loads with their exact AC power-flow voltages.

    **Fields:**

    - `p`, `q`: net loads (MW / MVAr), shape `(n_samples, N)`.
    - `v`: exact voltage magnitudes (p.u.), shape `(n_samples, N)`.
    - `feeder_name`, `feeder_hash`: the feeder it was made for.
    - `seed`: the seed it was generated from.
    - `recipe`: the generation settings (a dict, stored as sorted items).
    """

    p: Float[Array, "samples n"]
    q: Float[Array, "samples n"]
    v: Float[Array, "samples n"]
    feeder_name: str = eqx.field(static=True)
    feeder_hash: str = eqx.field(static=True)
    seed: int = eqx.field(static=True)
    recipe: tuple[tuple[str, Any], ...] = eqx.field(static=True)

    def __check_init__(self):
        shapes = {np.shape(self.p), np.shape(self.q), np.shape(self.v)}
        if len(shapes) != 1 or len(np.shape(self.p)) != 2:
            raise ValueError(
                "`p`, `q` and `v` must be 2-D arrays of one shape (samples, N); got "
                f"{np.shape(self.p)}, {np.shape(self.q)}, {np.shape(self.v)}."
            )

    def __len__(self) -> int:
        return int(np.shape(self.p)[0])

    @property
    def n_bus(self) -> int:
        """Number of buses N (the dataset's columns)."""
        return int(np.shape(self.p)[1])

    def subset(self, index) -> Dataset:
        """The samples selected by `index` (a slice or integer array)."""
        return Dataset(
            self.p[index],
            self.q[index],
            self.v[index],
            self.feeder_name,
            self.feeder_hash,
            self.seed,
            self.recipe,
        )

    def split(self, n_train: int | float = 0.8) -> tuple[Dataset, Dataset]:
        """Split in order into (train, test).

        **Arguments:**

        - `n_train`: the number of training samples, or a fraction in (0, 1).

        **Returns:**

        `(train, test)`; both non-empty.
        """
        n = len(self)
        k = int(round(n_train * n)) if isinstance(n_train, float) else int(n_train)
        if not (0 < k < n):
            raise ValueError(
                f"`n_train` must leave both splits non-empty: got {n_train} for {n} samples."
            )
        return self.subset(slice(0, k)), self.subset(slice(k, n))

    def save(self, path: str | os.PathLike) -> None:
        """Save as `.npz` (no pickle), atomically."""
        p, q, v = (np.asarray(a) for a in (self.p, self.q, self.v))
        meta = dict(
            kind="neogrid-dataset",
            format=FORMAT_VERSION,
            feeder_name=self.feeder_name,
            feeder_hash=self.feeder_hash,
            seed=self.seed,
            recipe=dict(self.recipe),
            digest=array_digest(p, q, v),
        )
        atomic_savez(path, meta, p=p, q=q, v=v)


def _local(x):
    """`x` as an array this process holds whole (gathered only if it spans other hosts)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return jnp.asarray(gather(x))
    return x


def _recipe(d: dict) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items()))


def _solved(
    feeder: AbstractFeeder,
    p,
    q,
    *,
    seed: int,
    recipe: dict,
    mesh,
    what: str,
    hint: str = "",
    load_scale=None,
) -> Dataset:
    """The exact voltages of every scenario, checked, packed with the recipe: the one tail
    of every dataset builder."""
    p, q = jnp.asarray(p), jnp.asarray(q)
    extra = {} if load_scale is None else {"load_scale": jnp.asarray(load_scale)}
    sol = exact_power_flow(feeder, p, q, mesh=mesh, **extra)
    ok = gather(sol.converged)
    if not ok.all():
        raise ValueError(f"{int((~ok).sum())} of {p.shape[0]} {what} did not converge{hint}.")
    return Dataset(
        p, q, _local(sol.v), feeder.name, feeder.fingerprint(), int(seed), _recipe(recipe)
    )


def load_dataset(path: str | os.PathLike, feeder: AbstractFeeder | None = None) -> Dataset:
    """Load a dataset saved by [`neogrid_jax.Dataset.save`][].

    **Arguments:**

    - `path`: the `.npz` file.
    - `feeder`: if given, the dataset must have been made for this feeder.

    **Returns:**

    The [`neogrid_jax.Dataset`][].

    **Raises:**

    `ValueError` for a truncated or corrupted file, or one made for another feeder.
    """
    meta, (p, q, v) = read_checked(path, "dataset", "neogrid-dataset", ("p", "q", "v"), feeder)
    return Dataset(
        jnp.asarray(p),
        jnp.asarray(q),
        jnp.asarray(v),
        meta["feeder_name"],
        meta["feeder_hash"],
        int(meta["seed"]),
        _recipe(meta["recipe"]),
    )


def sample_loads(
    feeder: Feeder,
    n_samples: int,
    *,
    seed: int,
    load_spread: float = 0.1,
    q_perturbation: tuple[float, float] | None = (-0.8, 0.2),
    q_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Random net loads: `p_nom (1 + u)`, `q_nom (1 + u') + q_scale w` (see `make_dataset`)."""
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer, got {n_samples}.")
    if not (0 <= load_spread < 1):
        raise ValueError(f"`load_spread` must lie in [0, 1), got {load_spread}.")
    n = feeder.n_bus
    if q_scale is not None:
        q_scale = _q_scale(q_scale, n)
    rng = np.random.default_rng(seed)
    p_nom = np.asarray(feeder.p_nom)
    q_nom = np.asarray(feeder.q_nom)
    u = rng.uniform(-load_spread, load_spread, size=(n_samples, n))
    u2 = rng.uniform(-load_spread, load_spread, size=(n_samples, n))
    p = p_nom * (1 + u)
    q = q_nom * (1 + u2)
    if q_perturbation is not None:
        lo, hi = map(float, q_perturbation)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(
                f"`q_perturbation` must be a finite (low, high) pair, got {q_perturbation}."
            )
        w = rng.uniform(lo, hi, size=(n_samples, n))
        q = q + (w if q_scale is None else w * q_scale)
    return p, q


def _q_scale(q_scale, n) -> np.ndarray:
    s = np.asarray(q_scale, dtype=np.float64)
    if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError(f"`q_scale` must be a non-negative finite array of shape ({n},).")
    return s


def make_dataset(
    feeder: Feeder,
    n_samples: int,
    *,
    seed: int = 0,
    load_spread: float = 0.1,
    q_perturbation: tuple[float, float] | None = (-0.8, 0.2),
    q_scale: np.ndarray | None = None,
    mesh: Mesh | None = None,
) -> Dataset:
    """Generate scenarios and their exact AC voltages (CONVENTIONS.md section 3).

    Per sample and bus, independently: `p = p_nom (1 + u)`, `q = q_nom (1 + u')` with
    `u, u' ~ U(-load_spread, load_spread)`; then, unless `q_perturbation` is `None`,
    `q += q_scale w` with `w ~ U(*q_perturbation)` MVAr. `q_scale` (per bus) defaults
    to 1, the paper's recipe; feeders other than IEEE 33 scale it to their loads. Dataset
    1 (surrogate training) is the default; dataset 2 (VVO/VVC) is `q_perturbation=None`.
    Same seed, same bytes.

    **Arguments:**

    - `feeder`: the feeder.
    - `n_samples`: number of scenarios.
    - `seed`: the integer seed of the numpy generator.
    - `load_spread`: relative load perturbation (0.1 = +-10 %).
    - `q_perturbation`: range of the additive reactive perturbation (MVAr), or `None`.
    - `q_scale`: optional per-bus multiplier of that perturbation, shape `(N,)`.
    - `mesh`: a `jax.sharding.Mesh` whose devices share the power flows (default: every
        local device). The sampling is seeded numpy, so the dataset does not depend on it.

    **Returns:**

    A [`neogrid_jax.Dataset`][].

    **Raises:**

    `ValueError` if some scenario's power flow does not converge.
    """
    if q_scale is not None:
        q_scale = _q_scale(q_scale, feeder.n_bus)
    p, q = sample_loads(
        feeder,
        n_samples,
        seed=seed,
        load_spread=load_spread,
        q_perturbation=q_perturbation,
        q_scale=q_scale,
    )
    recipe = dict(
        load_spread=float(load_spread),
        q_perturbation=None if q_perturbation is None else tuple(float(a) for a in q_perturbation),
        n_samples=int(n_samples),
    )
    if q_scale is not None and q_perturbation is not None:
        recipe["q_scale"] = tuple(float(a) for a in q_scale)
    return _solved(
        feeder,
        p,
        q,
        seed=seed,
        recipe=recipe,
        mesh=mesh,
        what="scenarios",
        hint="; reduce the perturbation or check the feeder",
    )


def profile_dataset(
    feeder: AbstractFeeder,
    profiles: Profiles,
    *,
    seed: int = 0,
    random_vars: bool = True,
    mesh: Mesh | None = None,
) -> Dataset:
    """Scenarios from time series: every row of `profiles`, with exact AC voltages.

    With `random_vars` each DER's var injection is drawn uniformly within its VVO limits
    (`q_g ~ U(q_min, q_max)`, independently per row and DER) and taken off the bus's net
    reactive load, so a surrogate learns the region VVO and VVC use; otherwise the
    profiles' own net loads are used. Profiles with a `load_scale` (a multiphase
    circuit's own year) scale the feeder's own loads with their models in the exact
    power flow; `p`, `q` stay the per-port net loads at nominal voltage. Same seed, same
    bytes.

    **Arguments:**

    - `feeder`: the feeder the profiles were aggregated for.
    - `profiles`: a [`neogrid_jax.Profiles`][] (e.g. a `sample` of training weeks).
    - `seed`: the numpy seed of the var setpoints.
    - `random_vars`: draw random DER var setpoints.
    - `mesh`: devices sharing the power flows (default: every local device).

    **Returns:**

    A [`neogrid_jax.Dataset`][] whose `q` is the net reactive load including the DERs'
    injections.

    **Raises:**

    `ValueError` for profiles of another feeder, or if a power flow does not converge.
    """
    if not isinstance(profiles, Profiles):
        raise ValueError(f"`profiles` must be a Profiles, got {type(profiles).__name__}.")
    if profiles.n_bus != feeder.n_bus or not feeder.made_for(profiles.feeder_hash):
        raise ValueError(
            f"`profiles` were aggregated for feeder {profiles.feeder_name!r}, not for "
            f"{feeder.name!r}."
        )
    p = np.asarray(profiles.p, dtype=np.float64)
    q = np.asarray(profiles.q, dtype=np.float64).copy()
    if random_vars:
        rng = np.random.default_rng(seed)
        lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
        q[:, np.asarray(feeder.der_buses)] -= rng.uniform(lo, hi, size=(len(profiles), lo.size))
    recipe = dict(
        source="profiles",
        random_vars=bool(random_vars),
        n_samples=len(profiles),
        first_step=int(np.asarray(profiles.step)[0]),
        start=profiles.start,
    )
    return _solved(
        feeder,
        p,
        q,
        seed=seed,
        recipe=recipe,
        mesh=mesh,
        what="power flows",
        load_scale=profiles.load_scale,
    )


def multiphase_dataset(
    feeder: MultiphaseFeeder,
    n_samples: int,
    *,
    seed: int = 0,
    load_spread: float = 0.5,
    pv_ratio: float = 1.0,
    random_vars: bool = True,
    mesh: Mesh | None = None,
) -> Dataset:
    """Scenarios of a multiphase feeder on per-port vectors, with exact unbalanced voltages.

    The feeder's own loads stay at nominal (with their OpenDSS models); each scenario adds
    per-port constant-power net loads: per port and independently, `u P0_k` and `u' Q0_k`
    with `u, u' ~ U(-load_spread, load_spread)` (`P0_k`, `Q0_k` the nominal power of the
    load branches drawing from port `k`, so a port's load spans 1 -+ `load_spread` of
    nominal), minus PV at every DER port, `U(0, pv_ratio) |S0_k|`, and, with
    `random_vars`, minus each DER's var injection `U(q_min, q_max)`. A load branch draws
    from the port across its two nodes if there is one, else from the port of its first
    node to ground (`feeder.port_names`). Same seed, same bytes.

    **Returns:**

    A [`neogrid_jax.Dataset`][] whose `p`, `q` are the per-port net loads (MW / MVAr) and
    `v` the exact port voltages (p.u.).

    **Raises:**

    `ValueError` for a bad `n_samples` or spreads, or if a power flow does not converge.
    """
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer, got {n_samples}.")
    if not (0 <= load_spread < 1) or not (pv_ratio >= 0):
        raise ValueError("`load_spread` must lie in [0, 1) and `pv_ratio` be non-negative.")
    n = feeder.n_port
    which = branch_sites(feeder.load_a, feeder.load_b, feeder.port_a, feeder.port_b)
    s0 = np.zeros(n, complex)
    np.add.at(s0, which[which >= 0], np.asarray(feeder.load_s)[which >= 0] / 1e6)
    rng = np.random.default_rng(seed)
    p = s0.real * rng.uniform(-load_spread, load_spread, (n_samples, n))
    q = s0.imag * rng.uniform(-load_spread, load_spread, (n_samples, n))
    der = np.asarray(feeder.der_port)
    p[:, der] -= rng.uniform(0.0, pv_ratio, (n_samples, der.size)) * np.abs(s0[der])
    if random_vars:
        lo, hi = np.asarray(feeder.q_min), np.asarray(feeder.q_max)
        q[:, der] -= rng.uniform(lo, hi, (n_samples, der.size))
    recipe = dict(
        source="multiphase",
        load_spread=float(load_spread),
        pv_ratio=float(pv_ratio),
        random_vars=bool(random_vars),
        n_samples=int(n_samples),
    )
    return _solved(feeder, p, q, seed=seed, recipe=recipe, mesh=mesh, what="power flows")


@functools.singledispatch
def scenario_dataset(
    feeder: AbstractFeeder, n_samples: int, *, seed: int, surrogate: bool, recipe: dict
) -> Dataset:
    """The feeder kind's own dataset recipe: what the main job trains surrogates on
    (`surrogate=True`: with the reactive perturbation, or random DER vars) or controls
    (`surrogate=False`: loads alone). `recipe` holds the kind's options (`q_scale` for a
    radial feeder, `load_spread` and `pv_ratio` for a multiphase one)."""
    raise ValueError(f"`feeder` must be a feeder, got {type(feeder).__name__}.")


@scenario_dataset.register
def _(feeder: Feeder, n_samples: int, *, seed: int, surrogate: bool, recipe: dict) -> Dataset:
    if surrogate:
        return make_dataset(feeder, n_samples, seed=seed, q_scale=recipe.get("q_scale"))
    return make_dataset(feeder, n_samples, seed=seed, q_perturbation=None)


@scenario_dataset.register
def _(
    feeder: MultiphaseFeeder, n_samples: int, *, seed: int, surrogate: bool, recipe: dict
) -> Dataset:
    return multiphase_dataset(
        feeder,
        n_samples,
        seed=seed,
        random_vars=surrogate,
        load_spread=recipe["load_spread"],
        pv_ratio=recipe["pv_ratio"],
    )
