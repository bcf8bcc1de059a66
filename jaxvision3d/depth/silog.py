"""Supervised depth losses of the GAC U-Net (thesis chapter 2; reference ``MonoDepth``).

* `adaptive_max_pool` / `adaptive_avg_pool`: PyTorch's adaptive pooling (output cell ``i`` of an
  axis of length ``n -> m`` covers ``[floor(i n / m), ceil((i + 1) n / m))``), separable, static
  index arrays: no Python loop over pixels in the traced graph.
* `downsample_depth`: ground truth at a coarser scale by adaptive max-pooling of *inverse* depth,
  so every output cell keeps the nearest valid depth of its window; invalid pixels (depth below
  ``min_depth``, 0.1 m) never win, a window without any valid pixel is 0 (no data).
* `silog_loss`: the scale-invariant log loss (Eigen et al. 2014) on valid pixels
  ``min_depth < d_gt < max_depth`` (0.1 m, 100 m)::

      g = log d_pred - log d_gt,   SILog = (Σ g²) / n - λ ((Σ g) / n)²,   λ = 0.3

  over the whole batch (not per image), as the reference; differences with ``|g| <= 0.001`` are
  set to 0 but still counted in ``n`` (reference quirk, ``zero_below``).
* `edge_aware_smoothness`: ``mean |∂x o| exp(-α mean_c |∂x I|) + mean |∂y o| exp(-α mean_c
  |∂y I|)`` of the raw network output ``o`` with the image ``I`` average-pooled to the output's
  size (``α = 20``); weight 0 in the reference config.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d.errors import ShapeError

__all__ = [
    "adaptive_avg_pool",
    "adaptive_max_pool",
    "downsample_depth",
    "edge_aware_smoothness",
    "silog_loss",
]


def _windows(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Index array ``(m, L)`` of each adaptive window (padded by repeating its last index) and the
    window sizes ``(m,)``."""
    start = (np.arange(m) * n) // m
    end = -((-(np.arange(m) + 1) * n) // m)  # ceil
    size = end - start
    L = int(size.max())
    idx = start[:, None] + np.minimum(np.arange(L)[None, :], size[:, None] - 1)
    return idx, size


def _pool_axis(x: jax.Array, axis: int, m: int, op: str) -> jax.Array:
    n = x.shape[axis]
    if n == m:
        return x
    idx, size = _windows(n, m)
    g = jnp.take(x, jnp.asarray(idx.reshape(-1)), axis=axis)
    shape = list(x.shape)
    shape[axis : axis + 1] = [m, idx.shape[1]]
    g = g.reshape(shape)
    if op == "max":
        return g.max(axis=axis + 1)
    # mean: the padded entries repeat the last index, so sum only the first `size` of them
    valid = (np.arange(idx.shape[1])[None, :] < size[:, None]).astype(np.float32)
    vshape = [1] * len(shape)
    vshape[axis], vshape[axis + 1] = m, idx.shape[1]
    w = jnp.asarray(valid.reshape(vshape), x.dtype)
    sshape = [1] * x.ndim
    sshape[axis] = m
    return (g * w).sum(axis=axis + 1) / jnp.asarray(size.reshape(sshape), x.dtype)


def adaptive_max_pool(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Adaptive max pooling of ``(B, H, W, ...)`` to ``(B, h, w, ...)`` (PyTorch windows)."""
    return _pool_axis(_pool_axis(x, 1, int(size[0]), "max"), 2, int(size[1]), "max")


def adaptive_avg_pool(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Adaptive average pooling of ``(B, H, W, ...)`` to ``(B, h, w, ...)`` (PyTorch windows)."""
    return _pool_axis(_pool_axis(x, 1, int(size[0]), "mean"), 2, int(size[1]), "mean")


def downsample_depth(depth: jax.Array, size: tuple[int, int], *, min_depth: float = 0.1):
    """Ground-truth depth ``(B, H, W)`` at ``size`` by adaptive max-pooling of inverse depth.

    Pixels with ``depth < min_depth`` (0 = no data) are invalid; an output cell is the smallest
    valid depth of its window, or 0 when the window has none.
    """
    if depth.ndim != 3:
        raise ShapeError(f"downsample_depth expects (B, H, W), got {depth.shape}")
    if tuple(depth.shape[1:]) == tuple(size):
        return jnp.where(depth >= min_depth, depth, 0.0)
    valid = depth >= min_depth
    inv = jnp.where(valid, 1.0 / jnp.where(valid, depth, 1.0), 0.0)
    pooled = adaptive_max_pool(inv, size)
    return jnp.where(pooled > 0, 1.0 / jnp.where(pooled > 0, pooled, 1.0), 0.0)


def silog_loss(
    log_pred: jax.Array,
    gt: jax.Array,
    *,
    lam: float = 0.3,
    min_depth: float = 0.1,
    max_depth: float = 100.0,
    zero_below: float = 1e-3,
) -> jax.Array:
    """Scale-invariant log loss over the valid pixels of a batch (see the module docstring).

    Args:
      log_pred: ``(B, H, W)`` predicted log depth.
      gt: ``(B, H, W)`` ground-truth depth in metres (0 = none), same size.
      lam: the variance weight λ (reference 0.3).
      min_depth, max_depth: the open interval of valid ground truth.
      zero_below: differences with ``|g| <= zero_below`` contribute 0 (still counted).

    Returns a scalar (0 when no pixel is valid).
    """
    if log_pred.shape != gt.shape:
        raise ShapeError(f"silog_loss: prediction {log_pred.shape} vs ground truth {gt.shape}")
    valid = (gt > min_depth) & (gt < max_depth)
    n = jnp.maximum(valid.sum(), 1).astype(log_pred.dtype)
    g = log_pred - jnp.log(jnp.where(valid, gt, 1.0))
    g = jnp.where(valid & (jnp.abs(g) > zero_below), g, 0.0)
    return jnp.sum(g**2) / n - lam * (jnp.sum(g) / n) ** 2


def edge_aware_smoothness(out: jax.Array, image: jax.Array, *, alpha: float = 20.0) -> jax.Array:
    """Edge-aware first-order smoothness of ``out (B, h, w)`` guided by ``image (B, H, W, C)``.

    The image is adaptive-average-pooled to ``(h, w)`` first.
    """
    img = adaptive_avg_pool(image, out.shape[1:3])
    dx_o = jnp.abs(out[:, :, 1:] - out[:, :, :-1])
    dy_o = jnp.abs(out[:, 1:] - out[:, :-1])
    dx_i = jnp.abs(img[:, :, 1:] - img[:, :, :-1]).mean(-1)
    dy_i = jnp.abs(img[:, 1:] - img[:, :-1]).mean(-1)
    return jnp.mean(dx_o * jnp.exp(-alpha * dx_i)) + jnp.mean(dy_o * jnp.exp(-alpha * dy_i))
