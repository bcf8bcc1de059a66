"""GAC anchor grid: 2D anchor boxes over the stride-16 feature map and their (scale, ratio) bins.

Thesis chapter 2 (GAC); reference visualDet3D ``networks/heads/anchors.py``.

`generate_anchors` returns ``(N, 4)`` boxes ``[x1, y1, x2, y2]`` in pixels of the network input
image, flattened in ``(y, x, anchor)`` order: anchor ``n`` sits at feature-map row ``n // (W_f A)``,
column ``(n // A) % W_f``, shape ``a = n % A``. This is the order of a head output ``(H_f, W_f, A *
K)`` reshaped to ``(H_f W_f A, K)``. Within a location the ``A = len(ratios) * len(scales)`` shapes
are **ratio-major** (``a = ratio_index * len(scales) + scale_index``), as in the reference, so
imported weights line up. Centres are ``((j + 0.5) s, (i + 0.5) s)`` for stride ``s``; the
shape of scale ``k`` and ratio ``r = h / w`` has area ``(base_size scales[k])^2``,
``w = base_size scales[k] / sqrt(r)``, ``h = w r``. GAC defaults: stride 16, base size 24,
ratios ``(0.5, 1)``, scales ``2^(i/4)``, ``i = 0..15``: ``A = 32``, 46,080 anchors at
288 x 1280.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jaxvision3d.errors import Jaxvision3dError, ShapeError

#: GAC anchor scales ``2^(i/4)``, ``i = 0..15`` (heights 24 px ... about 323 px at ratio 1).
DEFAULT_SCALES: tuple[float, ...] = tuple(2.0 ** (i / 4.0) for i in range(16))
#: GAC anchor aspect ratios ``h / w``.
DEFAULT_RATIOS: tuple[float, ...] = (0.5, 1.0)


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
