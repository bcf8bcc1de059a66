"""Procedural noise textures with anti-aliased (trilinear mip-mapped) lookup.

A :class:`NoiseTexture` is a periodic tile of fractal noise (white noise shaped by a
``1 / |k|^beta`` spectrum, so it tiles seamlessly) with its mip pyramid (2 x 2 box averages).
Surfaces are textured by evaluating it at their hit point: world ``(X, Z)`` on the ground, face
coordinates on boxes. The lookup picks the pyramid level from the pixel footprint (the size of one
image pixel on the surface), so distant surfaces show the average rather than aliased speckle; that
keeps views of the same surface from two poses photometrically consistent, which self-supervised
depth relies on.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["NoiseTexture", "remap_flat"]

_CHUNK = 4096  # cv2.remap wants 2D maps with sides < 32767


def remap_flat(tile: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a periodic ``tile`` at texel coordinates of any shape.

    Args:
      tile: ``(S, S)`` float32, periodic.
      u, v: arrays of the same shape: column and row in texels (centres at integers), any range.

    Returns:
      float32 samples with the shape of ``u``.
    """
    shape = u.shape
    n = u.size
    size_v, size_u = tile.shape
    uf = np.asarray(u, dtype=np.float32).reshape(-1)
    vf = np.asarray(v, dtype=np.float32).reshape(-1)
    uf = uf - np.floor(uf * np.float32(1.0 / size_u)) * np.float32(size_u)
    vf = vf - np.floor(vf * np.float32(1.0 / size_v)) * np.float32(size_v)
    if n == 0:
        return np.zeros(shape, np.float32)
    rows = -(-n // _CHUNK)
    pad = rows * _CHUNK - n
    if pad:
        uf = np.concatenate([uf, np.zeros(pad, np.float32)])
        vf = np.concatenate([vf, np.zeros(pad, np.float32)])
    out = cv2.remap(
        tile,
        uf.reshape(rows, _CHUNK),
        vf.reshape(rows, _CHUNK),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(-1)[:n].reshape(shape)


def _remap(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of flat in-range coordinates (replicated border)."""
    n = u.size
    if n == 0:
        return np.zeros(0, np.float32)
    rows = -(-n // _CHUNK)
    pad = rows * _CHUNK - n
    uf = u.astype(np.float32, copy=False)
    vf = v.astype(np.float32, copy=False)
    if pad:
        uf = np.concatenate([uf, np.zeros(pad, np.float32)])
        vf = np.concatenate([vf, np.zeros(pad, np.float32)])
    out = cv2.remap(
        image,
        uf.reshape(rows, _CHUNK),
        vf.reshape(rows, _CHUNK),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(-1)[:n]


class NoiseTexture:
    """A periodic fractal-noise tile and its mip pyramid.

    Args:
      rng: numpy Generator (the tile is a deterministic function of its state).
      size: tile side in texels, a power of two.
      beta: spectral slope; 1 gives pink noise (every scale up to the tile size present).
      min_wavelength: shortest wavelength kept, texels (>= 2 avoids pixel-level aliasing).

    Attributes:
      levels: list of ``(size / 2^l, size / 2^l)`` float32 tiles; level 0 has zero mean, unit std.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        size: int = 256,
        beta: float = 1.0,
        min_wavelength: float = 2.0,
    ):
        if size < 2 or size & (size - 1):
            raise ValueError(f"size must be a power of two >= 2, got {size}")
        white = rng.standard_normal((size, size))
        k = np.fft.fftfreq(size)
        kk = np.sqrt(k[:, None] ** 2 + k[None, :] ** 2)
        filt = np.where(kk > 0, np.maximum(kk, 1.0 / size) ** (-beta), 0.0)
        filt *= kk <= 1.0 / min_wavelength
        tile = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
        tile = (tile - tile.mean()) / (tile.std() + 1e-12)
        levels = [tile.astype(np.float32)]
        while levels[-1].shape[0] > 1:
            t = levels[-1]
            levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
        self.levels = levels
        self.size = size
        # All levels side by side in one atlas, each with a 1-texel periodic border, so that a
        # trilinear lookup is two bilinear remaps whatever the mix of levels.
        sizes = [lv.shape[0] for lv in levels]
        offsets = np.concatenate([[0], np.cumsum([n + 2 for n in sizes])[:-1]])
        atlas = np.zeros((size + 2, int(sum(n + 2 for n in sizes))), np.float32)
        for lv, off in zip(levels, offsets, strict=True):
            n = lv.shape[0]
            atlas[: n + 2, off : off + n + 2] = np.pad(lv, 1, mode="wrap")
        self._atlas = atlas
        self._sizes = np.array(sizes, np.float32)
        self._offsets = np.array(offsets, np.float32)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray | float) -> np.ndarray:
        """Trilinear lookup.

        Args:
          u, v: ``(...)`` texel coordinates at level 0 (any range: the tile repeats).
          footprint: ``(...)`` or scalar: size of one image pixel on the surface, in texels.

        Returns:
          ``(...)`` float32 noise values (unit std where the footprint is below one texel,
          fading towards 0 for larger footprints).
        """
        u = np.asarray(u, dtype=np.float32)
        v = np.asarray(v, dtype=np.float32)
        shape = np.broadcast_shapes(u.shape, v.shape, np.shape(footprint))
        u = np.broadcast_to(u, shape).reshape(-1)
        v = np.broadcast_to(v, shape).reshape(-1)
        fp = np.broadcast_to(np.asarray(footprint, dtype=np.float32), shape).reshape(-1)
        top = len(self.levels) - 1
        lam = np.minimum(np.log2(np.maximum(fp, np.float32(1.0))), np.float32(top - 1e-4))
        level_f = np.floor(lam)
        frac = lam - level_f
        level = level_f.astype(np.intp)
        out = (1.0 - frac) * self._lookup(u, v, level)
        out += frac * self._lookup(u, v, level + 1)
        return out.reshape(shape)

    def _lookup(self, u: np.ndarray, v: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Bilinear samples of per-pixel pyramid levels (flat arrays) from the atlas."""
        n = self._sizes[level]
        inv = np.float32(1.0) / n
        scale = n * np.float32(1.0 / self.size)
        ul = (u + 0.5) * scale - 0.5
        vl = (v + 0.5) * scale - 0.5
        ul -= np.floor(ul * inv) * n  # np.mod is several times slower on float32
        vl -= np.floor(vl * inv) * n
        ul += 1.0 + self._offsets[level]
        vl += 1.0
        return _remap(self._atlas, ul, vl)
