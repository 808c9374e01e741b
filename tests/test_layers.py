"""The package's layers, read from its own imports (see docs/design.md).

Each module may import only modules of its own layer or of layers below it, the imports
form no circle, and the optional or slow-to-import third-party packages are imported
inside functions only, in the modules named for them.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "neogrid_jax"  # read, never imported

# Bottom to top. A module's layer is that of the longest prefix listed.
LAYERS = [
    ["_errors", "_io", "_progress", "_highs", "_sharding", "_checks", "_fixed_point", "_devices"],
    ["_grids", "_profiles"],
    ["_powerflow"],
    ["_data", "_surrogates", "_tree_mlp", "_rules", "_metrics", "_serialise", "_forecast"],
    ["_vvo", "_vvc", "_field", "_tool_loops"],
    ["_job"],
    ["_cli"],
    ["__init__", "internal"],
]
# Imported inside functions only, and only in the modules named (optional extras, or slow
# to import and needed by few calls: pandapower takes seconds, and a circuit read from
# OpenDSS never needs it, so `import neogrid_jax` does not import it).
LAZY = {
    "cvxpy": ("_vvo.milp",),
    "dss": ("_grids.opendss_engine",),
    "simbench": ("_grids.simbench",),
    "pandapower": (
        "_grids.pandapower",
        "_grids.packaged",
        "_grids.pandapower_profiles",
        "_grids.pandapower_control",
        "_tool_loops",
        "_field",
    ),
}


def _modules() -> dict[str, ast.Module]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).with_suffix("")
        name = ".".join(rel.parts)
        if name.endswith(".__init__"):
            name = name[: -len(".__init__")]
        out[name] = ast.parse(path.read_text(), str(path))
    return out


def _layer(name: str) -> int:
    head = name.split(".")[0]
    for k, layer in enumerate(LAYERS):
        if head in layer:
            return k
    raise AssertionError(f"module {name!r} is in no layer: add it to LAYERS")


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> list[str]:
    """The package modules a relative `from ... import ...` names."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    target = ".".join([*base, *(node.module.split(".") if node.module else [])])
    return [target] + [f"{target}.{a.name}" if target else a.name for a in node.names]


def _imports(modules):
    """(module, imported package module, at module level?) and third-party imports."""
    internal, external = [], []
    for name, tree in modules.items():
        is_package = (PACKAGE / name.replace(".", "/") / "__init__.py").exists()
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            level = id(node) in top
            if isinstance(node, ast.ImportFrom) and node.level:
                for target in _resolve(name, node, is_package):
                    if target in modules or target == "":
                        internal.append((name, target or "__init__", level))
            elif isinstance(node, ast.ImportFrom | ast.Import):
                mods = (
                    [node.module]
                    if isinstance(node, ast.ImportFrom)
                    else [a.name for a in node.names]
                )
                for mod in mods:
                    external.append((name, mod.split(".")[0], level))
    return internal, external


def test_every_import_goes_down_or_sideways_and_no_module_imports_itself_back():
    modules = _modules()
    internal, _ = _imports(modules)
    assert len(modules) > 30 and len(internal) > 100  # the walk saw the package
    up = [(a, b) for a, b, _ in internal if _layer(b) > _layer(a)]
    assert not up, f"imports from a lower layer to a higher one: {up}"
    lazy = [(a, b) for a, b, level in internal if not level]
    assert not lazy, f"package imports inside functions (hidden circles): {lazy}"
    graph: dict[str, set[str]] = {}
    for a, b, _ in internal:
        if a != b:
            graph.setdefault(a, set()).add(b)
    # no circle: a depth-first search finds no edge back to a module on its stack
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph.get(node, ()):
            if state.get(nxt) == 1:
                raise AssertionError(f"import circle: {' -> '.join([*stack, node, nxt])}")
            if nxt not in state:
                visit(nxt, [*stack, node])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])


def test_optional_and_slow_packages_are_imported_lazily_where_named():
    _, external = _imports(_modules())
    for name, mod, level in external:
        if mod in LAZY:
            assert name in LAZY[mod] and not level, (name, mod)
        else:
            assert level, f"{name} imports {mod} inside a function: import it at the top"
    assert {mod for _, mod, _ in external} >= set(LAZY)  # each is imported somewhere


def test_the_walk_sees_upward_and_function_level_imports():
    src = "from .._job import spec\n\ndef f():\n    from .. import _vvc\n"
    tree = ast.parse(src)
    modules = {"_grids.radial": tree, "_job.spec": ast.parse(""), "_vvc": ast.parse("")}
    internal, _ = _imports(modules)
    assert ("_grids.radial", "_job.spec", True) in internal
    assert ("_grids.radial", "_vvc", False) in internal
    assert _layer("_job.spec") > _layer("_grids.radial")
