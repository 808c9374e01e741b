"""The mutation harness lives with the test tools, in `tests/mutations/harness.py` (its
entries in `tests/mutations/entries.py`); this runs it, with the same arguments.

    python benchmarks/mutations.py [--check] [words to select entries by name]
"""

import runpy
from pathlib import Path

if __name__ == "__main__":
    harness = Path(__file__).resolve().parents[1] / "tests" / "mutations" / "harness.py"
    runpy.run_path(str(harness), run_name="__main__")
