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
    """Bilinear lookup of flat in-range coordinates (replicated border).

    ``cv2.remap`` wants 2D maps: the whole rows of ``_CHUNK`` points go in one call, written
    straight into the output, and the remainder in a second one-row call (no padded copies).
    """
    n = u.size
    out = np.empty(n, np.float32)
    uf = u.astype(np.float32, copy=False)
    vf = v.astype(np.float32, copy=False)
    full = n - n % _CHUNK
    for lo, hi, rows in ((0, full, full // _CHUNK), (full, n, 1)):
        if hi > lo:
            cv2.remap(
                image,
                uf[lo:hi].reshape(rows, -1),
                vf[lo:hi].reshape(rows, -1),
                cv2.INTER_LINEAR,
                dst=out[lo:hi].reshape(rows, -1),
                borderMode=cv2.BORDER_REPLICATE,
            )
    return out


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
        self._scales = self._sizes / np.float32(size)  # 2^-level, exact

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray | float) -> np.ndarray:
        """Trilinear lookup.

        Args:
          u, v: ``(...)`` texel coordinates at level 0 (any range: the tile repeats).
          footprint: ``(...)`` or scalar: size of one image pixel on the surface, in texels.

        Returns:
          ``(...)`` float32 noise values (unit std where the footprint is below one texel,
          fading towards 0 for larger footprints).
        """
        f32 = np.float32
        u = np.asarray(u, dtype=f32)
        v = np.asarray(v, dtype=f32)
        shape = np.broadcast_shapes(u.shape, v.shape, np.shape(footprint))
        u = np.broadcast_to(u, shape).reshape(-1)
        v = np.broadcast_to(v, shape).reshape(-1)
        fp = np.broadcast_to(np.asarray(footprint, dtype=np.float32), shape).reshape(-1)
        top = len(self.levels) - 1
        lam = np.minimum(np.log2(np.maximum(fp, f32(1.0))), f32(top - 1e-4))
        level_f = np.floor(lam)
        frac = lam - level_f
        level = level_f.astype(np.intp)
        # Level-0 coordinates of texel centres, wrapped into [0.5, size + 0.5] once instead of
        # at every level (exact but for a rounding of tiny negative coordinates to size + 0.5,
        # which the border covers too).
        uh, vh = self._wrap(u), self._wrap(v)
        scale = self._scales[level]  # 2^-level
        offset = self._offsets[level]  # the level's column in the atlas
        out = self._lookup(uh, vh, scale, offset)
        out *= 1.0 - frac
        # The next level (half the size, right of this one) has weight frac: skip the pixels
        # with frac = 0 (footprints under one texel), whose term is exactly 0, where they are
        # most.
        blend = np.flatnonzero(frac > 0) if fp.size else np.zeros(0, np.intp)
        subset = 2 * blend.size < fp.size
        if subset:
            uh, vh, scale, offset, frac = (x[blend] for x in (uh, vh, scale, offset, frac))
        if blend.size:
            next_offset = scale * f32(self.size)  # the level's size
            next_offset += offset
            next_offset += f32(2.0)
            nxt = self._lookup(uh, vh, scale * f32(0.5), next_offset)
            nxt *= frac
            if subset:
                out[blend] += nxt
            else:
                out += nxt
        return out.reshape(shape)

    def _wrap(self, x: np.ndarray) -> np.ndarray:
        """``x mod size + 0.5`` (``np.mod`` is several times slower on float32)."""
        f32 = np.float32
        k = x * f32(1.0 / self.size)
        np.floor(k, out=k)
        k *= f32(self.size)
        out = x - k
        out += f32(0.5)
        return out

    def _lookup(
        self, uh: np.ndarray, vh: np.ndarray, scale: np.ndarray, offset: np.ndarray
    ) -> np.ndarray:
        """Bilinear samples from the atlas (flat arrays) at per-pixel levels.

        ``uh, vh`` are wrapped level-0 coordinates of texel centres (:meth:`_wrap`); the level
        has ``size * scale`` texels and its bordered cell starts at atlas column ``offset``.
        Its texel coordinate ``uh * scale - 0.5`` lies in ``[-0.5, n]``, within the 1-texel
        periodic border, so no further wrap is needed.
        """
        f32 = np.float32
        ul = uh * scale
        ul += offset + f32(0.5)  # - 0.5 + the border texel + the cell's column
        vl = vh * scale
        vl += f32(0.5)
        return _remap(self._atlas, ul, vl)
