"""mkdocs hooks: the API reference covers every public name once, and each has a docstring.

`mkdocs build --strict` fails on a broken cross-reference (mkdocs-autorefs); this hook
makes it fail, too, on a public name of `neogrid_jax` (or a public method of a public
class) without a docstring, and on a public name that no page of `docs/reference/`
renders, or that two render. `tests/test_docs.py` runs the same check without mkdocs.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path

DIRECTIVE = re.compile(r"^::: neogrid_jax\.(\w+)\s*$", re.M)


def public_names() -> dict[str, object]:
    import neogrid_jax

    return {n: getattr(neogrid_jax, n) for n in dir(neogrid_jax)
            if not n.startswith("_") and not inspect.ismodule(getattr(neogrid_jax, n))}  # fmt: skip


def _own_methods(cls) -> dict[str, object]:
    """The public functions and properties a class of the package defines itself."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    out = {}
    for klass in cls.__mro__:
        if not klass.__module__.startswith("neogrid_jax"):
            continue
        for name, member in vars(klass).items():
            if name.startswith("_") or name in out or name in fields:
                continue
            if isinstance(member, property | staticmethod | classmethod) or inspect.isfunction(
                member
            ):
                out[name] = member
    return out


def _doc(obj) -> str:
    target = obj.fget if isinstance(obj, property) else getattr(obj, "__func__", obj)
    return (getattr(target, "__doc__", None) or "").strip()


def problems(docs_dir: Path) -> list[str]:
    """What the reference lacks: names without docstrings, unrendered or twice rendered."""
    names = public_names()
    out = []
    for name, obj in sorted(names.items()):
        if not _doc(obj):
            out.append(f"neogrid_jax.{name} has no docstring")
        if inspect.isclass(obj):
            out += [f"neogrid_jax.{name}.{m} has no docstring"
                    for m, member in sorted(_own_methods(obj).items()) if not _doc(member)]  # fmt: skip
    pages: dict[str, list[str]] = {}
    for page in sorted((docs_dir / "reference").glob("*.md")):
        for name in DIRECTIVE.findall(page.read_text()):
            pages.setdefault(name, []).append(page.name)
    out += [f"neogrid_jax.{n} is on no page of docs/reference/" for n in sorted(names)
            if n not in pages]  # fmt: skip
    out += [f"neogrid_jax.{n} is on {len(p)} pages: {p}" for n, p in sorted(pages.items())
            if len(p) > 1]  # fmt: skip
    out += [f"docs/reference/ renders neogrid_jax.{n}, which is not public" for n in sorted(pages)
            if n not in names]  # fmt: skip
    return out


def on_pre_build(config, **kwargs) -> None:
    from mkdocs.exceptions import PluginError

    found = problems(Path(config["docs_dir"]))
    if found:
        raise PluginError("The API reference is incomplete:\n  " + "\n  ".join(found))
