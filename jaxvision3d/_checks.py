"""Trace-time argument checks shared by the jnp modules (static shapes and dtypes only).

Each raises a typed error from `jaxvision3d.errors` naming the argument and what it got; none
looks at traced values, so all of them are free under ``jit``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvision3d.errors import ShapeError


def as_float(x) -> jax.Array:
    """``x`` as a jnp array, cast to float32 when it is not floating already (float64 stays)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def check_last(x, k: int, name: str, what: str) -> None:
    """Raises `ShapeError` unless ``x`` has shape ``(..., k)``; ``what`` names the components."""
    if x.ndim < 1 or x.shape[-1] != k:
        raise ShapeError(f"{name} must have shape (..., {k}) ({what}), got {tuple(x.shape)}")


def check_P(P, name: str = "P") -> jax.Array:
    """``P`` as a float ``(3, 4)`` projection matrix; `ShapeError` for any other shape."""
    P = as_float(P)
    if P.shape != (3, 4):
        raise ShapeError(f"{name} must be a (3, 4) projection matrix, got shape {tuple(P.shape)}")
    return P
