"""Progress bars that appear only on a terminal (or when asked for)."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm


def progress_enabled(progress: bool | None) -> bool:
    """`progress`, or (for `None`) whether standard error is a terminal."""
    if progress is None:
        return bool(getattr(sys.stderr, "isatty", lambda: False)())
    return bool(progress)


def progress_bar(iterable=None, *, progress: bool | None, **kwargs):
    """A tqdm bar, disabled off a terminal unless `progress=True`."""

    return tqdm(iterable, disable=not progress_enabled(progress), **kwargs)
