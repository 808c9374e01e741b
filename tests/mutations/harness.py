"""Tests that can fail: break each guarded behaviour on purpose and run its test.

For every entry below, the repository is copied to a scratch folder, one or two lines of
the package are edited there (the behaviour broken on purpose), and the guarding tests are
run against the copy. A mutation counts as caught only when a guarding test ran and
failed (pytest's JUnit report shows a failure): a selection that collects no test, a
collection error, an error in a fixture, or tests that fail on the clean tree too are
harness errors, reported as such and never as caught. Before any mutation, every entry's
selection is collected (it must hold at least one test) and run once on the clean copy
(it must pass).

Every edit's original text must occur exactly once in its file, as code: a run of
whitespace in it matches any whitespace (or none), and a closing bracket may follow a
trailing comma, so that the formatter's layout never breaks an entry. The harness checks them
all first and exits 2, naming each, if one matches nowhere (the code moved on) or more
than once (the edit would break more than it names). `--check` does only that (the test
suite runs it: tests/test_mutations.py).

Prints a Markdown table; exits non-zero unless every entry is caught.

    python tests/mutations/harness.py [--check] [words to select entries by name]

(`python benchmarks/mutations.py` runs the same.) The entries are in `entries.py`.
"""

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

SRC = str(Path(__file__).resolve().parents[2])
ROOT = os.path.join(tempfile.gettempdir(), "neogrid-mutations")
DST = os.path.join(ROOT, "repo")
IGNORE = shutil.ignore_patterns(
    ".venv",
    ".ci-venv",
    ".git",
    "results",
    "__pycache__",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
)


def _entries():
    path = Path(__file__).with_name("entries.py")
    spec = importlib.util.spec_from_file_location("mutation_entries", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.MUTATIONS


MUTATIONS = _entries()


def _pattern(old: str) -> re.Pattern:
    """`old` as code: each run of whitespace in it matches any whitespace or none, space
    may follow an opening bracket or a comma, and a closing bracket may follow a
    trailing comma."""
    parts = [re.escape(p) for p in re.split(r"\s+", old.strip())]
    pat = r"\s*".join(parts)
    pat = re.sub(r"(\\[\(\[\{]|,)", r"\1\\s*", pat)
    pat = re.sub(r"(\\[\)\]\}])", r",?\\s*\1", pat)
    return re.compile(pat)


def locate(text: str, old: str) -> list[tuple[int, int]]:
    """Where `old` stands in `text` as code (see `_pattern`): the spans of its matches."""
    return [m.span() for m in _pattern(old).finditer(text)]


def apply(text: str, old: str, new: str) -> str:
    """`text` with its one match of `old` replaced by `new` (both stripped at their ends:
    the match starts at its first character of code); `ValueError` unless it matches once."""
    spans = locate(text, old)
    if len(spans) != 1:
        raise ValueError(f"{len(spans)} matches")
    a, b = spans[0]
    return text[:a] + new.strip() + text[b:]


def _copy() -> None:
    shutil.rmtree(ROOT, ignore_errors=True)
    shutil.copytree(SRC, DST, ignore=IGNORE)


def _pytest(args: str, report: str, *, workers: int = 0) -> tuple[int, dict]:
    """Run pytest in the copy; `(exit code, counts)` from its JUnit report."""
    env = dict(os.environ, PYTHONPATH=DST)
    xdist = f"-n {workers}" if workers else ""
    cmd = (
        f"cd {DST} && {sys.executable} -m pytest -q -p no:cacheprovider {xdist} "
        f"--junitxml={report} {args}"
    )
    proc = subprocess.run(cmd, shell=True, env=env, capture_output=True, text=True)
    counts = dict(tests=0, failures=0, errors=0, skipped=0)
    try:
        for suite in ET.parse(report).getroot().iter("testsuite"):
            for key in counts:
                counts[key] += int(suite.get(key, 0))
    except (ET.ParseError, FileNotFoundError):
        pass
    counts["tail"] = (proc.stdout.strip().splitlines() or [proc.stderr[-200:]])[-1]
    return proc.returncode, counts


def _collect(tests: str) -> list[str]:
    env = dict(os.environ, PYTHONPATH=DST)
    cmd = f"cd {DST} && {sys.executable} -m pytest -q -p no:cacheprovider --collect-only {tests}"
    out = subprocess.run(cmd, shell=True, env=env, capture_output=True, text=True).stdout
    return [ln.strip() for ln in out.splitlines() if "::" in ln and not ln.startswith(" ")]


def verdict(code: int, counts: dict) -> str:
    """Caught only if a guarding test ran and failed; every other outcome says what it was."""
    if code == 1 and counts["failures"] > 0:
        return f"caught: {counts['failures']} of {counts['tests']} failed"
    if code == 0:
        return f"MISSED: {counts['tests'] - counts['skipped']} ran and passed"
    if code == 5:
        return "HARNESS ERROR: no test selected"
    if code == 1:
        return f"HARNESS ERROR: errors, no failure ({counts['errors']} errors)"
    return f"HARNESS ERROR: pytest exit {code} ({counts['tail']})"


def anchor_problems(entries, root: str = SRC) -> list[str]:
    """Every edit of `entries` whose original text is not in its file exactly once (in the
    tree at `root`): an entry that matches nowhere breaks nothing, and one that matches
    twice breaks more than it names, so neither may run as if it counted."""
    problems = []
    for name, path, edits, _ in entries:
        try:
            text = open(os.path.join(root, path)).read()
        except OSError as e:
            problems.append(f"{name}: cannot read {path}: {e}")
            continue
        for old, _ in edits:
            n = len(locate(text, old))
            if n != 1:
                where = "nowhere" if n == 0 else f"{n} times"
                problems.append(
                    f"{name}: {path} holds the original text {where}: "
                    f"{old.strip().splitlines()[0][:80]!r}"
                )
    return problems


def main():
    args = sys.argv[1:]
    check_only = "--check" in args
    only = [a for a in args if a != "--check"]
    entries = [m for m in MUTATIONS if not only or any(o in m[0] for o in only)]
    if not entries:
        sys.exit(f"no entry's name holds any of {only}")
    problems = anchor_problems(entries)
    if problems:  # loudly, before anything runs
        print(f"HARNESS ERROR: {len(problems)} edits do not match exactly once:", file=sys.stderr)
        for line in problems:
            print(f"  {line}", file=sys.stderr)
        sys.exit(2)
    if check_only:
        print(f"{len(entries)} entries: every edit matches exactly once")
        return
    _copy()
    report = os.path.join(ROOT, "report.xml")
    selections, problems = {}, {}
    for name, _, _, tests in entries:
        ids = _collect(tests)
        selections[name] = ids
        if not ids:
            problems[name] = f"HARNESS ERROR: `{tests}` selects no test"
    ids = sorted({i for v in selections.values() for i in v})
    code, counts = _pytest(" ".join(f"'{i}'" for i in ids), report, workers=2)
    if code != 0:
        tree = ET.parse(report).getroot() if os.path.exists(report) else None
        bad = set()
        for case in [] if tree is None else tree.iter("testcase"):
            if case.find("failure") is not None or case.find("error") is not None:
                bad.add(f"{case.get('classname').replace('.', '/')}.py::{case.get('name')}")
        for name, sel in selections.items():
            if name not in problems and (not bad or any(i in bad for i in sel)):
                problems[name] = f"HARNESS ERROR: fails on the clean tree ({counts['tail']})"
    print(f"clean run of {len(ids)} guarding tests: exit {code} ({counts['tail']})", flush=True)
    results = []
    for name, path, edits, _ in entries:
        if name in problems:
            results.append((name, problems[name]))
            print(results[-1], flush=True)
            continue
        _copy()
        text = open(f"{DST}/{path}").read()
        for old, new in edits:
            try:
                text = apply(text, old, new)
            except ValueError:
                results.append((name, "HARNESS ERROR: mutation not applied"))
                break
        else:
            open(f"{DST}/{path}", "w").write(text)
            args = "-x " + " ".join(f"'{i}'" for i in selections[name])
            results.append((name, verdict(*_pytest(args, report))))
        print(results[-1], flush=True)
    caught = sum(r.startswith("caught") for _, r in results)
    print(f"\n{caught} of {len(results)} caught\n")
    print("| broken on purpose | the guarding tests |\n|---|---|")
    for name, res in results:
        print(f"| {name} | {res} |")
    shutil.rmtree(ROOT, ignore_errors=True)
    sys.exit(0 if caught == len(results) else 1)


if __name__ == "__main__":
    main()
