"""OpenCV block-matching disparity targets (YOLOStereo3D's auxiliary disparity supervision).

YOLOStereo3D trains its auxiliary disparity head on ``cv2.StereoBM(numDisparities=192,
blockSize=25)`` disparities of the **preprocessed** grey pair (after CropTop and Resize, before
normalisation), negatives set to 0, max-reduced 4x4 to 1/4 resolution while keeping
full-resolution pixel units (visualDet3D ``scripts/disparity_compute.py``, issue #63). This module
computes the same targets (and ``cv2.StereoSGBM`` as an option), caches them on disk and scores
them against ground truth.

Conventions: disparity ``d = u_left - u_right`` in pixels of the image it is computed on
(``d > 0``); **0 means unknown** (OpenCV's invalid ``(minDisparity - 1) * 16`` and every other
negative are mapped to 0). OpenCV returns int16 fixed point with 4 fractional bits; it is divided
by 16 here. Stored PNGs are uint16 ``round(16 d)`` (lossless for OpenCV's output, up to 4095.9 px).

Measured on the Middlebury pairs in ``shared/data/stereo_gt`` (``benchmarks/stereo_targets.py``,
results in ``benchmarks/results/stereo_targets.json``): BM(192, 25) end-point error ~1.5 px
(motorcycle) / ~1.2 px (aloe) over ~55-60 % of the GT pixels; SGBM (block 5, 3-way) ~1.0 / 1.3 px
over ~70-75 %.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Mapping
from typing import Any, Literal

import cv2
import numpy as np

from jaxvision3d import io
from jaxvision3d.errors import FileFormatError, Jaxvision3dError, ShapeError

__all__ = [
    "DisparityCache",
    "StereoDisparity",
    "compute_disparity",
    "disparity_metrics",
    "disparity_target",
    "max_reduce",
    "read_disparity_png",
    "read_gt_disparity",
    "write_disparity_png",
]

PathLike = str | os.PathLike
Method = Literal["bm", "sgbm"]

#: Default block sizes: the YOLOStereo3D reference for BM, a common SGBM setting.
DEFAULT_BLOCK_SIZE = {"bm": 25, "sgbm": 5}
_CACHE_VERSION = 1


def _to_uint8(img: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(img)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (1, 3)):
        raise ShapeError(f"{name} must be (H, W) grey or (H, W, 3) RGB, got {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.number):
            raise ShapeError(f"{name} must be numeric, got dtype {arr.dtype}")
        arr = np.clip(np.rint(arr.astype(np.float32)), 0, 255).astype(np.uint8)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    return np.ascontiguousarray(arr)


def _grey(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _check_params(method: str, num_disparities: int, block_size: int) -> None:
    if method not in ("bm", "sgbm"):
        raise ValueError(f"method must be 'bm' or 'sgbm', got {method!r}")
    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(
            f"num_disparities must be a positive multiple of 16, got {num_disparities}"
        )
    if block_size % 2 == 0 or block_size < (5 if method == "bm" else 1) or block_size > 255:
        lo = 5 if method == "bm" else 1
        raise ValueError(f"block_size must be odd in [{lo}, 255] for {method}, got {block_size}")


def compute_disparity(
    left: np.ndarray,
    right: np.ndarray,
    *,
    method: Method = "bm",
    num_disparities: int = 192,
    block_size: int | None = None,
    uniqueness_ratio: int | None = None,
    speckle_window_size: int = 100,
    speckle_range: int = 2,
    sgbm_mode: Literal["sgbm", "hh", "3way"] = "3way",
) -> np.ndarray:
    """Disparity of a rectified pair by OpenCV block matching.

    Args:
      left, right: ``(H, W, 3)`` RGB or ``(H, W)`` grey images, uint8 or float in [0, 255]
        (the preprocessed pair **before** normalisation); same shape.
      method: ``"bm"`` (``cv2.StereoBM`` on grey images, the YOLOStereo3D reference) or
        ``"sgbm"`` (``cv2.StereoSGBM`` on the colour images, ``P1 = 8 c b^2``,
        ``P2 = 32 c b^2`` with ``c`` channels and ``b`` the block size, ``disp12MaxDiff = 1``).
      num_disparities: search range (a multiple of 16; reference 192). The leftmost
        ``num_disparities`` columns cannot be matched and come out 0.
      block_size: odd matching window (default 25 for BM, 5 for SGBM).
      uniqueness_ratio: OpenCV's margin in percent (default: OpenCV's BM default 15, 10 for SGBM).
      speckle_window_size, speckle_range: SGBM speckle filter (BM keeps OpenCV's defaults, as
        the reference).
      sgbm_mode: SGBM's ``MODE_SGBM`` (5 paths), ``MODE_HH`` (8 paths), ``MODE_SGBM_3WAY``.

    Returns:
      ``(H, W)`` float32 disparity in pixels, 0 where unknown.

    Raises:
      ShapeError: bad image shapes. ValueError: bad matcher parameters.
    """
    L, R = _to_uint8(left, "left"), _to_uint8(right, "right")
    if L.shape != R.shape:
        raise ShapeError(f"left {L.shape} and right {R.shape} differ in shape")
    if method not in DEFAULT_BLOCK_SIZE:
        raise ValueError(f"method must be 'bm' or 'sgbm', got {method!r}")
    bs = DEFAULT_BLOCK_SIZE[method] if block_size is None else int(block_size)
    _check_params(method, int(num_disparities), bs)
    if method == "bm":
        matcher = cv2.StereoBM_create(numDisparities=int(num_disparities), blockSize=int(bs))
        if uniqueness_ratio is not None:
            matcher.setUniquenessRatio(int(uniqueness_ratio))
        raw = matcher.compute(_grey(L), _grey(R))
    else:
        channels = 1 if L.ndim == 2 else 3
        modes = {
            "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
            "hh": cv2.STEREO_SGBM_MODE_HH,
            "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        }
        if sgbm_mode not in modes:
            raise ValueError(f"sgbm_mode must be one of {sorted(modes)}, got {sgbm_mode!r}")
        matcher = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=int(num_disparities),
            blockSize=int(bs),
            P1=8 * channels * bs * bs,
            P2=32 * channels * bs * bs,
            disp12MaxDiff=1,
            uniquenessRatio=10 if uniqueness_ratio is None else int(uniqueness_ratio),
            speckleWindowSize=int(speckle_window_size),
            speckleRange=int(speckle_range),
            mode=modes[sgbm_mode],
        )
        raw = matcher.compute(L, R)
    disp = raw.astype(np.float32) / 16.0
    disp[raw < 0] = 0.0
    return disp


def max_reduce(disparity: np.ndarray, factor: int = 4) -> np.ndarray:
    """Max over ``factor x factor`` blocks, values kept in full-resolution pixels.

    ``(H, W) -> (ceil(H/f), ceil(W/f))``; incomplete border blocks are padded with 0 (unknown).
    The reference reduces 288 x 1280 targets to 72 x 320.
    """
    d = np.asarray(disparity, np.float32)
    if d.ndim != 2:
        raise ShapeError(f"disparity must be (H, W), got {d.shape}")
    f = int(factor)
    if f < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    if f == 1:
        return d.copy()
    H, W = d.shape
    h, w = -(-H // f), -(-W // f)
    padded = np.zeros((h * f, w * f), np.float32)
    padded[:H, :W] = d
    return padded.reshape(h, f, w, f).max(axis=(1, 3))


def disparity_target(
    left: np.ndarray, right: np.ndarray, *, reduce: int = 4, **matcher: Any
) -> np.ndarray:
    """:func:`compute_disparity` then :func:`max_reduce` (YOLOStereo3D's stored targets).

    Returns:
      ``(ceil(H/reduce), ceil(W/reduce))`` float32 disparity in full-resolution pixels, 0 unknown.
    """
    return max_reduce(compute_disparity(left, right, **matcher), reduce)


# ===================================================================================== I/O


def write_disparity_png(path: PathLike, disparity: np.ndarray) -> None:
    """Writes a disparity map as a uint16 PNG of ``round(16 d)`` (atomically).

    Raises:
      ShapeError: not (H, W), negative or non-finite values, or values >= 4096 px.
    """
    d = np.asarray(disparity, np.float64)
    if d.ndim != 2:
        raise ShapeError(f"disparity must be (H, W), got {d.shape}")
    if not np.all(np.isfinite(d)) or d.min(initial=0) < 0 or d.max(initial=0) * 16 > 65535:
        raise ShapeError(
            f"disparity to {path} must be finite and in [0, 4096) px, "
            f"got range [{d.min(initial=0)}, {d.max(initial=0)}]"
        )
    io.atomic_write_bytes(path, io.encode_png(np.rint(d * 16).astype(np.uint16)))


def read_disparity_png(path: PathLike) -> np.ndarray:
    """Reads a uint16 x16 disparity PNG as float32 pixels (0 unknown).

    Raises:
      FileFormatError: missing, undecodable, or not a single-channel uint16 PNG.
    """
    return io.read_png16(path, scale=16.0, what="disparity PNG")


def read_gt_disparity(path: PathLike, *, png_scale: float | None = None) -> tuple:
    """Reads a ground-truth disparity map and its validity mask.

    * ``.npz``: its first array (``arr_0``), pixels; non-finite values (``inf``) are invalid
      (scikit-image's Middlebury 2014 motorcycle).
    * ``.png``: ``value / png_scale`` with ``png_scale`` 1 for uint8 (Middlebury 2006) and 256 for
      uint16 (KITTI stereo) by default; 0 is invalid.

    Returns:
      ``(disparity (H, W) float32 px, valid (H, W) bool)``; invalid pixels hold 0.

    Raises:
      FileFormatError: missing or unreadable file, unknown suffix, or not a 2D map.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileFormatError("ground-truth disparity not found", path=str(path))
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path) as z:
                if not z.files:
                    raise FileFormatError("empty npz", path=str(path))
                d = np.asarray(z["arr_0"] if "arr_0" in z.files else z[z.files[0]], np.float32)
        except (OSError, ValueError) as e:
            raise FileFormatError(f"cannot read npz: {e}", path=str(path)) from None
        valid = np.isfinite(d) & (d > 0)
    elif suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FileFormatError("cannot decode PNG", path=str(path))
        if raw.dtype not in (np.uint8, np.uint16):
            raise FileFormatError(f"expected uint8 or uint16 PNG, got {raw.dtype}", path=str(path))
        scale = png_scale if png_scale is not None else (1.0 if raw.dtype == np.uint8 else 256.0)
        valid = raw > 0
        d = raw.astype(np.float32) / np.float32(scale)
    else:
        raise FileFormatError(f"unknown disparity format {suffix!r} (.npz or .png)", path=str(path))
    if d.ndim != 2:
        raise FileFormatError(f"expected a 2D disparity map, got shape {d.shape}", path=str(path))
    return np.where(valid, d, 0.0).astype(np.float32), valid


def disparity_metrics(
    estimate: np.ndarray,
    gt: np.ndarray,
    *,
    gt_valid: np.ndarray | None = None,
    bad_threshold: float = 3.0,
) -> dict[str, float]:
    """End-point error of a disparity estimate against ground truth.

    Pixels are scored where both the GT is valid and the estimate is known (``> 0``).

    Args:
      estimate: ``(H, W)`` pixels, 0 unknown.
      gt: ``(H, W)`` pixels.
      gt_valid: ``(H, W)`` bool; default ``isfinite(gt) & (gt > 0)``.
      bad_threshold: pixels for the bad-pixel fraction.

    Returns:
      ``{"epe": mean |est - gt| px, "bad": fraction with error > bad_threshold, "density":
      scored / valid-GT pixels, "n_scored", "n_gt"}`` (epe and bad are NaN when nothing is
      scored).
    """
    est = np.asarray(estimate, np.float64)
    g = np.asarray(gt, np.float64)
    if est.shape != g.shape or est.ndim != 2:
        raise ShapeError(f"estimate {est.shape} and gt {g.shape} must be the same (H, W)")
    valid = (np.isfinite(g) & (g > 0)) if gt_valid is None else np.asarray(gt_valid, bool)
    scored = valid & np.isfinite(est) & (est > 0)
    err = np.abs(est[scored] - g[scored])
    n_gt = int(valid.sum())
    return {
        "epe": float(err.mean()) if err.size else float("nan"),
        "bad": float((err > bad_threshold).mean()) if err.size else float("nan"),
        "density": float(scored.sum() / n_gt) if n_gt else 0.0,
        "n_scored": int(scored.sum()),
        "n_gt": n_gt,
    }


# =================================================================================== cache


@dataclasses.dataclass(frozen=True)
class DisparityCache:
    """Disparity targets cached on disk, keyed by a caller key plus the parameters.

    The file name is a SHA-1 of ``(key, input shape, method, matcher parameters, reduce,
    version)``, so a change of any parameter misses the cache. The key must identify the
    **preprocessed** pair: e.g. the left image path plus a tag of a deterministic preprocessing
    (``"image_2/000001.png|crop100|288x1280"``). Random augmentation must not be cached.
    Writes are atomic (safe with loader worker threads / processes).

    Attributes:
      root: cache folder.
      method, num_disparities, block_size: see :func:`compute_disparity` (``block_size=None``:
        the method's default).
      reduce: max-reduce factor (4, the reference; 1 keeps full resolution).
      fmt: ``"png"`` (uint16 x16) or ``"npz"`` (float32).
      matcher: extra keyword arguments of :func:`compute_disparity`.
    """

    root: PathLike
    method: Method = "bm"
    num_disparities: int = 192
    block_size: int | None = None
    reduce: int = 4
    fmt: Literal["png", "npz"] = "png"
    matcher: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.fmt not in ("png", "npz"):
            raise ValueError(f"fmt must be 'png' or 'npz', got {self.fmt!r}")
        bs = self.block_size if self.block_size is not None else DEFAULT_BLOCK_SIZE.get(self.method)
        if bs is None:
            raise ValueError(f"method must be 'bm' or 'sgbm', got {self.method!r}")
        _check_params(self.method, self.num_disparities, bs)

    def params(self) -> dict[str, Any]:
        """Everything that determines the result (hashed into the file name)."""
        return {
            "method": self.method,
            "num_disparities": int(self.num_disparities),
            "block_size": int(self.block_size or DEFAULT_BLOCK_SIZE[self.method]),
            "reduce": int(self.reduce),
            "matcher": {k: self.matcher[k] for k in sorted(self.matcher)},
            "version": _CACHE_VERSION,
        }

    def path(self, key: str, shape: tuple[int, ...]) -> pathlib.Path:
        """The cache file of ``key`` for inputs of ``shape``."""
        digest = io.cache_key(
            {"key": str(key), "shape": list(shape[:2]), **self.params()}, length=24
        )
        return pathlib.Path(self.root) / f"{digest}.{self.fmt}"

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The target without the cache."""
        return disparity_target(
            left,
            right,
            reduce=self.reduce,
            method=self.method,
            num_disparities=self.num_disparities,
            block_size=self.block_size,
            **self.matcher,
        )

    def get(self, left: np.ndarray, right: np.ndarray, *, key: str) -> np.ndarray:
        """The cached target of ``key``, computed and stored on a miss.

        Returns:
          ``(ceil(H/reduce), ceil(W/reduce))`` float32 disparity, full-resolution pixels.

        Raises:
          FileFormatError: a cache file exists but is corrupt or has the wrong shape.
        """
        shape = np.shape(left)
        path = self.path(key, shape)
        expected = (-(-shape[0] // self.reduce), -(-shape[1] // self.reduce))
        if path.is_file():
            disp = self._read(path)
            if disp.shape != expected:
                raise FileFormatError(
                    f"cached disparity has shape {disp.shape}, expected {expected} (key {key!r})",
                    path=str(path),
                )
            return disp
        disp = self.compute(left, right)
        if self.fmt == "png":
            write_disparity_png(path, disp)
        else:
            io.atomic_write(path, lambda p: _savez(p, disp))
        return disp

    def _read(self, path: pathlib.Path) -> np.ndarray:
        if self.fmt == "png":
            return read_disparity_png(path)
        try:
            with np.load(path) as z:
                return np.asarray(z["disparity"], np.float32)
        except (OSError, ValueError, KeyError) as e:
            raise FileFormatError(f"corrupt cached disparity: {e}", path=str(path)) from None


def _savez(p: pathlib.Path, disp: np.ndarray) -> None:
    with open(p, "wb") as f:
        np.savez_compressed(f, disparity=disp.astype(np.float32))


@dataclasses.dataclass(frozen=True)
class StereoDisparity:
    """Transform adding ``disparity`` (targets of ``image`` / ``image_right``) to a sample.

    Place it after all geometric transforms and before ``Normalize``; later geometric transforms
    would not update it. With a ``cache`` the key is ``sample[key_field] + "|" + tag``: use it
    only with deterministic preprocessing (no random warp / mirror before it).

    Attributes:
      method, num_disparities, block_size, reduce: see :func:`disparity_target`.
      cache: a :class:`DisparityCache` (its parameters are used instead of the above), or None.
      key_field: the sample key naming the pair for the cache (``image_path``).
      tag: describes the preprocessing in the cache key.
    """

    method: Method = "bm"
    num_disparities: int = 192
    block_size: int | None = None
    reduce: int = 4
    cache: DisparityCache | None = None
    key_field: str = "image_path"
    tag: str = ""

    random = False

    def __call__(self, sample: Mapping[str, Any], rng=None) -> dict:
        if "image" not in sample or "image_right" not in sample:
            raise Jaxvision3dError(
                f"StereoDisparity needs image and image_right (keys: {sorted(sample)})"
            )
        left, right = sample["image"], sample["image_right"]
        if self.cache is not None:
            if self.key_field not in sample:
                raise Jaxvision3dError(
                    f"StereoDisparity cache key field {self.key_field!r} missing from the sample"
                )
            disp = self.cache.get(left, right, key=f"{sample[self.key_field]}|{self.tag}")
        else:
            disp = disparity_target(
                left,
                right,
                reduce=self.reduce,
                method=self.method,
                num_disparities=self.num_disparities,
                block_size=self.block_size,
            )
        out = dict(sample)
        out["disparity"] = disp
        return out
