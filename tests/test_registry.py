"""Every per-feeder-kind operation is registered for every feeder kind, and documented.

The operations are found, not listed: every `functools.singledispatch` function in the
package whose first argument is `feeder`. A new kind (an `AbstractFeeder` subclass) that
misses one fails here by name, rather than deep in a run with "`feeder` must be a
feeder"; a new operation missing from docs/design.md's table fails too."""

import importlib
import inspect
import pkgutil
from pathlib import Path

import neogrid_jax
from neogrid_jax._grids.base import AbstractFeeder

# Operations whose fallback is a documented default, not an error (the exact VVO forms
# the Jacobian densely where a kind has no sparse linearisation).
OPTIONAL = {"sparse_linearisation"}
DESIGN = Path(__file__).resolve().parents[1] / "docs" / "design.md"


def _operations() -> dict[str, object]:
    found = {}
    for info in pkgutil.walk_packages(neogrid_jax.__path__, "neogrid_jax."):
        module = importlib.import_module(info.name)
        for obj in vars(module).values():
            if not (callable(obj) and hasattr(obj, "registry") and hasattr(obj, "dispatch")):
                continue
            params = list(inspect.signature(obj).parameters)
            if params and params[0] == "feeder" and obj.__module__ == info.name:
                found[obj.__name__] = obj
    return found


def _kinds() -> list[type]:
    out, todo = [], list(AbstractFeeder.__subclasses__())
    while todo:
        k = todo.pop()
        todo += k.__subclasses__()
        if not inspect.isabstract(k) and k.__module__.startswith("neogrid_jax."):
            out.append(k)
    return out


def test_every_kind_has_every_operation():
    ops, kinds = _operations(), _kinds()
    assert len(ops) >= 13 and {k.__name__ for k in kinds} >= {"Feeder", "MultiphaseFeeder"}
    missing = [
        f"{name} for {kind.__name__}"
        for name, op in sorted(ops.items())
        if name not in OPTIONAL
        for kind in kinds
        if op.dispatch(kind) is op.registry[object]
    ]
    assert not missing, f"operations not registered: {missing}"


def test_every_operation_is_in_the_design_notes():
    text = DESIGN.read_text()
    absent = [name for name in sorted(_operations()) if f"`{name}" not in text]
    assert not absent, f"docs/design.md's table of per-kind operations lacks {absent}"
