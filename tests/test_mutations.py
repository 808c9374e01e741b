"""The mutation harness (tests/mutations/harness.py) stays true to the code: every entry's
edit matches its file exactly once, so that no entry silently breaks nothing (or more
than it names). Running the mutations themselves takes half an hour: a benchmark."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _harness():
    spec = importlib.util.spec_from_file_location(
        "mutations", ROOT / "tests" / "mutations" / "harness.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_mutation_edit_matches_exactly_once():
    m = _harness()
    assert len(m.MUTATIONS) >= 90
    assert m.anchor_problems(m.MUTATIONS) == []
    names = [e[0] for e in m.MUTATIONS]
    assert len(set(names)) == len(names)  # entries are selected by name


def test_the_anchor_check_names_stale_and_ambiguous_edits(tmp_path):
    m = _harness()
    (tmp_path / "a.py").write_text("x = 1\nx = 1\ny = 2\n")
    entries = [
        ("once", "a.py", [("y = 2", "y = 3")], ""),
        ("twice", "a.py", [("x = 1", "x = 0")], ""),
        ("nowhere", "a.py", [("z = 3", "z = 4")], ""),
        ("no file", "b.py", [("y", "z")], ""),
    ]
    problems = m.anchor_problems(entries, root=str(tmp_path))
    assert [p.split(":")[0] for p in problems] == ["twice", "nowhere", "no file"]
    assert "2 times" in problems[0] and "nowhere" in problems[1]


def test_an_edit_survives_the_formatters_layout():
    """An entry written against one layout matches the same code laid out otherwise (line
    breaks, indentation, a trailing comma) and nothing else, and its broken text replaces
    exactly that code."""
    m = _harness()
    laid_out = "def f(a, b):\n    return g(\n        a,\n        b,\n    )\n\n\nz = g(a, c)\n"
    assert len(m.locate(laid_out, "    return g(a, b)\n")) == 1
    assert m.locate(laid_out, "return g(b, a)") == []
    broken = m.apply(laid_out, "    return g(a, b)\n", "    return g(b, a)\n")
    assert broken == "def f(a, b):\n    return g(b, a)\n\n\nz = g(a, c)\n"
