"""jaxtyping aliases shared across the package."""

from typing import Any, TypeAlias

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

Scalar: TypeAlias = Float[Array, ""]
ScalarLike: TypeAlias = float | Float[ArrayLike, ""]
Args: TypeAlias = PyTree[Any]

__all__ = ["Any", "Args", "Array", "ArrayLike", "Bool", "Float", "Int", "PyTree", "Scalar"]
