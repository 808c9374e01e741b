"""The input checks every entry point shares: loads, var limits, tolerances, batches.

Each raises `ValueError` naming the argument, at trace time where it runs under `jit`
(shapes and dtypes only); value checks (finiteness) run only where the caller says the
values are concrete.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def check_positive(value, label: str) -> float:
    """`value` as a float; `ValueError` naming `label` unless it is a positive number."""
    try:
        ok = bool(np.isfinite(value) and value > 0)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"`{label}` must be a positive number, got {value!r}.")
    return float(value)


def check_tol(tol: float, dtype, label: str = "tol") -> None:
    """Raise `ValueError` unless `tol` is positive and resolvable in `dtype`.

    A tolerance below ten machine epsilons can never be met: in float32 (JAX's default
    without `jax_enable_x64`) the power flows' default `tol` would flag every scenario as
    not converged, so this says so up front.
    """
    if not (tol > 0):
        raise ValueError(f"`{label}` must be positive, got {tol}.")
    eps = float(jnp.finfo(dtype).eps)
    if tol < 10 * eps:
        raise ValueError(
            f"`{label}`={tol:g} cannot be met in {jnp.dtype(dtype).name} (machine epsilon "
            f"{eps:.1e}). The physics is meant to run in float64: call "
            "`jax.config.update('jax_enable_x64', True)` at start-up (and pass float64 "
            f"inputs), or pass `{label}` >= {10 * eps:.1e}."
        )


def check_pq(
    p,
    q,
    n: int,
    *,
    batch: bool | None = None,
    leading: bool = False,
    finite: bool = False,
    numpy: bool = False,
    what: str = "",
):
    """Net loads `p`, `q` of `n` buses, checked: one shape, floating point, no empty batch.

    **Arguments:**

    - `p`, `q`: the loads (MW / MVAr).
    - `n`: the number of buses (ports) of the last axis.
    - `batch`: `None` allows `(n,)` and `(B, n)`; `True` asks for `(B, n)`, `False` for
        `(n,)`.
    - `leading`: any leading axes instead (a model called on any batch shape).
    - `finite`: also refuse NaN or inf (concrete values only, not under `jit`).
    - `numpy`: return float64 numpy arrays (for the solvers that run outside JAX).
    - `what`: a label for the messages (e.g. the feeder's name).

    **Returns:**

    `(p, q)`, as arrays of one floating dtype.
    """
    xp = np if numpy else jnp
    p, q = xp.asarray(p), xp.asarray(q)
    where = f" for {what}" if what else ""
    if leading:
        ok = p.ndim >= 1 and p.shape[-1:] == (n,)
        want = f"(..., {n})"
    else:
        ndims = {None: (1, 2), True: (2,), False: (1,)}[batch]
        ok = p.ndim in ndims and p.shape[-1:] == (n,)
        want = " or ".join({1: f"({n},)", 2: f"(B, {n})"}[d] for d in ndims)
    if p.shape != q.shape or not ok:
        raise ValueError(
            f"`p` and `q` must have one shape {want}{where}; got {p.shape} and {q.shape}."
        )
    if p.ndim == 2 and p.shape[0] == 0 and not leading:
        raise ValueError(f"`p` and `q` have an empty batch: shape {p.shape}.")
    for label, a in (("p", p), ("q", q)):
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"`{label}` must be a floating-point array, got {a.dtype}.")
    if finite and not (np.all(np.isfinite(np.asarray(p))) and np.all(np.isfinite(np.asarray(q)))):
        raise ValueError("`p` and `q` must be finite (they hold NaN or inf).")
    if numpy:
        return p.astype(np.float64), q.astype(np.float64)
    dtype = jnp.result_type(p.dtype, q.dtype)
    return p.astype(dtype), q.astype(dtype)


def per_der(value, d: int, label: str) -> np.ndarray:
    """`value` (a scalar or one per DER) as a finite float64 array of shape `(d,)`."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"`{label}` must be a number or one number per DER, got {value!r}."
        ) from None
    if a.ndim > 1 or (a.ndim == 1 and a.size not in (1, d)):
        raise ValueError(
            f"`{label}` must be a scalar or one value per DER ({d}); got shape {a.shape}."
        )
    a = np.broadcast_to(a.reshape(-1) if a.ndim else a, (d,)).copy()
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{label}` must be finite; got {a.tolist()[:5]}.")
    return a


def check_var_limits(q_min, q_max, q_hat, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The DERs' var limits `(q_min, q_max, q_hat)` (MVAr), one per DER, checked: finite,
    `q_min <= q_max`, `q_hat >= 0`. The one check every feeder kind and VVO share."""
    lo, hi, cap = per_der(q_min, d, "q_min"), per_der(q_max, d, "q_max"), per_der(q_hat, d, "q_hat")
    if np.any(lo > hi):
        raise ValueError(
            f"Inverted var limits: `q_min` > `q_max` for DERs {np.nonzero(lo > hi)[0].tolist()}."
        )
    if np.any(cap < 0):
        raise ValueError(f"`q_hat` must be non-negative; got {cap[cap < 0].tolist()[:5]}.")
    return lo, hi, cap


def check_batch(x, name: str, last: int, default: float, dtype):
    """One batched input of a power flow: `(last,)` or `(B, last)`, floating point, no empty
    batch; `default` everywhere where `x` is `None`."""
    if x is None:
        return jnp.full((last,), default, dtype)
    x = jnp.asarray(x)
    if x.shape[-1:] != (last,) or x.ndim > 2:
        raise ValueError(f"`{name}` must have shape ({last},) or (B, {last}); got {x.shape}.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"`{name}` must be floating point, got {x.dtype}.")
    if x.ndim == 2 and x.shape[0] == 0:
        raise ValueError(f"`{name}` has an empty batch: shape {x.shape}.")
    return x.astype(dtype)


def common_batch(inputs: dict) -> int:
    """The one batch size of the batched inputs (0 if none is batched)."""
    sizes = {k: a.shape[0] for k, a in inputs.items() if a.ndim == 2}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"The batched inputs must share one batch size; got {sizes}.")
    return next(iter(sizes.values()), 0)
