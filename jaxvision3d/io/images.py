"""Images and uint16 PNG maps (depth, disparity) with an explicit scale."""

from __future__ import annotations

import os
import pathlib

import cv2
import numpy as np

from jaxvision3d.errors import FileFormatError
from jaxvision3d.io.files import atomic_write_bytes

PathLike = str | os.PathLike

#: KITTI depth PNGs store ``depth * 256`` (0 = no measurement).
KITTI_DEPTH_SCALE = 256.0


def _read_unchanged(path: PathLike, what: str) -> tuple[pathlib.Path, np.ndarray]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileFormatError(f"{what} not found", path=str(path))
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileFormatError(f"cannot decode {what}: not a readable image", path=str(path))
    return path, image


def read_image(path: PathLike, *, channels: int | None = 3) -> np.ndarray:
    """Reads an 8-bit PNG / JPEG as RGB.

    Args:
      path: the image file.
      channels: 3 (default): ``(H, W, 3)``, grey images replicated to three channels; None:
        grey images come back as ``(H, W, 1)``. An alpha channel is dropped.

    Returns:
      ``uint8`` RGB array.

    Raises:
      FileFormatError: missing or undecodable file, or not 8-bit (a 16-bit PNG is not an image
        to convert silently: read it with `read_png16`).
    """
    if channels not in (3, None):
        raise ValueError(f"channels must be 3 or None, got {channels!r}")
    path, image = _read_unchanged(path, "image")
    if image.dtype != np.uint8:
        raise FileFormatError(f"expected an 8-bit image, got {image.dtype}", path=str(path))
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[-1] == 1:
        return np.repeat(image, 3, axis=-1) if channels == 3 else image
    return np.ascontiguousarray(image[..., 2::-1])  # BGR(A) -> RGB


def encode_png(array: np.ndarray, params: tuple[int, ...] = ()) -> bytes:
    """PNG bytes of an OpenCV-order array (BGR for colour)."""
    ok, buf = cv2.imencode(".png", array, list(params))
    if not ok:
        raise FileFormatError(f"PNG encoding failed for an array of {array.dtype} {array.shape}")
    return buf.tobytes()


def write_image(path: PathLike, rgb: np.ndarray) -> pathlib.Path:
    """Writes an ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) image as PNG, atomically."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3):
        raise FileFormatError(f"expected (H, W[, 3]) uint8, got {rgb.dtype} {rgb.shape}", path=path)
    bgr = rgb if rgb.ndim == 2 else np.ascontiguousarray(rgb[..., ::-1])
    return atomic_write_bytes(path, encode_png(bgr))


def read_png16(path: PathLike, *, scale: float, what: str = "depth PNG") -> np.ndarray:
    """Reads a single-channel uint16 PNG as float32 ``value / scale`` (0 stays 0 = no value).

    Raises:
      FileFormatError: missing or undecodable file, more than one channel, or not 16-bit.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    path, image = _read_unchanged(path, what)
    if image.ndim != 2 or image.dtype != np.uint16:
        raise FileFormatError(
            f"{what} must have 1 channel of 16-bit (uint16) values, "
            f"got {image.dtype} with shape {image.shape}",
            path=str(path),
        )
    return image.astype(np.float32) / np.float32(scale)


def write_png16(
    path: PathLike, values: np.ndarray, *, scale: float, rounding: str = "nearest"
) -> pathlib.Path:
    """Writes ``(H, W)`` non-negative values as a uint16 PNG of ``value * scale``, atomically.

    Args:
      path: output ``.png`` (parent folders are created).
      values: ``(H, W)`` finite, non-negative; 0 = no value.
      scale: counts per unit (256 for KITTI depth in metres, 16 for disparity targets).
      rounding: ``"nearest"``: ``round(value * scale)``, and a `FileFormatError` for values
        beyond ``65535 / scale``; ``"devkit"``: the KITTI depth devkit's writer, ``floor(value *
        scale)`` with a valid (> 0) value never written as 0 and clipping at 65535.

    Raises:
      FileFormatError: a shape other than ``(H, W)``, non-finite or negative values, values out
        of range (``"nearest"``), or an encoding failure.
    """
    v = np.asarray(values, np.float64)
    if v.ndim != 2:
        raise FileFormatError(f"expected an (H, W) map, got shape {v.shape}", path=str(path))
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise FileFormatError("values must be finite and non-negative", path=str(path))
    counts = v * scale
    if rounding == "nearest":
        counts = np.round(counts)
        if counts.max(initial=0) > 65535:
            raise FileFormatError(
                f"values beyond {65535 / scale:.3f} do not fit a uint16 PNG at scale {scale}",
                path=str(path),
            )
    elif rounding == "devkit":
        counts = np.where(v > 0, np.clip(np.floor(counts), 1.0, 65535.0), 0.0)
    else:
        raise ValueError(f"rounding must be 'nearest' or 'devkit', got {rounding!r}")
    return atomic_write_bytes(path, encode_png(counts.astype(np.uint16)))


def read_depth_png(path: PathLike, *, scale: float = KITTI_DEPTH_SCALE) -> np.ndarray:
    """A uint16 depth PNG as ``(H, W)`` float32 metres (``value / scale``; 0 = no depth)."""
    return read_png16(path, scale=scale, what="depth PNG")


def write_depth_png(
    path: PathLike, depth: np.ndarray, *, scale: float = KITTI_DEPTH_SCALE, rounding="nearest"
) -> pathlib.Path:
    """Writes ``(H, W)`` metres as a uint16 depth PNG (see `write_png16`)."""
    return write_png16(path, depth, scale=scale, rounding=rounding)
