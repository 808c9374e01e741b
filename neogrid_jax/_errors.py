"""The library's exceptions, and the one way a renamed argument or field warns."""

from __future__ import annotations

import warnings


class SolveError(RuntimeError):
    """A solve that an evaluation relies on failed (no equilibrium, no optimum, ...)."""


class VVOError(SolveError):
    """A VVO solve failed: infeasible, no incumbent, solver error, or failed verification."""


class OutputError(OSError):
    """The output directory cannot be created or written."""


def deprecated(old: str, new: str, *, stacklevel: int = 3) -> None:
    """Warn that `old` is deprecated in favour of `new` (kept for one release)."""
    warnings.warn(
        f"`{old}` is deprecated and will be removed in the next release; use `{new}`.",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def renamed(new_value, old_value, old: str, new: str, default=None):
    """The value of a renamed keyword argument: the new one, or (with a warning) the old.

    **Arguments:**

    - `new_value`, `old_value`: what the caller passed under the new and the old name.
    - `old`, `new`: the two names, for the message.
    - `default`: the new argument's default, which a given old value replaces.

    **Raises:**

    `ValueError` if both names were given.
    """
    if old_value is None:
        return new_value
    if new_value is not None and not (new_value is default or new_value == default):
        raise ValueError(f"Give `{new}` only (`{old}` is its deprecated old name), not both.")
    deprecated(old, new, stacklevel=4)
    return old_value
