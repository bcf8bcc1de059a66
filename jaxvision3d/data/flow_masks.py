"""Optical-flow epipolar masks of independently moving objects (FSNet, thesis ch. 5), cached.

FSNet excludes moving objects from the photometric loss: with the known relative pose between the
target frame and a source frame, the optical-flow end point of a *static* pixel lies on its
epipolar line in the source image; a pixel whose flow ends farther than ``threshold`` pixels from
that line cannot be explained by the camera motion and is masked as "moving"
(:func:`jaxvision3d.geometry.epipolar.dynamic_mask`). The masks depend only on the images and the
poses, so they are computed once on the host (:func:`precompute_motion_masks`) and read back by
:class:`MotionMaskedDataset` for the loss.

Substitution: OpenCV flow instead of ARFlow
-------------------------------------------
The thesis (and the reference code's precompute hook) uses a pretrained ARFlow network. Its
weights are not available offline, so this module uses OpenCV's classical dense flow instead:

* ``"farneback"`` (default): ``cv2.calcOpticalFlowFarneback(prev=target, next=source)`` with the
  usual ``pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2``, no flags
  (:data:`FARNEBACK_PARAMS`). Chosen on the real KITTI odometry sample (sequence 02, 1241 x 376,
  3 targets x prev/next, ground-truth poses, a static scene): more levels change nothing there
  (OpenCV stops the pyramid before a level gets under 32 px, i.e. after 3 levels at 376 px);
  ``winsize`` 21/31, ``pyr_scale`` 0.7 with 7 levels and ``poly_n=7, poly_sigma=1.5`` were tried
  and none reduced the photometric error of the flow-warped source below the usual setting's
  (mean |grey difference| 6.3-7.1 against 13.6-16.2 without flow). It masks 3.4-7.0 % of the
  pixels at 5 px and 1.0-2.4 % at 10 px. It underestimates the largest motions (nearby trees at
  the right border, 40-70 px), which there still end near their epipolar lines.
* ``"dis"``: ``cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)``, ~3x faster, follows
  those large motions, lower photometric error on the same frames (4.8-5.3) and a similar masked
  share (3.2-8.3 % at 5 px); also the tests' independent second estimate.

Both are computed on grayscale uint8 (``cv2.COLOR_RGB2GRAY``). Classical flow is less accurate
than ARFlow on textureless regions, large motions and occlusion boundaries, so expect a few
percent of static pixels (road surface, image borders) to be masked, and moving objects to be
found where their motion has a component across the epipolar line. An object moving parallel to
the camera's translation (traffic driving along the road ahead of or towards the camera) keeps
its flow on the epipolar line and is *not* found by any epipolar test, whatever the flow
estimator. On a synthetic sequence whose cars change lanes (tests, 96 x 320, 1.29 px) the masks
covered 77-94 % (farneback) / 83-100 % (dis) of the pixels whose true flow ends more than twice
the threshold off its line, and 2-7 % of the static pixels.

Thresholds
----------
``threshold`` is in pixels (``normalized=False``): the thesis uses 10 px, the reference code's
hook 5 px, both at KITTI's full width (1242 px). Distances scale with the image, so at a lower
resolution use :func:`scaled_threshold` (e.g. 5 px at 1242 -> 1.3 px at 320 wide). With
``normalized=True`` the threshold is the dimensionless ``|distance| / |flow|`` of
:func:`jaxvision3d.geometry.epipolar.dynamic_mask_flow_normalized` (reference default 5.0) and is
not scaled. ``threshold=None`` takes those defaults (10 px, or 5.0 normalized). With classical
flow the normalised test is fragile: near the epipole the flow is short and its noise dominates
the ratio, so 5.0 masked 19-28 % of the static KITTI sample with farneback.

Cache layout
------------
``cache_dir/<key>/`` with ``key`` a 16-hex-digit SHA-256 prefix of the dataset identity (class,
image paths of every target and its sources, the target frame numbers, the poses when the dataset
exposes ``T_world_cam``, the image size and the intrinsics of the first sample), the method, the
threshold, ``normalized`` and :data:`FORMAT_VERSION`. It holds one ``<frame>.npz`` per target
frame (``np.packbits`` of each source's ``(H, W)`` bool mask, row-major, keyed by source name)
and ``index.json``, written last: a folder without it is an interrupted run and is recomputed.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxvision3d import io
from jaxvision3d.errors import FileFormatError, Jaxvision3dError, ShapeError
from jaxvision3d.geometry import epipolar as _epipolar

__all__ = [
    "DEFAULT_THRESHOLD",
    "DEFAULT_THRESHOLD_NORMALIZED",
    "FARNEBACK_PARAMS",
    "FORMAT_VERSION",
    "METHODS",
    "MotionMaskCache",
    "MotionMaskedDataset",
    "cache_key",
    "motion_mask",
    "optical_flow",
    "pack_mask",
    "precompute_motion_masks",
    "scaled_threshold",
    "unpack_mask",
]

#: Version of the cache layout; part of the key, so a change invalidates old caches.
FORMAT_VERSION = 1
METHODS = ("farneback", "dis")
#: ``cv2.calcOpticalFlowFarneback`` parameters (see the module docstring for the choice).
FARNEBACK_PARAMS = {
    "pyr_scale": 0.5,
    "levels": 3,
    "winsize": 15,
    "iterations": 3,
    "poly_n": 5,
    "poly_sigma": 1.2,
    "flags": 0,
}
#: Thesis: 10 px (at 1242 px width); the reference hook: 5 px.
DEFAULT_THRESHOLD = 10.0
#: The reference ARFlow hook's ``|distance| / |flow|`` threshold.
DEFAULT_THRESHOLD_NORMALIZED = 5.0
KITTI_WIDTH = 1242
_INDEX = "index.json"


# =====================================================================================
# Flow and masks
# =====================================================================================
def _gray(image: Any, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise Jaxvision3dError(f"{name} must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    if image.ndim == 3 and image.shape[-1] == 3:
        import cv2

        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    raise ShapeError(f"{name} must be (H, W), (H, W, 1) or (H, W, 3) RGB, got shape {image.shape}")


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise Jaxvision3dError(f"unknown optical flow method {method!r}; expected one of {METHODS}")
    return method


def optical_flow(target: Any, source: Any, *, method: str = "farneback") -> np.ndarray:
    """Dense optical flow from ``target`` to ``source``: ``x_src = (u, v) + flow[v, u]``.

    Args:
      target: ``(H, W, 3)`` uint8 RGB, or ``(H, W)`` / ``(H, W, 1)`` uint8 grey.
      source: the same shape as ``target``.
      method: ``"farneback"`` (:data:`FARNEBACK_PARAMS`) or ``"dis"`` (DIS, medium preset); see
        the module docstring.

    Returns:
      ``(H, W, 2)`` float32 flow in pixels, ``(du, dv)``.

    Raises:
      Jaxvision3dError: unknown method or non-uint8 images.
      ShapeError: images of different sizes or of an unsupported shape.
    """
    import cv2

    _check_method(method)
    tgt, src = _gray(target, "target"), _gray(source, "source")
    if tgt.shape != src.shape:
        raise ShapeError(
            f"target and source differ in size: {np.shape(target)} vs {np.shape(source)}"
        )
    if min(tgt.shape) < 2:
        raise ShapeError(f"images must be at least 2 x 2 pixels, got {tgt.shape}")
    if method == "farneback":
        p = FARNEBACK_PARAMS
        flow = cv2.calcOpticalFlowFarneback(
            tgt,
            src,
            None,
            p["pyr_scale"],
            p["levels"],
            p["winsize"],
            p["iterations"],
            p["poly_n"],
            p["poly_sigma"],
            p["flags"],
        )
    else:
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        flow = dis.calc(tgt, src, None)
    return np.asarray(flow, np.float32)


def scaled_threshold(threshold_px: float, width: int, reference_width: int = KITTI_WIDTH) -> float:
    """A pixel threshold given at ``reference_width`` scaled to images ``width`` pixels wide.

    Epipolar distances scale with the image: the thesis' 10 px (reference code: 5 px) at KITTI's
    1242 px is ``10 * width / 1242`` px at ``width``. E.g. ``scaled_threshold(5, 320) = 1.29``.

    Raises:
      Jaxvision3dError: non-positive or non-finite arguments.
    """
    for name, value in (
        ("threshold_px", threshold_px),
        ("width", width),
        ("reference_width", reference_width),
    ):
        if not (np.isfinite(value) and value > 0):
            raise Jaxvision3dError(f"{name} must be a positive number, got {value!r}")
    return float(threshold_px) * float(width) / float(reference_width)


def _resolve_threshold(threshold: float | None, normalized: bool) -> float:
    if threshold is None:
        return DEFAULT_THRESHOLD_NORMALIZED if normalized else DEFAULT_THRESHOLD
    threshold = float(threshold)
    if not (np.isfinite(threshold) and threshold >= 0):
        raise Jaxvision3dError(f"threshold must be a finite number >= 0, got {threshold!r}")
    return threshold


def _mask_impl(flow, K_tgt, K_src, T_src_tgt, threshold, normalized: bool):
    if normalized:
        return _epipolar.dynamic_mask_flow_normalized(
            flow, K_tgt, K_src, T_src_tgt, threshold=threshold
        )
    return _epipolar.dynamic_mask(flow, K_tgt, K_src, T_src_tgt, threshold=threshold)


# One compilation per (shape, normalized): the threshold is traced.
_mask_jit = jax.jit(_mask_impl, static_argnames=("normalized",))


def _matrix(value: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    array = np.asarray(value, np.float64)
    if array.shape != shape:
        raise ShapeError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise Jaxvision3dError(f"{name} must be finite")
    return array


def motion_mask(
    target: Any,
    source: Any,
    K_tgt: Any,
    K_src: Any,
    T_src_tgt: Any,
    *,
    method: str = "farneback",
    threshold: float | None = None,
    normalized: bool = False,
    flow: Any = None,
) -> np.ndarray:
    """Moving-object mask of ``target`` against ``source``: True where the pixel moves.

    Computes :func:`optical_flow` (unless ``flow`` is given) and thresholds the epipolar distance
    of its end points (:func:`jaxvision3d.geometry.epipolar.dynamic_mask`, or its normalised
    variant), under one ``jax.jit`` compiled once per image shape.

    Args:
      target, source: images as for :func:`optical_flow`.
      K_tgt, K_src: ``(3, 3)`` intrinsics (pixels).
      T_src_tgt: ``(4, 4)`` pose mapping target-frame points into the source frame.
      method: flow method when ``flow`` is None.
      threshold: pixels (``normalized=False``; scale it with :func:`scaled_threshold` for
        low-resolution images) or the ``|d| / |flow|`` ratio (``normalized=True``). None: 10 px,
        or 5.0 normalized.
      normalized: use the flow-normalised distance.
      flow: optional precomputed ``(H, W, 2)`` target-to-source flow; ``target`` and ``source``
        are then not used (pass None, or the target to have its size checked).

    Returns:
      ``(H, W)`` bool NumPy array.

    Raises:
      ShapeError / Jaxvision3dError: as :func:`optical_flow`, or malformed ``K``/``T``/``flow``.
    """
    threshold = _resolve_threshold(threshold, normalized)
    K_tgt = _matrix(K_tgt, (3, 3), "K_tgt")
    K_src = _matrix(K_src, (3, 3), "K_src")
    T_src_tgt = _matrix(T_src_tgt, (4, 4), "T_src_tgt")
    if flow is None:
        flow = optical_flow(target, source, method=method)
    else:
        _check_method(method)
        flow = np.asarray(flow, np.float32)
        if flow.ndim != 3 or flow.shape[-1] != 2:
            raise ShapeError(f"flow must have shape (H, W, 2), got {flow.shape}")
        if target is not None and tuple(np.shape(target)[:2]) != flow.shape[:2]:
            raise ShapeError(
                f"flow of shape {flow.shape} does not match the target image {np.shape(target)}"
            )
    mask = _mask_jit(
        jnp.asarray(flow),
        jnp.asarray(K_tgt, jnp.float32),
        jnp.asarray(K_src, jnp.float32),
        jnp.asarray(T_src_tgt, jnp.float32),
        jnp.float32(threshold),
        normalized=bool(normalized),
    )
    return np.asarray(mask, dtype=bool)


# =====================================================================================
# Packing
# =====================================================================================
def pack_mask(mask: Any) -> np.ndarray:
    """``(H, W)`` bool -> ``(ceil(H W / 8),)`` uint8 (``np.packbits`` of the row-major mask)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ShapeError(f"mask must be (H, W), got shape {mask.shape}")
    return np.packbits(mask.astype(bool).reshape(-1))


def unpack_mask(packed: Any, shape: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`pack_mask`: ``(H, W)`` uint8, 1 = moving."""
    H, W = (int(s) for s in shape)
    packed = np.asarray(packed)
    if packed.dtype != np.uint8 or packed.shape != ((H * W + 7) // 8,):
        raise ShapeError(
            f"packed mask of {H} x {W} must be ({(H * W + 7) // 8},) uint8, "
            f"got {packed.shape} {packed.dtype}"
        )
    return np.unpackbits(packed, count=H * W).reshape(H, W)


# =====================================================================================
# Cache
# =====================================================================================
def _temporal_sources(sample: Mapping) -> list[str]:
    return [k for k in sample["image"] if k not in ("cur", "stereo")]


def _frame_id(sample: Mapping, index: int) -> int:
    return int(sample.get("frame", index))


def _dataset_identity(dataset: Any, first: Mapping) -> dict:
    """What the masks depend on besides the method: images, poses, size, intrinsics."""
    identity: dict[str, Any] = {"class": type(dataset).__qualname__, "len": len(dataset)}
    frames = getattr(dataset, "frames", None)
    paths = getattr(dataset, "image_paths", None)
    offsets = tuple(getattr(dataset, "frame_offsets", ()))
    if frames is None or paths is None:
        raise Jaxvision3dError(
            f"{type(dataset).__name__} has no 'frames'/'image_paths' to identify its masks by; "
            "pass identity=... (a string naming the data) to precompute_motion_masks"
        )
    frames = [int(f) for f in np.asarray(frames)]
    identity["frames"] = frames
    identity["offsets"] = list(offsets)
    identity["paths"] = [[str(paths[f])] + [str(paths[f + o]) for o in offsets] for f in frames]
    T = getattr(dataset, "T_world_cam", None)
    if isinstance(T, np.ndarray):
        identity["poses"] = io.array_digest(np.asarray(T, np.float64))
    return identity


def cache_key(identity: Any, *, method: str, threshold: float, normalized: bool, shape, K) -> str:
    """16 hex digits identifying one mask set (see the module docstring)."""
    payload = {
        "identity": identity,
        "method": method,
        "threshold": float(threshold),
        "normalized": bool(normalized),
        "shape": [int(s) for s in shape],
        "K": [round(float(x), 6) for x in np.asarray(K, np.float64).reshape(-1)],
        "version": FORMAT_VERSION,
    }
    return io.cache_key(payload, length=16)


def _frame_file(frame: int) -> str:
    return f"{int(frame):06d}.npz"


class MotionMaskCache:
    """A finished mask set on disk (only its folder and small index are held; pickles cheaply).

    Args:
      path: the ``cache_dir/<key>`` folder holding ``index.json``.

    Attributes:
      path: the folder.
      frames: target frame numbers, in dataset order.
      sources: temporal source names.
      shape: ``(H, W)``.
      method, threshold, normalized: how the masks were made.

    Raises:
      FileFormatError: a missing or malformed ``index.json``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        index_path = self.path / _INDEX
        try:
            index = json.loads(index_path.read_text())
            self.frames = tuple(int(f) for f in index["frames"])
            self.sources = tuple(str(s) for s in index["sources"])
            self.shape = tuple(int(s) for s in index["shape"])
            self.method = str(index["method"])
            self.threshold = float(index["threshold"])
            self.normalized = bool(index["normalized"])
            version = int(index["version"])
        except FileNotFoundError as e:
            raise FileFormatError("motion-mask cache index not found", path=str(index_path)) from e
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise FileFormatError(
                f"malformed motion-mask cache index ({e})", path=str(index_path)
            ) from e
        if version != FORMAT_VERSION or len(self.shape) != 2:
            raise FileFormatError(
                f"unsupported cache format {version} (expected {FORMAT_VERSION})",
                path=str(index_path),
            )
        self._frame_set = frozenset(self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return (
            f"MotionMaskCache({str(self.path)!r}, {len(self)} frames, sources={self.sources}, "
            f"method={self.method!r}, threshold={self.threshold}, normalized={self.normalized})"
        )

    def file(self, frame: int) -> pathlib.Path:
        """The ``.npz`` of a target frame number."""
        return self.path / _frame_file(frame)

    def get(self, frame: int) -> dict[str, np.ndarray]:
        """``{source_name: (H, W) uint8}`` of target frame number ``frame``, 1 = moving.

        Raises:
          KeyError: a frame the cache does not hold.
          FileFormatError: its file is missing, unreadable, or lacks a source / has a wrong size.
        """
        frame = int(frame)
        if frame not in self._frame_set:
            raise KeyError(f"frame {frame} is not in the motion-mask cache {self.path}")
        path = self.file(frame)
        try:
            with np.load(path, allow_pickle=False) as data:
                packed = {name: data[name] for name in self.sources}
        except FileNotFoundError as e:
            raise FileFormatError("motion-mask file not found", path=str(path)) from e
        except KeyError as e:
            raise FileFormatError(f"motion-mask file lacks source {e}", path=str(path)) from e
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise FileFormatError(f"cannot read motion-mask file ({e})", path=str(path)) from e
        try:
            return {name: unpack_mask(p, self.shape) for name, p in packed.items()}
        except ShapeError as e:
            raise FileFormatError(f"corrupt motion-mask file ({e})", path=str(path)) from e


def precompute_motion_masks(
    dataset: Any,
    cache_dir: str | os.PathLike,
    *,
    method: str = "farneback",
    threshold: float | None = None,
    normalized: bool = False,
    progress: bool = True,
    identity: Any = None,
) -> MotionMaskCache:
    """Computes (or reuses) one motion mask per (target, temporal source) of ``dataset``.

    Args:
      dataset: map-style, ``len`` and ``dataset[i]`` returning PosedSequence samples (``"image"``
        {``"cur"``, sources} uint8, ``"K"`` (3, 3), ``"T_src_tgt"`` {source: (4, 4)},
        ``"frame"``). ``"stereo"`` is skipped. Must expose ``frames`` and ``image_paths`` (as
        :class:`~jaxvision3d.data.sequence.PosedSequence` does) unless ``identity`` is given.
      cache_dir: parent folder; the masks go to ``cache_dir/<key>/``.
      method, threshold, normalized: as :func:`motion_mask` (``threshold`` in pixels at this
        dataset's resolution: see :func:`scaled_threshold`).
      progress: show a progress bar (stderr) while computing.
      identity: JSON-serialisable description of the data replacing the path-based identity.

    Returns:
      The :class:`MotionMaskCache`. A finished cache with the same key is reused without
      touching the flow (only ``dataset[0]`` is loaded, for the image size and ``K``); a folder
      without a readable ``index.json`` (an interrupted run) is recomputed.

    Raises:
      Jaxvision3dError: empty dataset, unknown method, a dataset without identity, samples
        without temporal sources or with differing sources/sizes.
    """
    _check_method(method)
    threshold = _resolve_threshold(threshold, normalized)
    n = len(dataset)
    if n == 0:
        raise Jaxvision3dError("the dataset is empty")
    first = dataset[0]
    sources = _temporal_sources(first)
    if not sources:
        raise Jaxvision3dError("samples have no temporal source images to compute masks against")
    shape = tuple(int(s) for s in np.shape(first["image"]["cur"])[:2])
    if identity is None:
        identity = _dataset_identity(dataset, first)
    key = cache_key(
        identity,
        method=method,
        threshold=threshold,
        normalized=normalized,
        shape=shape,
        K=first["K"],
    )
    folder = pathlib.Path(cache_dir) / key
    if (folder / _INDEX).is_file():
        try:
            return MotionMaskCache(folder)
        except FileFormatError:
            pass  # an unreadable index: recompute below
    folder.mkdir(parents=True, exist_ok=True)

    indices = range(n)
    if progress:
        try:
            from tqdm.auto import tqdm

            indices = tqdm(indices, desc=f"motion masks ({method})", file=sys.stderr)
        except ImportError:  # pragma: no cover - tqdm is a dependency of the training scripts
            pass
    frames = []
    for i in indices:
        sample = first if i == 0 else dataset[i]
        if _temporal_sources(sample) != sources:
            raise Jaxvision3dError(
                f"sample {i} has sources {_temporal_sources(sample)}, sample 0 has {sources}"
            )
        target = sample["image"]["cur"]
        if tuple(np.shape(target)[:2]) != shape:
            raise ShapeError(f"sample {i} has size {np.shape(target)[:2]}, sample 0 has {shape}")
        K = np.asarray(sample["K"], np.float64)
        packed = {}
        for name in sources:
            mask = motion_mask(
                target,
                sample["image"][name],
                K,
                K,
                sample["T_src_tgt"][name],
                method=method,
                threshold=threshold,
                normalized=normalized,
            )
            packed[name] = pack_mask(mask)
        frame = _frame_id(sample, i)
        frames.append(frame)
        io.atomic_write(
            folder / _frame_file(frame),
            lambda p, packed=packed: _savez(p, packed),
        )
    if len(set(frames)) != len(frames):
        raise Jaxvision3dError("the dataset's samples repeat a 'frame' number")
    index = {
        "version": FORMAT_VERSION,
        "method": method,
        "threshold": threshold,
        "normalized": bool(normalized),
        "shape": list(shape),
        "sources": sources,
        "frames": frames,
        "flow_params": FARNEBACK_PARAMS if method == "farneback" else {"preset": "medium"},
    }
    io.atomic_write(folder / _INDEX, lambda p: p.write_text(json.dumps(index, indent=1)))
    return MotionMaskCache(folder)


def _savez(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


# =====================================================================================
# Dataset wrapper
# =====================================================================================
class MotionMaskedDataset:
    """Adds ``sample["motion_mask"] = {source: (H, W) uint8}`` (1 = moving) to the samples.

    Holds only the wrapped dataset and the :class:`MotionMaskCache` (a folder and a small index),
    so it pickles cheaply to loader worker processes; masks are read per sample.

    Args:
      dataset: the map-style dataset the cache was computed from.
      cache: its :class:`MotionMaskCache`.

    Raises:
      Jaxvision3dError: the dataset and the cache differ in length.
    """

    def __init__(self, dataset: Any, cache: MotionMaskCache):
        if len(dataset) != len(cache):
            raise Jaxvision3dError(
                f"the dataset has {len(dataset)} samples but the cache {cache.path} "
                f"holds {len(cache)} frames"
            )
        self.dataset = dataset
        self.cache = cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        sample = self.dataset[i]
        masks = self.cache.get(_frame_id(sample, i))
        image = sample.get("image", {}).get("cur")
        if image is not None:
            for name, mask in masks.items():
                if mask.shape != tuple(np.shape(image)[:2]):
                    raise ShapeError(
                        f"motion mask {name!r} of frame {_frame_id(sample, i)} is {mask.shape} "
                        f"but the image is {np.shape(image)[:2]}"
                    )
        sample["motion_mask"] = masks
        return sample
