"""Fixed-shape greedy 2D non-maximum suppression, jit-able.

Greedy NMS as torchvision's ``nms`` used by visualDet3D: visit candidates by decreasing score,
keep one, suppress every remaining candidate whose IoU with it is **greater** than the threshold.
Shapes are static: the result is ``max_output`` indices padded with -1 plus a validity mask. The
loop (``lax.while_loop``) runs once per kept box and stops as soon as no candidate is left, each
step an ``O(N)`` vector update over a precomputed ``(N, N)`` IoU matrix; intended for the few
hundred candidates left after the score threshold (`select_topk` bounds them statically).

Class-agnostic by default: the reference always is (it reads a misspelled config key), whatever
its config says. ``class_agnostic=False`` suppresses only within a class.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxvision3d.errors import Jaxvision3dError, ShapeError
from jaxvision3d.geometry.iou import iou_2d

__all__ = ["nms", "select_topk"]


@functools.partial(
    jax.jit, static_argnames=("iou_threshold", "max_output", "score_threshold", "class_agnostic")
)
def nms(
    boxes,
    scores,
    *,
    iou_threshold: float = 0.5,
    max_output: int = 100,
    score_threshold: float | None = None,
    valid=None,
    classes=None,
    class_agnostic: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Greedy non-maximum suppression with a fixed number of outputs.

    Ties in score keep the lower index first (stable order). IoU is KITTI's (no ``+1``); a
    candidate is suppressed when its IoU with a kept box is ``> iou_threshold``.

    Args:
      boxes: ``(N, 4)`` boxes ``[x1, y1, x2, y2]``, pixels.
      scores: ``(N,)`` scores.
      iou_threshold: suppression threshold (GAC: 0.5, YOLOStereo3D: 0.4).
      max_output: ``K``, the number of returned slots; greedy selection stops after ``K`` boxes.
      score_threshold: if given, only candidates with ``score > score_threshold`` (strictly, as
        the reference) are considered (GAC inference: 0.75).
      valid: optional ``(N,)`` bool, False for padding / filtered-out candidates.
      classes: ``(N,)`` int class ids; required with ``class_agnostic=False``.
      class_agnostic: suppress across classes (reference behaviour).

    Returns:
      ``(indices, keep)``: ``(K,)`` int32 indices into ``boxes`` of the kept boxes by decreasing
      score, -1 in unused slots, and ``(K,)`` bool, True for used slots.
    """
    boxes = jnp.asarray(boxes)
    scores = jnp.asarray(scores)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ShapeError(f"boxes must be (N, 4) [x1, y1, x2, y2], got {tuple(boxes.shape)}")
    n = boxes.shape[0]
    if scores.shape != (n,):
        raise ShapeError(f"scores must be ({n},), got {tuple(scores.shape)}")
    if max_output < 1:
        raise Jaxvision3dError(f"max_output must be >= 1, got {max_output!r}")
    if not class_agnostic and classes is None:
        raise Jaxvision3dError("classes are required with class_agnostic=False")
    if n == 0:
        return jnp.full((max_output,), -1, jnp.int32), jnp.zeros((max_output,), bool)

    ok = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    if score_threshold is not None:
        ok = ok & (scores > score_threshold)
    ok = ok & jnp.isfinite(scores)
    order = jnp.argsort(jnp.where(ok, -scores, jnp.inf), stable=True)
    sboxes = boxes[order]
    iou = iou_2d(sboxes, sboxes)
    suppress = iou > iou_threshold
    if not class_agnostic:
        c = jnp.asarray(classes)[order]
        suppress = suppress & (c[:, None] == c[None, :])
    remaining0 = ok[order]
    positions = jnp.arange(n)

    def cond(state):
        remaining, _, count = state
        return jnp.any(remaining) & (count < max_output)

    def body(state):
        remaining, out, count = state
        i = jnp.argmax(remaining)  # first remaining = highest score left
        out = out.at[count].set(i)
        remaining = remaining & ~suppress[i] & (positions != i)
        return remaining, out, count + 1

    out0 = jnp.full((max_output,), -1, jnp.int32)
    _, out, count = jax.lax.while_loop(cond, body, (remaining0, out0, jnp.int32(0)))
    keep = jnp.arange(max_output) < count
    indices = jnp.where(keep, order[jnp.clip(out, 0, n - 1)], -1).astype(jnp.int32)
    return indices, keep


def select_topk(scores, k: int, *, valid=None) -> tuple[jax.Array, jax.Array]:
    """The ``k`` highest-scoring candidates (static ``k``), e.g. to bound NMS input.

    Args:
      scores: ``(N,)`` scores.
      k: number of candidates kept (``min(k, N)``).
      valid: optional ``(N,)`` bool; invalid candidates rank last and come back invalid.

    Returns:
      ``(indices, valid)``: ``(k,)`` int32 indices by decreasing score and ``(k,)`` bool.
    """
    scores = jnp.asarray(scores)
    if scores.ndim != 1:
        raise ShapeError(f"scores must be (N,), got {tuple(scores.shape)}")
    k = min(int(k), scores.shape[0])
    ok = jnp.ones(scores.shape, bool) if valid is None else jnp.asarray(valid, bool)
    masked = jnp.where(ok, scores, -jnp.inf)
    _, idx = jax.lax.top_k(masked, k)
    return idx.astype(jnp.int32), ok[idx]
