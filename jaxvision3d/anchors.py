"""GAC 3D anchors: grid, per-anchor depth/orientation priors, ground filter, assignment, coding.

Thesis chapter 2 (GAC); the reference is visualDet3D (``networks/heads/anchors.py``,
``networks/heads/detection_3d_head.py``, ``scripts/imdb_precompute_3d.py``). Everything after the
dataset statistics is pure ``jnp``, static-shaped and jit-able; ground truth comes padded to a fixed
``G`` objects with a boolean mask.

**Anchor layout.** `generate_anchors` returns ``(N, 4)`` boxes ``[x1, y1, x2, y2]`` in pixels of
the network input image, flattened in ``(y, x, anchor)`` order: anchor ``n`` sits at feature-map
row ``n // (W_f A)``, column ``(n // A) % W_f``, shape ``a = n % A``. This is the order of a head
output ``(H_f, W_f, A * K)`` reshaped to ``(H_f W_f A, K)``. Within a location the ``A =
len(ratios) * len(scales)`` shapes are **ratio-major** (``a = ratio_index * len(scales) +
scale_index``), as in the reference, so imported weights line up. Centres are ``((j + 0.5) s,
(i + 0.5) s)`` for stride ``s``; the shape of scale ``k`` and ratio ``r = h / w`` has area
``(base_size scales[k])^2``, ``w = base_size scales[k] / sqrt(r)``, ``h = w r``. GAC defaults:
stride 16, base size 24, ratios ``(0.5, 1)``, scales ``2^(i/4)``, ``i = 0..15``: ``A = 32``,
46,080 anchors at 288 x 1280.

**Priors.** `compute_anchor_priors` gathers, for every (class, scale, ratio) bin, the mean and std
of ``[z, sin 2alpha, cos 2alpha]`` over (anchor, GT) pairs with IoU > ``fg_iou``, plus class-global
mean / std of ``(w, h, l)``; `AnchorPriors.table` spreads them to a per-anchor table ``(N, C, 6,
2)`` whose channel axis is ``[z, o1, o2, w, h, l]`` (``o1, o2 = sin 2alpha, cos 2alpha``, or
``sin alpha, cos alpha`` for ``orientation="sin_cos"``) and last axis ``[mean, std]`` (the
reference's ``anchor_mean_std`` layout). Disabled bins carry mean ``-100`` and std ``1e10``.

**Regression targets** (`encode` / `decode`), ``(..., 12)`` in the reference order::

    0 dx  = (gx - px) / pw / 0.1        6  z  = (z - mu_z) / sigma_z
    1 dy  = (gy - py) / ph / 0.1        7  o1 = (o1 - mu_o1) / sigma_o1
    2 dw  = log(gw / pw) / 0.2          8  o2 = (o2 - mu_o2) / sigma_o2
    3 dh  = log(gh / ph) / 0.2          9  w  = (w - mu_w) / sigma_w
    4 cdx = (u - px) / pw / 0.1         10 h  = (h - mu_h) / sigma_h
    5 cdy = (v - py) / ph / 0.1         11 l  = (l - mu_l) / sigma_l

with ``(px, py, pw, ph)`` the anchor centre and size, ``(gx, gy, gw, gh)`` the GT 2D box's,
``(u, v)`` the projection (through the full ``P2``) of the 3D box's geometric centre, ``z`` its
camera depth, ``w, h, l`` its size in metres and ``alpha`` the observation angle. The facing
target is ``cos(alpha) > 0`` (classified with a logit because ``sin 2alpha, cos 2alpha`` only
determine ``alpha`` modulo ``pi``).

**Orientation.** ``orientation="sin2a_cos2a"`` (default) is the reference code's encoding with
the facing classifier; ``orientation="sin_cos"`` is the thesis text's ``(sin alpha, cos alpha)``
regression without a facing classifier. The default follows the reference here (its weights and
priors use it); the priors must have been computed with the same setting.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d.errors import FileFormatError, Jaxvision3dError, ShapeError
from jaxvision3d.geometry import boxes3d, ground
from jaxvision3d.geometry.iou import iou_2d

__all__ = [
    "AnchorPriors",
    "Assignment",
    "DEFAULT_RATIOS",
    "DEFAULT_SCALES",
    "DISABLED_MEAN",
    "DISABLED_STD",
    "ORIENTATIONS",
    "PRIOR_CHANNELS",
    "REG_STDS",
    "TARGET_NAMES",
    "anchor_bins",
    "anchor_ground_mask",
    "assign",
    "backproject_center",
    "base_anchors",
    "build_targets",
    "cached_anchor_priors",
    "compute_anchor_priors",
    "decode",
    "encode",
    "feature_map_shape",
    "generate_anchors",
    "lift_to_3d",
    "load_anchor_priors",
    "save_anchor_priors",
]

PathLike = str | os.PathLike

#: GAC anchor scales ``2^(i/4)``, ``i = 0..15`` (heights 24 px ... about 323 px at ratio 1).
DEFAULT_SCALES: tuple[float, ...] = tuple(2.0 ** (i / 4.0) for i in range(16))
#: GAC anchor aspect ratios ``h / w``.
DEFAULT_RATIOS: tuple[float, ...] = (0.5, 1.0)
#: Divisors of the 12 regression targets (reference ``_encode`` / ``_decode``).
REG_STDS: tuple[float, ...] = (0.1, 0.1, 0.2, 0.2, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
#: Names of the 12 regression targets, in order.
TARGET_NAMES: tuple[str, ...] = (
    "dx",
    "dy",
    "dw",
    "dh",
    "cdx",
    "cdy",
    "z",
    "o1",
    "o2",
    "w",
    "h",
    "l",
)
#: Channels of a prior table (``o1, o2`` = ``sin 2alpha, cos 2alpha`` or ``sin alpha, cos alpha``).
PRIOR_CHANNELS: tuple[str, ...] = ("z", "o1", "o2", "w", "h", "l")
#: Supported orientation encodings (see the module docstring).
ORIENTATIONS: tuple[str, ...] = ("sin2a_cos2a", "sin_cos")
#: Mean and std written into disabled prior bins (reference values): the negative mean depth
#: turns positives on such anchors into "ignore" and removes them at inference.
DISABLED_MEAN = -100.0
DISABLED_STD = 1e10

_HIGHEST = jax.lax.Precision.HIGHEST


def _check_orientation(orientation: str) -> None:
    if orientation not in ORIENTATIONS:
        raise Jaxvision3dError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")


def _as_float(x) -> jax.Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def _check_last(x, k: int, name: str, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != k:
        raise ShapeError(f"{name} must have shape (..., {k}) ({what}), got {tuple(x.shape)}")


def _check_P(P) -> jax.Array:
    P = _as_float(P)
    if P.shape != (3, 4):
        raise ShapeError(f"P2 must be a (3, 4) projection matrix, got shape {tuple(P.shape)}")
    return P


# ================================================================================ anchor grid


def feature_map_shape(image_size: Sequence[int], *, stride: int = 16) -> tuple[int, int]:
    """Feature-map size ``(ceil(H / stride), ceil(W / stride))`` of the anchor grid.

    Args:
      image_size: ``(H, W)`` of the network input image, pixels.
      stride: feature-map stride, pixels (GAC: 16, the ResNet stage-3 output).

    Returns:
      ``(H_f, W_f)``.
    """
    if len(image_size) != 2:
        raise ShapeError(f"image_size must be (H, W), got {image_size!r}")
    height, width = (int(s) for s in image_size)
    if height <= 0 or width <= 0 or stride <= 0:
        raise Jaxvision3dError(
            f"image_size and stride must be positive, got {image_size!r}, stride={stride!r}"
        )
    return -(-height // stride), -(-width // stride)


def base_anchors(
    *,
    base_size: float = 24.0,
    ratios: Sequence[float] = DEFAULT_RATIOS,
    scales: Sequence[float] = DEFAULT_SCALES,
) -> np.ndarray:
    """The ``A`` anchor shapes of one location, centred on the origin.

    Args:
      base_size: side of the square anchor of scale 1, pixels.
      ratios: aspect ratios ``h / w``.
      scales: size multipliers of ``base_size``.

    Returns:
      ``(A, 4)`` float64 ``[x1, y1, x2, y2]`` with ``A = len(ratios) * len(scales)``, ratio-major
      (``a = ratio_index * len(scales) + scale_index``); shape ``a`` has area
      ``(base_size * scale)^2`` and ``h / w = ratio``.
    """
    ratios = np.asarray(ratios, np.float64).reshape(-1)
    scales = np.asarray(scales, np.float64).reshape(-1)
    if ratios.size == 0 or scales.size == 0 or np.any(ratios <= 0) or np.any(scales <= 0):
        raise Jaxvision3dError(f"ratios and scales must be non-empty and > 0: {ratios}, {scales}")
    if base_size <= 0:
        raise Jaxvision3dError(f"base_size must be > 0, got {base_size!r}")
    side = base_size * np.tile(scales, len(ratios))  # (A,)
    ratio = np.repeat(ratios, len(scales))  # (A,)
    w = side / np.sqrt(ratio)
    h = w * ratio
    return np.stack([-0.5 * w, -0.5 * h, 0.5 * w, 0.5 * h], axis=1)


def generate_anchors(
    image_size: Sequence[int],
    *,
    stride: int = 16,
    base_size: float = 24.0,
    ratios: Sequence[float] = DEFAULT_RATIOS,
    scales: Sequence[float] = DEFAULT_SCALES,
) -> np.ndarray:
    """All anchors of a feature map of the given stride on an ``(H, W)`` image.

    Args:
      image_size: ``(H, W)`` network input size, pixels.
      stride: feature-map stride, pixels.
      base_size: see `base_anchors`.
      ratios: aspect ratios ``h / w``.
      scales: size multipliers.

    Returns:
      ``(H_f * W_f * A, 4)`` float32 anchors ``[x1, y1, x2, y2]`` in image pixels, flattened in
      ``(y, x, anchor)`` order (module docstring); centres at ``((j + 0.5) stride, (i + 0.5)
      stride)``.
    """
    hf, wf = feature_map_shape(image_size, stride=stride)
    shapes = base_anchors(base_size=base_size, ratios=ratios, scales=scales)  # (A, 4)
    cy, cx = np.meshgrid(
        (np.arange(hf) + 0.5) * stride, (np.arange(wf) + 0.5) * stride, indexing="ij"
    )
    centres = np.stack([cx, cy, cx, cy], axis=-1).reshape(hf * wf, 1, 4)
    return (centres + shapes[None]).reshape(-1, 4).astype(np.float32)


def anchor_bins(
    anchors,
    *,
    base_size: float = 24.0,
    ratios: Sequence[float] = DEFAULT_RATIOS,
    scales: Sequence[float] = DEFAULT_SCALES,
) -> tuple[np.ndarray, np.ndarray]:
    """(scale, ratio) prior bin of each anchor: the nearest ``sqrt(w h)`` and ``h / w``.

    As the reference's ``anchors2indexes``; works for any anchor list, not only `generate_anchors`.

    Args:
      anchors: ``(N, 4)`` boxes ``[x1, y1, x2, y2]``, pixels.
      base_size: base anchor size the bins were built with, pixels.
      ratios: the bins' ratios ``h / w``.
      scales: the bins' scales.

    Returns:
      ``(scale_index, ratio_index)``, each ``(N,)`` int64.
    """
    anchors = np.asarray(anchors, np.float64)
    if anchors.ndim != 2 or anchors.shape[1] != 4:
        raise ShapeError(f"anchors must be (N, 4) [x1, y1, x2, y2], got {anchors.shape}")
    w = anchors[:, 2] - anchors[:, 0]
    h = anchors[:, 3] - anchors[:, 1]
    if np.any(w <= 0) or np.any(h <= 0):
        raise Jaxvision3dError("anchors must have positive width and height")
    sizes = np.sqrt(w * h)
    ref_sizes = base_size * np.asarray(scales, np.float64)
    scale_index = np.argmin(np.abs(sizes[:, None] - ref_sizes[None, :]), axis=1)
    ratio_index = np.argmin(np.abs((h / w)[:, None] - np.asarray(ratios)[None, :]), axis=1)
    return scale_index, ratio_index


# ================================================================================ priors


@dataclasses.dataclass(frozen=True)
class AnchorPriors:
    """Dataset statistics of the GAC anchors, per (class, scale, ratio) bin.

    Attributes:
      mean: ``(C, S, R, 6)`` float64, channels `PRIOR_CHANNELS` ``[z, o1, o2, w, h, l]`` (metres,
        unitless, metres); ``z, o1, o2`` per bin (``DISABLED_MEAN`` in disabled bins), ``w, h, l``
        the class-global means repeated over the bins.
      std: ``(C, S, R, 6)`` float64 standard deviations ``sqrt(E[x^2] - E[x]^2)``
        (``DISABLED_STD`` in disabled bins).
      count: ``(C, S, R)`` int64 number of (anchor, GT) pairs in each bin.
      num_objects: ``(C,)`` int64 objects per class used for the ``w, h, l`` statistics.
      orientation: ``"sin2a_cos2a"`` or ``"sin_cos"``: meaning of channels ``o1, o2``.
      base_size: base anchor size of the bins, pixels.
      ratios: ``(R,)`` bin ratios ``h / w``.
      scales: ``(S,)`` bin scales.
    """

    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    num_objects: np.ndarray
    orientation: str = "sin2a_cos2a"
    base_size: float = 24.0
    ratios: tuple[float, ...] = DEFAULT_RATIOS
    scales: tuple[float, ...] = DEFAULT_SCALES

    @property
    def num_classes(self) -> int:
        return int(self.mean.shape[0])

    @property
    def enabled(self) -> np.ndarray:
        """``(C, S, R)`` bool: bins with a usable (positive) prior depth."""
        return self.mean[..., 0] > 0

    def table(self, anchors) -> np.ndarray:
        """Per-anchor prior table.

        Args:
          anchors: ``(N, 4)`` anchors ``[x1, y1, x2, y2]``, pixels.

        Returns:
          ``(N, C, 6, 2)`` float32: ``[..., k, 0]`` the mean and ``[..., k, 1]`` the std of
          channel ``k`` of `PRIOR_CHANNELS` for the anchor's (scale, ratio) bin and each class.
        """
        si, ri = anchor_bins(
            anchors, base_size=self.base_size, ratios=self.ratios, scales=self.scales
        )
        mean = np.transpose(self.mean[:, si, ri], (1, 0, 2))  # (N, C, 6)
        std = np.transpose(self.std[:, si, ri], (1, 0, 2))
        return np.stack([mean, std], axis=-1).astype(np.float32)


def _bin_statistics(sums, squares, counts, *, min_samples: int, min_std: float):
    """Mean / std per bin from sums; disables bins with few samples, NaN or tiny std."""
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sums / np.maximum(counts, 1)[..., None]
        std = np.sqrt(squares / np.maximum(counts, 1)[..., None] - mean**2)
    bad = (counts < min_samples) | np.any(np.isnan(std), axis=-1) | np.any(std < min_std, axis=-1)
    mean = np.where(bad[..., None], DISABLED_MEAN, mean)
    std = np.where(bad[..., None], DISABLED_STD, std)
    return mean, std


def compute_anchor_priors(
    anchors,
    gt_boxes_2d,
    gt_z,
    gt_alpha,
    gt_classes,
    masks,
    num_classes: int,
    *,
    gt_dims,
    fg_iou: float = 0.5,
    min_samples: int = 10,
    min_std: float = 1e-3,
    orientation: str = "sin2a_cos2a",
    base_size: float = 24.0,
    ratios: Sequence[float] = DEFAULT_RATIOS,
    scales: Sequence[float] = DEFAULT_SCALES,
    chunk_size: int = 16,
) -> AnchorPriors:
    """Per-(class, scale, ratio) priors of depth and orientation over a dataset (NumPy).

    For each frame and class ``c`` an anchor is matched to the class-``c`` object of highest 2D
    IoU; if that IoU exceeds ``fg_iou`` (strictly), the object's ``[z, o1, o2]`` is added to the
    anchor's (c, scale, ratio) bin. Per bin: mean and ``std = sqrt(E[x^2] - E[x]^2)``. A bin is
    **disabled** (all three channels set to ``DISABLED_MEAN`` / ``DISABLED_STD``) when it has fewer
    than ``min_samples`` pairs or any channel's std is NaN or below ``min_std``; the reference
    disables the offending channel only for the NaN / small-std cases, which would leave a bin
    with a garbage orientation prior but a valid depth. ``w, h, l`` mean / std are class-global,
    over all masked objects of the class. Frames are processed ``chunk_size`` at a time (memory
    ``chunk_size x N x G`` float32).

    As in the reference, the inputs should describe the **network input images** (after the test
    transforms: crop and resize, no mirror) and the same filtered objects the training uses
    (e.g. occlusion < 2 and z > 3 m).

    Args:
      anchors: ``(N, 4)`` anchors ``[x1, y1, x2, y2]``, pixels (e.g. `generate_anchors`).
      gt_boxes_2d: ``(F, G, 4)`` 2D boxes of ``F`` frames, padded to ``G`` objects, pixels.
      gt_z: ``(F, G)`` object depth, metres.
      gt_alpha: ``(F, G)`` observation angle, radians.
      gt_classes: ``(F, G)`` class index in ``[0, num_classes)`` (anything where masked out).
      masks: ``(F, G)`` bool, True for real objects.
      num_classes: ``C``.
      gt_dims: ``(F, G, 3)`` object size ``[w, h, l]``, metres.
      fg_iou: IoU an (anchor, object) pair must exceed.
      min_samples: bins with fewer pairs are disabled.
      min_std: bins with a channel std below this are disabled.
      orientation: ``"sin2a_cos2a"`` (reference) or ``"sin_cos"`` (thesis): channels ``o1, o2``.
      base_size: bin definition, see `anchor_bins`.
      ratios: bin ratios.
      scales: bin scales.
      chunk_size: frames per vectorised chunk.

    Returns:
      The `AnchorPriors`.
    """
    _check_orientation(orientation)
    anchors = np.asarray(anchors, np.float32)
    boxes = np.asarray(gt_boxes_2d, np.float32)
    z = np.asarray(gt_z, np.float64)
    alpha = np.asarray(gt_alpha, np.float64)
    classes = np.asarray(gt_classes)
    masks = np.asarray(masks, bool)
    dims = np.asarray(gt_dims, np.float64)
    if anchors.ndim != 2 or anchors.shape[1] != 4:
        raise ShapeError(f"anchors must be (N, 4), got {anchors.shape}")
    if boxes.ndim != 3 or boxes.shape[2] != 4:
        raise ShapeError(f"gt_boxes_2d must be (F, G, 4), got {boxes.shape}")
    fg = boxes.shape[:2]
    for name, arr in (("gt_z", z), ("gt_alpha", alpha), ("gt_classes", classes), ("masks", masks)):
        if arr.shape != fg:
            raise ShapeError(f"{name} must have shape {fg} (F, G), got {arr.shape}")
    if dims.shape != fg + (3,):
        raise ShapeError(f"gt_dims must have shape {fg + (3,)} (F, G, [w, h, l]), got {dims.shape}")
    if num_classes < 1:
        raise Jaxvision3dError(f"num_classes must be >= 1, got {num_classes!r}")
    bad_cls = masks & ((classes < 0) | (classes >= num_classes))
    if np.any(bad_cls):
        f, g = np.argwhere(bad_cls)[0]
        raise Jaxvision3dError(
            f"gt_classes[{f}, {g}] = {classes[f, g]!r} is outside [0, {num_classes}) "
            "for a masked-in object"
        )
    if chunk_size < 1:
        raise Jaxvision3dError(f"chunk_size must be >= 1, got {chunk_size!r}")

    ratios, scales = tuple(float(r) for r in ratios), tuple(float(s) for s in scales)
    si, ri = anchor_bins(anchors, base_size=base_size, ratios=ratios, scales=scales)
    num_bins = len(scales) * len(ratios)
    bin_of_anchor = si * len(ratios) + ri  # (N,) row-major (scale, ratio)
    if orientation == "sin2a_cos2a":
        o1, o2 = np.sin(2.0 * alpha), np.cos(2.0 * alpha)
    else:
        o1, o2 = np.sin(alpha), np.cos(alpha)
    values = np.stack([z, o1, o2], axis=-1)  # (F, G, 3)

    counts = np.zeros((num_classes, num_bins), np.int64)
    sums = np.zeros((num_classes, num_bins, 3), np.float64)
    squares = np.zeros((num_classes, num_bins, 3), np.float64)
    a = anchors[None, :, None, :]  # (1, N, 1, 4)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    for start in range(0, fg[0], chunk_size):
        b = boxes[start : start + chunk_size, None, :, :]  # (f, 1, G, 4)
        iw = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
        ih = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
        inter = np.maximum(iw, 0.0) * np.maximum(ih, 0.0)
        area_b = np.maximum(b[..., 2] - b[..., 0], 0) * np.maximum(b[..., 3] - b[..., 1], 0)
        union = np.maximum(area_a + area_b - inter, 1e-8)
        iou = inter / union  # (f, N, G)
        for c in range(num_classes):
            own = masks[start : start + chunk_size] & (classes[start : start + chunk_size] == c)
            if not np.any(own):
                continue
            iou_c = np.where(own[:, None, :], iou, -1.0)
            best = np.argmax(iou_c, axis=2)  # (f, N)
            best_iou = np.take_along_axis(iou_c, best[..., None], axis=2)[..., 0]
            frame_idx, anchor_idx = np.nonzero(best_iou > fg_iou)
            vals = values[start + frame_idx, best[frame_idx, anchor_idx]]  # (P, 3)
            bins = bin_of_anchor[anchor_idx]
            counts[c] += np.bincount(bins, minlength=num_bins)
            for k in range(3):
                sums[c, :, k] += np.bincount(bins, weights=vals[:, k], minlength=num_bins)
                squares[c, :, k] += np.bincount(bins, weights=vals[:, k] ** 2, minlength=num_bins)

    mean, std = _bin_statistics(sums, squares, counts, min_samples=min_samples, min_std=min_std)
    num_objects = np.zeros(num_classes, np.int64)
    dim_mean = np.zeros((num_classes, 3))
    dim_std = np.zeros((num_classes, 3))
    for c in range(num_classes):
        sel = masks & (classes == c)
        num_objects[c] = int(sel.sum())
        d = dims[sel]
        if len(d):
            dim_mean[c] = d.mean(axis=0)
            with np.errstate(invalid="ignore"):
                dim_std[c] = np.sqrt(np.mean(d**2, axis=0) - dim_mean[c] ** 2)
        else:  # no object of this class: the dims prior is meaningless, make it inert
            dim_mean[c], dim_std[c] = 0.0, 1.0
    dim_std = np.where(np.isnan(dim_std) | (dim_std < min_std), 1.0, dim_std)

    shape = (num_classes, len(scales), len(ratios))
    mean = np.concatenate(
        [mean.reshape(shape + (3,)), np.broadcast_to(dim_mean[:, None, None], shape + (3,))], -1
    )
    std = np.concatenate(
        [std.reshape(shape + (3,)), np.broadcast_to(dim_std[:, None, None], shape + (3,))], -1
    )
    return AnchorPriors(
        mean=mean,
        std=std,
        count=counts.reshape(shape),
        num_objects=num_objects,
        orientation=orientation,
        base_size=float(base_size),
        ratios=ratios,
        scales=scales,
    )


_NPZ_KEYS = ("mean", "std", "count", "num_objects", "orientation", "base_size", "ratios", "scales")


def save_anchor_priors(path: PathLike, priors: AnchorPriors) -> None:
    """Writes `AnchorPriors` to an ``.npz`` file (parent folders are created).

    Args:
      path: destination; NumPy appends ``.npz`` when missing.
      priors: the statistics.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        mean=priors.mean,
        std=priors.std,
        count=priors.count,
        num_objects=priors.num_objects,
        orientation=np.asarray(priors.orientation),
        base_size=np.asarray(priors.base_size),
        ratios=np.asarray(priors.ratios),
        scales=np.asarray(priors.scales),
    )


def load_anchor_priors(path: PathLike) -> AnchorPriors:
    """Reads `AnchorPriors` written by `save_anchor_priors`.

    Raises:
      FileFormatError: the file is missing, unreadable, lacks a key or has inconsistent shapes.
    """
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _NPZ_KEYS if k not in data.files]
            if missing:
                raise FileFormatError(f"anchor priors file lacks {missing}", path=path)
            d = {k: data[k] for k in _NPZ_KEYS}
    except FileFormatError:
        raise
    except (OSError, ValueError) as e:
        raise FileFormatError(f"cannot read anchor priors: {e}", path=path) from e
    mean, std = d["mean"].astype(np.float64), d["std"].astype(np.float64)
    ratios = tuple(float(r) for r in d["ratios"].reshape(-1))
    scales = tuple(float(s) for s in d["scales"].reshape(-1))
    expected = (mean.shape[0] if mean.ndim == 4 else -1, len(scales), len(ratios), 6)
    if mean.shape != expected or std.shape != expected or d["count"].shape != expected[:3]:
        raise FileFormatError(
            f"inconsistent shapes: mean {mean.shape}, std {std.shape}, count {d['count'].shape}, "
            f"expected (C, {len(scales)}, {len(ratios)}, 6)",
            path=path,
        )
    orientation = str(d["orientation"])
    if orientation not in ORIENTATIONS:
        raise FileFormatError(f"unknown orientation {orientation!r}", path=path)
    return AnchorPriors(
        mean=mean,
        std=std,
        count=d["count"].astype(np.int64),
        num_objects=d["num_objects"].astype(np.int64),
        orientation=orientation,
        base_size=float(d["base_size"]),
        ratios=ratios,
        scales=scales,
    )


def cached_anchor_priors(path: PathLike, compute: Callable[[], AnchorPriors]) -> AnchorPriors:
    """Loads the priors from ``path`` if it exists, else calls ``compute()`` and saves them.

    Args:
      path: the ``.npz`` cache file.
      compute: zero-argument function returning the `AnchorPriors` (e.g. a ``functools.partial``
        of `compute_anchor_priors`).

    Returns:
      The cached or freshly computed priors.
    """
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    if path.exists():
        return load_anchor_priors(path)
    priors = compute()
    save_anchor_priors(path, priors)
    return priors


# ================================================================================ ground filter


def anchor_ground_mask(
    anchors,
    priors,
    P2,
    *,
    y_range: tuple[float, float] = (-0.5, 1.8),
    x_max: float = 40.0,
    use_fy_for_x: bool = True,
    exclude_disabled: bool = False,
) -> jax.Array:
    """GAC ground filter: anchors whose centre, back-projected at the prior depth, is near the road.

    ``X = (u - cx) z / f``, ``Y = (v - cy) z / fy`` with ``(u, v)`` the anchor centre and ``z`` the
    prior mean depth of each class (`jaxvision3d.geometry.ground.ground_anchor_filter`); an anchor
    is kept when for **any** class ``y_min < Y < y_max`` and ``|X| < x_max``. ``use_fy_for_x=True``
    (default) divides X by ``fy`` like the reference (the shipped priors and configs were tuned
    with it; identical for square pixels such as KITTI's); ``False`` uses ``fx``. As in the
    reference, disabled bins (mean depth -100) are not special-cased, so an anchor just above the
    horizon can pass with a negative depth (it is then ignored in training and dropped at
    inference); ``exclude_disabled=True`` rejects those. jit-able; vmap over ``P2`` for a batch.

    Args:
      anchors: ``(N, 4)`` anchors ``[x1, y1, x2, y2]``, pixels.
      priors: ``(N, C, 6, 2)`` prior table (`AnchorPriors.table`) or an `AnchorPriors`.
      P2: ``(3, 4)`` projection matrix of the network input image.
      y_range: open interval of allowed centre heights Y (camera frame, y down), metres.
      x_max: allowed ``|X|``, metres.
      use_fy_for_x: divide X by ``fy`` (reference) instead of ``fx``.
      exclude_disabled: drop classes whose prior depth is <= 0 from the "any".

    Returns:
      ``(N,)`` bool, True for anchors to use.
    """
    if isinstance(priors, AnchorPriors):
        priors = priors.table(np.asarray(anchors))
    anchors, priors = _as_float(anchors), _as_float(priors)
    if anchors.ndim != 2 or anchors.shape[1] != 4:
        raise ShapeError(f"anchors must be (N, 4), got {tuple(anchors.shape)}")
    if priors.ndim != 4 or priors.shape[0] != anchors.shape[0] or priors.shape[2:] != (6, 2):
        raise ShapeError(f"priors must be (N, C, 6, 2), got {tuple(priors.shape)}")
    P2 = _check_P(P2)
    u = 0.5 * (anchors[:, 0] + anchors[:, 2])
    v = 0.5 * (anchors[:, 1] + anchors[:, 3])
    z = priors[:, :, 0, 0]  # (N, C)
    keep = ground.ground_anchor_filter(
        u[:, None],
        v[:, None],
        z,
        fx=P2[0, 0],
        fy=P2[1, 1],
        cx=P2[0, 2],
        cy=P2[1, 2],
        y_range=y_range,
        x_max=x_max,
        use_fy_for_x=use_fy_for_x,
    )
    if exclude_disabled:
        keep = keep & (z > 0)
    return jnp.any(keep, axis=1)


# ================================================================================ assignment


class Assignment(NamedTuple):
    """Result of `assign`, per anchor.

    Attributes:
      labels: ``(A,)`` int32: 1 foreground, 0 background, -1 ignored.
      gt_index: ``(A,)`` int32 index of the matched GT (meaningful where ``labels == 1``; always
        a valid index into the padded GT, so it can be gathered with).
      max_iou: ``(A,)`` highest IoU with a real GT (0 without any).
    """

    labels: jax.Array
    gt_index: jax.Array
    max_iou: jax.Array


def assign(
    anchors,
    gt_boxes,
    gt_mask,
    *,
    fg_iou: float = 0.5,
    bg_iou: float = 0.4,
    low_quality: bool = False,
    min_iou: float = 0.0,
    gt_max_assign_all: bool = True,
    anchor_mask=None,
) -> Assignment:
    """Max-IoU assignment of anchors to (padded) ground-truth 2D boxes.

    Reference rules: background when the best IoU is in ``[0, bg_iou)``, foreground (matched to
    the argmax GT) when ``>= fg_iou``, ignored in between. With ``low_quality`` every real GT whose
    best IoU is ``>= min_iou`` (and > 0) also claims the anchors reaching it (all of them with
    ``gt_max_assign_all``, else the first), later GTs winning ties, as the reference loop does. The
    reference would let a GT with best IoU 0 claim every anchor at ``min_iou = 0``; that case is
    excluded here. Anchors outside ``anchor_mask`` (the ground filter) are ignored and take no part
    in the low-quality maxima, as when the reference removes them before assigning. Without any
    real GT every (masked-in) anchor is background. One image; vmap for a batch.

    Args:
      anchors: ``(A, 4)`` anchors ``[x1, y1, x2, y2]``, pixels.
      gt_boxes: ``(G, 4)`` GT 2D boxes, pixels (padding rows arbitrary).
      gt_mask: ``(G,)`` bool, True for real objects.
      fg_iou: foreground threshold.
      bg_iou: background threshold.
      low_quality: also match each GT to its best anchors.
      min_iou: lowest IoU a low-quality match may have.
      gt_max_assign_all: low-quality match to all anchors tying for the GT's best IoU.
      anchor_mask: optional ``(A,)`` bool, False for anchors to ignore.

    Returns:
      The `Assignment`.
    """
    anchors, gt_boxes = _as_float(anchors), _as_float(gt_boxes)
    if anchors.ndim != 2 or anchors.shape[1] != 4:
        raise ShapeError(f"anchors must be (A, 4), got {tuple(anchors.shape)}")
    if gt_boxes.ndim != 2 or gt_boxes.shape[1] != 4:
        raise ShapeError(f"gt_boxes must be (G, 4), got {tuple(gt_boxes.shape)}")
    gt_mask = jnp.asarray(gt_mask, bool)
    if gt_mask.shape != gt_boxes.shape[:1]:
        raise ShapeError(f"gt_mask must be ({gt_boxes.shape[0]},), got {tuple(gt_mask.shape)}")
    num_anchors, num_gt = anchors.shape[0], gt_boxes.shape[0]
    amask = (
        jnp.ones((num_anchors,), bool) if anchor_mask is None else jnp.asarray(anchor_mask, bool)
    )
    if num_gt == 0:
        labels = jnp.where(amask, 0, -1).astype(jnp.int32)
        zeros = jnp.zeros((num_anchors,), anchors.dtype)
        return Assignment(labels, jnp.zeros((num_anchors,), jnp.int32), zeros)
    iou = iou_2d(anchors, gt_boxes)  # (A, G)
    iou = jnp.where(gt_mask[None, :], iou, -1.0)
    gt_index = jnp.argmax(iou, axis=1).astype(jnp.int32)
    max_iou = jnp.maximum(jnp.max(iou, axis=1), 0.0)
    labels = jnp.where(max_iou < bg_iou, 0, -1)
    labels = jnp.where(max_iou >= fg_iou, 1, labels)
    if low_quality:
        iou_in = jnp.where(amask[:, None], iou, -1.0)
        gt_max = jnp.max(iou_in, axis=0)  # (G,)
        claims = gt_mask & (gt_max >= min_iou) & (gt_max > 0)
        if gt_max_assign_all:
            hit = (iou_in == gt_max[None, :]) & amask[:, None]
        else:
            best_anchor = jnp.argmax(iou_in, axis=0)
            hit = jnp.arange(num_anchors)[:, None] == best_anchor[None, :]
        hit = hit & claims[None, :]
        last = num_gt - 1 - jnp.argmax(hit[:, ::-1], axis=1)  # the last claiming GT wins
        any_hit = jnp.any(hit, axis=1)
        gt_index = jnp.where(any_hit, last, gt_index).astype(jnp.int32)
        labels = jnp.where(any_hit, 1, labels)
    labels = jnp.where(amask, labels, -1).astype(jnp.int32)
    return Assignment(labels, gt_index, max_iou)


# ================================================================================ coding


def _orientation_values(alpha, orientation: str):
    if orientation == "sin2a_cos2a":
        return jnp.sin(2.0 * alpha), jnp.cos(2.0 * alpha)
    return jnp.sin(alpha), jnp.cos(alpha)


def encode(
    anchors,
    gt_boxes_2d,
    gt_center_2d,
    gt_z,
    gt_alpha,
    gt_dims,
    priors,
    *,
    orientation: str = "sin2a_cos2a",
) -> tuple[jax.Array, jax.Array]:
    """Regression and facing targets of anchors for their matched objects (reference ``_encode``).

    Elementwise over leading ``...`` axes. Boxes must have positive width and height (``dw, dh``
    take logs); `build_targets` substitutes safe values on non-positive anchors.

    Args:
      anchors: ``(..., 4)`` anchors ``[x1, y1, x2, y2]``, pixels.
      gt_boxes_2d: ``(..., 4)`` matched GT 2D boxes, pixels.
      gt_center_2d: ``(..., 2)`` ``(u, v)`` projection of the GT 3D box's geometric centre, pixels.
      gt_z: ``(...)`` GT depth (camera z of the centre), metres.
      gt_alpha: ``(...)`` GT observation angle, radians. `lift_to_3d` inverts ``ry ->
        alpha`` with the projected-centre formula (`boxes3d.ry_to_alpha_from_u`); labels whose
        alpha follows KITTI's ``ry - atan2(x, z)`` differ from it by the few-mrad parallax of
        ``P2``'s translation.
      gt_dims: ``(..., 3)`` GT size ``[w, h, l]``, metres.
      priors: ``(..., 6, 2)`` prior ``[mean, std]`` of `PRIOR_CHANNELS` for the anchor's bin and
        the GT's class.
      orientation: ``"sin2a_cos2a"`` or ``"sin_cos"``.

    Returns:
      ``(targets, facing)``: ``(..., 12)`` targets (module docstring, already divided by
      `REG_STDS`) and ``(...)`` float facing target ``cos(alpha) > 0``.
    """
    _check_orientation(orientation)
    anchors, gt = _as_float(anchors), _as_float(gt_boxes_2d)
    _check_last(anchors, 4, "anchors", "[x1, y1, x2, y2]")
    _check_last(gt, 4, "gt_boxes_2d", "[x1, y1, x2, y2]")
    center, dims, priors = _as_float(gt_center_2d), _as_float(gt_dims), _as_float(priors)
    _check_last(center, 2, "gt_center_2d", "(u, v)")
    _check_last(dims, 3, "gt_dims", "[w, h, l]")
    if priors.ndim < 2 or priors.shape[-2:] != (6, 2):
        raise ShapeError(f"priors must have shape (..., 6, 2), got {tuple(priors.shape)}")
    z, alpha = _as_float(gt_z), _as_float(gt_alpha)
    pw = anchors[..., 2] - anchors[..., 0]
    ph = anchors[..., 3] - anchors[..., 1]
    px = anchors[..., 0] + 0.5 * pw
    py = anchors[..., 1] + 0.5 * ph
    gw = gt[..., 2] - gt[..., 0]
    gh = gt[..., 3] - gt[..., 1]
    gx = gt[..., 0] + 0.5 * gw
    gy = gt[..., 1] + 0.5 * gh
    o1, o2 = _orientation_values(alpha, orientation)
    mean, std = priors[..., 0], priors[..., 1]
    raw = jnp.stack(
        [
            (gx - px) / pw,
            (gy - py) / ph,
            jnp.log(gw / pw),
            jnp.log(gh / ph),
            (center[..., 0] - px) / pw,
            (center[..., 1] - py) / ph,
            (z - mean[..., 0]) / std[..., 0],
            (o1 - mean[..., 1]) / std[..., 1],
            (o2 - mean[..., 2]) / std[..., 2],
            (dims[..., 0] - mean[..., 3]) / std[..., 3],
            (dims[..., 1] - mean[..., 4]) / std[..., 4],
            (dims[..., 2] - mean[..., 5]) / std[..., 5],
        ],
        axis=-1,
    )
    targets = raw / jnp.asarray(REG_STDS, raw.dtype)
    facing = (jnp.cos(alpha) > 0).astype(raw.dtype)
    return targets, facing


def decode(
    anchors,
    deltas,
    facing_logits,
    priors,
    class_ids,
    *,
    orientation: str = "sin2a_cos2a",
) -> dict[str, jax.Array]:
    """Inverts `encode` for network predictions (reference ``_decode``).

    ``alpha = atan2(o1, o2) / 2``, plus ``pi`` where the facing probability is below 0.5
    (``"sin2a_cos2a"``), or ``atan2(o1, o2)`` (``"sin_cos"``; ``facing_logits`` unused), wrapped
    to ``[-pi, pi)``. Use `lift_to_3d` for KITTI 3D boxes. Elementwise over ``(N,)``.

    Args:
      anchors: ``(N, 4)`` anchors ``[x1, y1, x2, y2]``, pixels.
      deltas: ``(N, 12)`` predicted targets (module docstring layout).
      facing_logits: ``(N,)`` facing logits (``cos alpha > 0``), or None for ``"sin_cos"``.
      priors: ``(N, C, 6, 2)`` prior table rows of the anchors.
      class_ids: ``(N,)`` int class whose priors decode each anchor (the predicted class).
      orientation: ``"sin2a_cos2a"`` or ``"sin_cos"``.

    Returns:
      dict with ``box_2d`` ``(N, 4)`` pixels, ``center_2d`` ``(N, 2)`` projected 3D centre
      ``(u, v)`` pixels, ``z`` ``(N,)`` metres, ``alpha`` ``(N,)`` radians, ``dims`` ``(N, 3)``
      ``[w, h, l]`` metres, and ``valid`` ``(N,)`` bool (prior depth > 0: False for disabled
      bins, which the reference drops).
    """
    _check_orientation(orientation)
    anchors, deltas, priors = _as_float(anchors), _as_float(deltas), _as_float(priors)
    if anchors.ndim != 2 or anchors.shape[1] != 4:
        raise ShapeError(f"anchors must be (N, 4), got {tuple(anchors.shape)}")
    n = anchors.shape[0]
    if deltas.shape != (n, 12):
        raise ShapeError(f"deltas must be ({n}, 12), got {tuple(deltas.shape)}")
    if priors.ndim != 4 or priors.shape[0] != n or priors.shape[2:] != (6, 2):
        raise ShapeError(f"priors must be ({n}, C, 6, 2), got {tuple(priors.shape)}")
    class_ids = jnp.asarray(class_ids, jnp.int32)
    if class_ids.shape != (n,):
        raise ShapeError(f"class_ids must be ({n},), got {tuple(class_ids.shape)}")
    if orientation == "sin2a_cos2a" and facing_logits is None:
        raise Jaxvision3dError('facing_logits are required with orientation="sin2a_cos2a"')
    sel = jnp.take_along_axis(priors, class_ids[:, None, None, None], axis=1)[:, 0]  # (N, 6, 2)
    mean, std = sel[..., 0], sel[..., 1]
    d = deltas * jnp.asarray(REG_STDS, deltas.dtype)
    pw = anchors[:, 2] - anchors[:, 0]
    ph = anchors[:, 3] - anchors[:, 1]
    px = anchors[:, 0] + 0.5 * pw
    py = anchors[:, 1] + 0.5 * ph
    cx = px + d[:, 0] * pw
    cy = py + d[:, 1] * ph
    w = jnp.exp(d[:, 2]) * pw
    h = jnp.exp(d[:, 3]) * ph
    box_2d = jnp.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], axis=-1)
    center = jnp.stack([px + d[:, 4] * pw, py + d[:, 5] * ph], axis=-1)
    val = d[:, 6:12] * std + mean  # (N, 6): z, o1, o2, w, h, l
    if orientation == "sin2a_cos2a":
        alpha = 0.5 * jnp.arctan2(val[:, 1], val[:, 2])
        facing = jax.nn.sigmoid(_as_float(facing_logits).reshape(n))
        alpha = jnp.where(facing < 0.5, alpha + math.pi, alpha)
    else:
        alpha = jnp.arctan2(val[:, 1], val[:, 2])
    return {
        "box_2d": box_2d,
        "center_2d": center,
        "z": val[:, 0],
        "alpha": boxes3d.wrap_angle(alpha),
        "dims": val[:, 3:6],
        "valid": mean[:, 0] > 0,
    }


def backproject_center(P2, center_2d, z) -> jax.Array:
    """Camera-frame point that projects to ``(u, v)`` through ``P2`` at camera depth ``z``.

    Solves ``(P[0] - u P[2]) . [X, Y, z, 1] = 0`` and ``(P[1] - v P[2]) . [X, Y, z, 1] = 0`` for
    ``X, Y``: the exact inverse of `jaxvision3d.geometry.boxes3d.project_points` including the
    translation column of ``P2`` (the reference's ``BackProjection`` drops ``P[2, 3]`` and the
    skew; KITTI's are a few mm and 0). Elementwise over ``...``.

    Args:
      P2: ``(3, 4)`` projection matrix.
      center_2d: ``(..., 2)`` pixels ``(u, v)``.
      z: ``(...)`` camera depth Z, metres.

    Returns:
      ``(..., 3)`` point ``(X, Y, Z)`` in the camera frame, metres.
    """
    P = _check_P(P2)
    center, z = _as_float(center_2d), _as_float(z)
    _check_last(center, 2, "center_2d", "(u, v)")
    u, v = center[..., 0], center[..., 1]
    # Row i of the system: a_i X + b_i Y = -(c_i z + d_i), with row = P[i] - pix_i P[2].
    r0 = P[0][(None,) * u.ndim] - u[..., None] * P[2]
    r1 = P[1][(None,) * v.ndim] - v[..., None] * P[2]
    rhs0 = -(r0[..., 2] * z + r0[..., 3])
    rhs1 = -(r1[..., 2] * z + r1[..., 3])
    det = r0[..., 0] * r1[..., 1] - r0[..., 1] * r1[..., 0]
    det = jnp.where(jnp.abs(det) > 1e-12, det, 1e-12)
    x = (rhs0 * r1[..., 1] - r0[..., 1] * rhs1) / det
    y = (r0[..., 0] * rhs1 - rhs0 * r1[..., 0]) / det
    return jnp.stack([x, y, jnp.broadcast_to(z, x.shape)], axis=-1)


def lift_to_3d(P2, center_2d, z, alpha, dims) -> jax.Array:
    """KITTI 3D boxes from decoded projected centres, depths, angles and sizes.

    The geometric centre is `backproject_center`; the KITTI bottom centre lies ``h / 2`` lower
    (``y + h / 2``, y down). ``ry = alpha + atan2(u - cx, fx)`` from the projected centre column
    (`jaxvision3d.geometry.boxes3d.alpha_to_ry_from_u`, the visualDet3D convention).

    Args:
      P2: ``(3, 4)`` projection matrix.
      center_2d: ``(..., 2)`` projected 3D centres ``(u, v)``, pixels.
      z: ``(...)`` depth, metres.
      alpha: ``(...)`` observation angle, radians.
      dims: ``(..., 3)`` ``[w, h, l]``, metres.

    Returns:
      ``(..., 7)`` boxes ``[x, y, z, h, w, l, ry]`` (bottom centre, camera frame).
    """
    P = _check_P(P2)
    dims = _as_float(dims)
    _check_last(dims, 3, "dims", "[w, h, l]")
    xyz = backproject_center(P, center_2d, z)
    u = _as_float(center_2d)[..., 0]
    ry = boxes3d.alpha_to_ry_from_u(alpha, u, fx=P[0, 0], cx=P[0, 2])
    w, h, l = dims[..., 0], dims[..., 1], dims[..., 2]
    return jnp.stack([xyz[..., 0], xyz[..., 1] + 0.5 * h, xyz[..., 2], h, w, l, ry], axis=-1)


# ================================================================================ targets


@functools.partial(
    jax.jit,
    static_argnames=(
        "fg_iou",
        "bg_iou",
        "low_quality",
        "min_iou",
        "gt_max_assign_all",
        "orientation",
    ),
)
def build_targets(
    anchors,
    priors,
    gt_boxes_2d,
    gt_boxes_3d,
    gt_alpha,
    gt_classes,
    gt_mask,
    P2,
    *,
    anchor_mask=None,
    fg_iou: float = 0.5,
    bg_iou: float = 0.4,
    low_quality: bool = False,
    min_iou: float = 0.0,
    gt_max_assign_all: bool = True,
    orientation: str = "sin2a_cos2a",
) -> dict[str, jax.Array]:
    """Classification, regression and facing targets of one image (assign + prior check + encode).

    Positives whose prior bin (for the GT's class) is disabled (mean depth <= 0) become ignored,
    as in the reference. Class targets are one-hot over the ``C`` classes for positives, all 0 for
    background and all -1 for ignored anchors. Regression / facing targets are 0 off positives.
    jit-compiled; vmap over the batch (``anchors`` and ``priors`` unbatched).

    Args:
      anchors: ``(A, 4)`` anchors, pixels.
      priors: ``(A, C, 6, 2)`` prior table (`AnchorPriors.table`).
      gt_boxes_2d: ``(G, 4)`` GT 2D boxes, pixels (padded).
      gt_boxes_3d: ``(G, 7)`` GT KITTI boxes ``[x, y, z, h, w, l, ry]`` (bottom centre).
      gt_alpha: ``(G,)`` GT observation angles, radians.
      gt_classes: ``(G,)`` int class indices (padding arbitrary, e.g. -1).
      gt_mask: ``(G,)`` bool, True for real objects.
      P2: ``(3, 4)`` projection matrix of the image.
      anchor_mask: optional ``(A,)`` bool ground filter (`anchor_ground_mask`).
      fg_iou: see `assign`.
      bg_iou: see `assign`.
      low_quality: see `assign`.
      min_iou: see `assign`.
      gt_max_assign_all: see `assign`.
      orientation: ``"sin2a_cos2a"`` or ``"sin_cos"``.

    Returns:
      dict: ``cls_targets`` ``(A, C)`` float in {-1, 0, 1}; ``reg_targets`` ``(A, 12)``;
      ``facing_targets`` ``(A,)`` float; ``positive`` ``(A,)`` bool; ``labels`` ``(A,)`` int32
      (1 / 0 / -1 after the prior check); ``gt_index`` ``(A,)`` int32; ``num_gt`` ``()`` int32.
    """
    anchors, priors = _as_float(anchors), _as_float(priors)
    gt3d = _as_float(gt_boxes_3d)
    _check_last(gt3d, 7, "gt_boxes_3d", "[x, y, z, h, w, l, ry]")
    gt_mask = jnp.asarray(gt_mask, bool)
    num_classes = priors.shape[1]
    result = assign(
        anchors,
        gt_boxes_2d,
        gt_mask,
        fg_iou=fg_iou,
        bg_iou=bg_iou,
        low_quality=low_quality,
        min_iou=min_iou,
        gt_max_assign_all=gt_max_assign_all,
        anchor_mask=anchor_mask,
    )
    labels, idx = result.labels, result.gt_index
    cls = jnp.clip(jnp.asarray(gt_classes, jnp.int32), 0, num_classes - 1)
    if gt3d.shape[0] == 0:  # no objects at all: nothing to gather
        gt3d = jnp.zeros((1, 7), anchors.dtype)
        gt_boxes_2d = jnp.zeros((1, 4), anchors.dtype)
        gt_alpha = jnp.zeros((1,), anchors.dtype)
        cls = jnp.zeros((1,), jnp.int32)
    anchor_cls = cls[idx]  # (A,)
    sel = jnp.take_along_axis(priors, anchor_cls[:, None, None, None], axis=1)[:, 0]  # (A, 6, 2)
    labels = jnp.where((labels == 1) & (sel[:, 0, 0] <= 0), -1, labels)
    positive = labels == 1

    matched3d = gt3d[idx]  # (A, 7)
    uv, _ = boxes3d.project_points(P2, boxes3d.box_center(matched3d))
    # Double-where: non-positives encode against their own anchor (finite logs), then zeroed.
    box2d = jnp.where(positive[:, None], _as_float(gt_boxes_2d)[idx], anchors)
    dims = jnp.stack([matched3d[:, 4], matched3d[:, 3], matched3d[:, 5]], axis=-1)
    safe_sel = jnp.where(positive[:, None, None], sel, jnp.array([0.0, 1.0], sel.dtype))
    reg, facing = encode(
        anchors,
        box2d,
        jnp.where(positive[:, None], uv, 0.0),
        matched3d[:, 2],
        _as_float(gt_alpha)[idx],
        dims,
        safe_sel,
        orientation=orientation,
    )
    reg = jnp.where(positive[:, None], reg, 0.0)
    facing = jnp.where(positive, facing, 0.0)
    one_hot = jax.nn.one_hot(anchor_cls, num_classes, dtype=anchors.dtype)
    cls_targets = jnp.where(
        positive[:, None], one_hot, jnp.where((labels == 0)[:, None], 0.0, -1.0)
    )
    return {
        "cls_targets": cls_targets,
        "reg_targets": reg,
        "facing_targets": facing,
        "positive": positive,
        "labels": labels,
        "gt_index": idx,
        "num_gt": jnp.sum(gt_mask).astype(jnp.int32),
    }
