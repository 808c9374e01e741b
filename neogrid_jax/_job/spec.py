"""What one run of the main job is: its target, its settings, its labels and the paper's
numbers to compare with."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .._errors import OutputError
from .._grids.catalogue import Grid, grid_by_name
from .._grids.multiphase import MultiphaseFeeder
from .._powerflow.linear import linear_model
from .._vvo.batch import AC_REFERENCE

CACHE_FORMAT = 5
# The paper's numbers; its network is the dense one ("NEO-Grid (NN, dense)" here).
PAPER_TABLE1 = {
    "LinDistFlow": 1.95e-4,
    "Linear Regression (LS)": 3.16e-5,
    "NEO-Grid (NN, dense)": 1.81e-6,
}
PAPER_TABLE2 = {
    "NEO-Grid (NN, dense)": (0.94, 28.13, 5.47, 0.00),
    "Linear Regression (LS)": (0.97, 31.25, 10.78, 0.00),
    "LinDistFlow": (1.04, 30.47, 11.72, 0.00),
    "No correction": (5.32, 84.38, 71.88, 65.31),
}
PAPER_TABLE3 = {
    "NEO-Grid (NN, dense)": (3.63, 38.59, 0.00),
    "LinDistFlow": (4.66, 53.12, 28.12),
    "Linear Regression (LS)": (4.55, 50.00, 26.56),
    "Initial weights": (4.76, 53.12, 18.75),
    "No correction": (5.32, 65.31, 43.59),
}
# NN: the topology-aware network (the job's NEO-Grid model); NN_DENSE: the paper's dense one.
NN, NN_DENSE = "NEO-Grid (NN, tree)", "NEO-Grid (NN, dense)"
LS, LIN = "Linear Regression (LS)", "LinDistFlow"
SURROGATES = (LIN, LS, NN_DENSE, NN)
RELU_LABELS = (NN_DENSE, NN)
_FILE_KEYS = {LIN: "lin", LS: "ls", NN_DENSE: "nn", NN: "tree"}
# Trained rules and their file keys (`rule_<key>.npz`): one per surrogate plus the exact AC.
RULE_KEYS = {**_FILE_KEYS, AC_REFERENCE: "ac"}
PAPER_DEFAULT = "Initial weights"
SIMBENCH_DEFAULT = "IEEE 1547 default (initial weights)"
MULTIPHASE_LINEAR = "Linear (fixed point)"
MSE_COLUMN = "mean (v-1)^2 (p.u.^2)"
LINEAR_LABELS = {"LinDistFlow": LIN, "MultiphaseLinear": MULTIPHASE_LINEAR}


@dataclasses.dataclass(frozen=True)
class Target(Grid):
    """What `neogrid reproduce --feeder NAME` runs on: a [`Grid`][] of the catalogue, with
    the job's wording for it (`default_rule`, `linear_label`, `multiphase`)."""

    @property
    def default_rule(self) -> str:
        """The label of the IEEE 1547 default rule's row."""
        return PAPER_DEFAULT if self.recipe == "paper" else SIMBENCH_DEFAULT

    @property
    def multiphase(self) -> bool:
        """Whether the report speaks of nodes and ports rather than buses."""
        return isinstance(self.feeder, MultiphaseFeeder)

    @property
    def linear_label(self) -> str:
        """The linear model's row: LinDistFlow, or its multiphase counterpart."""
        return LINEAR_LABELS[linear_model.dispatch(type(self.feeder)).__name__]


def file_key(label: str) -> str:
    """The file key (`model_<key>.npz`, `rule_<key>.npz`) of a row label."""
    return {NN: "tree", NN_DENSE: "nn", LS: "ls", AC_REFERENCE: "ac"}.get(label, "lin")


def resolve_target(name: str, profiles=None, source=None) -> Target:
    """The catalogue's grid of `name` (see [`neogrid_jax.feeder_by_name`][]; `profiles` a
    profile table for a `pandapower:PATH` network; `source` an OpenDSS circuit's
    recipe, `"year"` or `"random"`) as a target.

    **Raises:**

    `ValueError` naming the known feeders for an unknown name.
    """
    grid = grid_by_name(name, profiles=profiles, source=source)
    return Target(**{f.name: getattr(grid, f.name) for f in dataclasses.fields(grid)})


# The settings of each recipe on top of the common ones: (quick, full) where they differ.
_COMMON = dict(
    mlp_hidden=64,
    mlp_steps=(3000, 20_000),
    mlp_batch=512,
    mlp_lr=1e-3,
    tree_block=32,
    tree_hidden=64,
    tree_steps=(3000, 20_000),
    tree_batch=512,
    tree_lr=3e-3,
    vvc_lr=1e-3,
    vvc_eps=0.1,
)
_RECIPES = {
    "year": dict(
        n_train_steps=(3000, 20_000),  # surrogate data, from training weeks
        n_test_steps=(1000, 4000),  # Table 1, from held-out weeks
        hold_out_every=4,
        hold_out_offset=3,
        vvo_hot_steps=(12, 96),
        vvo_random_steps=(12, 96),
        vvo_workers=(1, 2),
        vvc_train_steps=(128, 512),
        vvc_epochs=(4, 60),
        vvc_batch=32,
    ),
    "multiphase": dict(
        n_dataset1=(3000, 20_000),
        n_dataset2=100,
        load_spread=0.5,
        pv_ratio=1.0,
        vvo_scenarios=(4, 20),
        vvo_workers=(1, 2),
        vvc_epochs=(5, 60),
        vvc_batch=16,
    ),
    "paper": dict(
        n_dataset1=(3000, 20_000),
        n_dataset2=100,
        vvo_scenarios=(4, 20),
        vvo_workers=1,
        vvc_epochs=(20, 500),
        vvc_batch=16,
    ),
}


def settings_for(feeder_name: str, seed: int, quick: bool, recipe: str = "paper") -> dict:
    """All settings of a run (what the cache is keyed on).

    **Arguments:**

    - `feeder_name`: the target's name; `seed`, `quick`: as for the job.
    - `recipe`: the target's recipe (`"paper"`, `"multiphase"` or `"year"`, see
        [`Grid`][]).
    """
    if recipe not in _RECIPES:
        raise ValueError(f"`recipe` must be one of {', '.join(_RECIPES)}, got {recipe!r}.")
    pick = lambda v: v[0 if quick else 1] if isinstance(v, tuple) else v  # noqa: E731
    s = dict(cache_format=CACHE_FORMAT, feeder=feeder_name, seed=int(seed), quick=bool(quick))
    s.update({k: pick(v) for k, v in _COMMON.items()})
    s.update({k: pick(v) for k, v in _RECIPES[recipe].items()})
    return s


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
