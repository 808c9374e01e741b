"""The generated API reference covers every public name once, each with a docstring
(the check `mkdocs build --strict` runs through docs/hooks.py, here without mkdocs)."""

import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", DOCS / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_reference_renders_every_public_name_once_with_its_docstring():
    assert _hooks().problems(DOCS) == []


def test_the_check_finds_what_is_missing(tmp_path):
    """A reference without one page, and a page rendering a name twice or a private one,
    are each named (fails where the check passes anything)."""
    hooks = _hooks()
    (tmp_path / "reference").mkdir()
    pages = sorted((DOCS / "reference").glob("*.md"))
    for page in pages[1:]:
        (tmp_path / "reference" / page.name).write_text(page.read_text())
    (tmp_path / "reference" / "extra.md").write_text(
        "::: neogrid_jax.power_flow\n\n::: neogrid_jax.internal_thing\n"
    )
    found = hooks.problems(tmp_path)
    dropped = hooks.DIRECTIVE.findall(pages[0].read_text())
    assert any("is on no page" in p and dropped[0] in p for p in found)
    assert any("power_flow is on 2 pages" in p for p in found) != ("power_flow" in dropped)
    assert any("internal_thing, which is not public" in p for p in found)
