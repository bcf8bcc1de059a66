"""Posed image sequences: the sample-building logic shared by the KITTI odometry, KITTI raw and
KITTI-360 readers.

A reader holds one camera's world poses ``T_world_cam`` per frame number and lists the frames it
has images for. :class:`PosedSequence` turns that into a map-style dataset of *target* frames:

* a target ``t`` is kept when every temporal source ``t + o`` (``o`` in ``frame_offsets``) has an
  image and a pose, and, with ``filter_static`` (FSNet ``is_filter_static``), when the camera moves
  at least ``static_threshold`` metres to every source;
* ``T_src_tgt[s] = inv(T_world_cam[src]) @ T_world_cam[tgt]`` maps target camera points into source
  ``s`` (what ``warp.reproject`` takes); ``T_tgt_src[s]`` is its inverse. Sources are named by
  :func:`frame_name`; a stereo partner (same time, rigid rig) is source ``"stereo"``;
* a sample is ``{"frame", "time", <reader fields>, "T_world_cam", "T_src_tgt", "T_tgt_src",
  "image", <reader extras>}`` with images ``{"cur", <source names>}`` when ``load_images``.

Poses are float64 NumPy on the host (positions reach kilometres).
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Iterable, Sequence

import numpy as np

from jaxvision3d import io
from jaxvision3d.errors import FileFormatError

__all__ = [
    "PosedSequence",
    "check_frame_offsets",
    "frame_name",
    "homogeneous",
    "inverse",
    "read_image",
    "rigid_inverse",
    "static_frames",
]


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[R | t]`` as ``(..., 4, 4)`` float64 from rotations ``(..., 3, 3)`` and translations."""
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """General inverse of ``(..., 4, 4)`` transforms (``np.linalg.inv``).

    Not the rigid ``R^T`` form: KITTI odometry's 7-digit rotations are orthonormal only to ~1e-7,
    and that reader returns exactly what the file's matrices imply.
    """
    return np.linalg.inv(T)


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``[R^T | -R^T t]``."""
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return homogeneous(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def frame_name(offset: int) -> str:
    """Key of a temporal source: -1 -> ``"prev"``, +1 -> ``"next"``, else ``"+k"`` / ``"-k"``."""
    if offset == 0:
        raise ValueError("offset 0 is the target frame itself")
    return {-1: "prev", 1: "next"}.get(offset, f"{offset:+d}")


def check_frame_offsets(frame_offsets: Sequence[int]) -> tuple[int, ...]:
    """``frame_offsets`` as a tuple of ints.

    Raises:
      ValueError: a zero or repeated offset.
    """
    offsets = tuple(int(o) for o in frame_offsets)
    if any(o == 0 for o in offsets) or len(set(offsets)) != len(offsets):
        raise ValueError(f"frame_offsets must be distinct and non-zero, got {frame_offsets}")
    return offsets


def _moved_less(T_a: np.ndarray, T_b: np.ndarray, threshold: float) -> np.ndarray:
    """``(M,)`` bool: the camera centres of ``T_a`` and ``T_b`` ``(M, 4, 4)`` are closer than
    ``threshold``."""
    return np.linalg.norm(T_b[:, :3, 3] - T_a[:, :3, 3], axis=-1) < threshold


def static_frames(
    T_world_cam: np.ndarray, offsets: Sequence[int], *, static_threshold: float = 0.03
) -> np.ndarray:
    """Marks frames whose camera moves less than ``static_threshold`` metres to any neighbour.

    Args:
      T_world_cam: ``(N, 4, 4)`` poses of one camera.
      offsets: temporal source offsets (non-zero ints). Neighbours outside ``[0, N)`` are ignored.
      static_threshold: metres (FSNet: 0.03).

    Returns:
      ``(N,)`` bool, True for frames to drop.
    """
    n = len(T_world_cam)
    static = np.zeros(n, dtype=bool)
    for offset in offsets:
        idx = np.arange(n)
        src = idx + offset
        ok = (src >= 0) & (src < n)
        static[idx[ok]] |= _moved_less(T_world_cam[idx[ok]], T_world_cam[src[ok]], static_threshold)
    return static


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Reads a PNG/JPEG: ``(H, W, 3)`` uint8 RGB, or ``(H, W, 1)`` uint8 for grey images.

    `jaxvision3d.io.read_image` with ``channels=None``.
    """
    return io.read_image(path, channels=None)


class PosedSequence:
    """Base of the map-style datasets of target frames with temporal (and stereo) sources.

    A reader sets, in its ``__init__``: ``frame_offsets`` (from :func:`check_frame_offsets`),
    ``load_images``, ``times`` (``(N,)`` seconds indexed by frame number, or None),
    ``image_paths`` (indexable by frame number), ``T_world_cam`` and, with ``stereo``,
    ``partner_paths`` and ``T_partner_cam`` (``T_src_tgt`` of the stereo partner); then it calls
    :meth:`_index_frames` with the frame numbers it has images and poses for.

    Hooks (override where the reader differs):

    * :attr:`sample_fields`: attributes copied into every sample after ``time`` (arrays copied);
    * :meth:`_invert`: the 4x4 inverse behind ``relative_pose``/``T_tgt_src`` (rigid by default);
    * :meth:`pose`: ``T_world_cam`` of a frame number (default ``T_world_cam[frame]``);
    * :meth:`load_image` / :meth:`load_stereo_image`: one frame's image / its stereo partner's;
    * :meth:`stereo_pose`: ``T_src_tgt`` of the stereo partner;
    * :attr:`check_image_shapes`: require all images of a sample to have one shape;
    * :meth:`_add_extras`: fields added after ``image`` (masks, depth maps).

    Attributes:
      frames: ``(M,)`` int64 kept target frame numbers; ``seq[i]`` is frame ``frames[i]``.
    """

    frame_offsets: tuple[int, ...] = ()
    frames: np.ndarray
    times: np.ndarray | None = None
    load_images: bool = True
    stereo: bool = False
    sample_fields: tuple[str, ...] = ()
    check_image_shapes: bool = True

    _invert = staticmethod(rigid_inverse)

    # ------------------------------------------------------------------------------ index
    def _index_frames(
        self, available: Iterable[int], *, filter_static: bool, static_threshold: float
    ) -> None:
        """Sets :attr:`frames`: the ``available`` frames whose sources are all available and,
        with ``filter_static``, that move at least ``static_threshold`` metres to each source."""
        frames = np.array(sorted(available), dtype=np.int64)
        keep = np.ones(len(frames), dtype=bool)
        for o in self.frame_offsets:
            keep &= np.isin(frames + o, frames)
        frames = frames[keep]
        if filter_static and self.frame_offsets and len(frames):
            here = self._poses(frames)
            static = np.zeros(len(frames), dtype=bool)
            for o in self.frame_offsets:
                static |= _moved_less(here, self._poses(frames + o), static_threshold)
            frames = frames[~static]
        self.frames = frames

    def _check_partner_count(self, partner: str, camera: str, folder: pathlib.Path) -> None:
        """Raises FileFormatError unless ``partner_paths`` and ``image_paths`` have one length."""
        n = len(self.image_paths)
        if len(self.partner_paths) != n:
            raise FileFormatError(
                f"{partner} has {len(self.partner_paths)} frames but {camera} has {n}",
                path=str(folder),
            )

    def _poses(self, frames: np.ndarray) -> np.ndarray:
        return np.stack([self.pose(int(f)) for f in frames])

    def __len__(self) -> int:
        return len(self.frames)

    # ------------------------------------------------------------------------------ hooks
    def pose(self, frame: int) -> np.ndarray:
        """``T_world_cam`` (4, 4) of a frame number."""
        return self.T_world_cam[frame]

    def relative_pose(self, tgt: int, src: int) -> np.ndarray:
        """``T_src_tgt`` (4, 4) between two frame numbers: maps camera points of ``tgt`` into
        ``src``."""
        return self._invert(self.pose(src)) @ self.pose(tgt)

    def load_image(self, frame: int) -> np.ndarray:
        """The image of a frame number."""
        return read_image(self.image_paths[frame])

    def load_stereo_image(self, frame: int) -> np.ndarray:
        """The stereo partner's image of a frame number."""
        return read_image(self.partner_paths[frame])

    def stereo_pose(self) -> np.ndarray:
        """``T_src_tgt`` (4, 4) of the stereo partner (same time, rigid rig), a fresh array."""
        return self.T_partner_cam.copy()

    def _add_extras(self, sample: dict, frame: int) -> None:
        """Adds reader-specific fields to a finished sample (in place)."""

    # ------------------------------------------------------------------------------ samples
    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} frames")
        t = int(self.frames[i])
        sample: dict = {"frame": t, "time": None if self.times is None else float(self.times[t])}
        for name in self.sample_fields:
            value = getattr(self, name)
            sample[name] = value.copy() if isinstance(value, np.ndarray) else value
        sample["T_world_cam"] = self.pose(t).copy()
        sample["T_src_tgt"] = {}
        sample["T_tgt_src"] = {}
        images: dict[str, np.ndarray] = {}
        if self.load_images:
            images["cur"] = self.load_image(t)
        for o in self.frame_offsets:
            self._add_source(sample, frame_name(o), self.relative_pose(t, t + o))
            if self.load_images:
                images[frame_name(o)] = self.load_image(t + o)
        if self.stereo:
            self._add_source(sample, "stereo", self.stereo_pose())
            if self.load_images:
                images["stereo"] = self.load_stereo_image(t)
        if self.load_images and self.check_image_shapes:
            shapes = {k: v.shape for k, v in images.items()}
            if len(set(shapes.values())) != 1:
                raise FileFormatError(
                    f"images of frame {t} differ in size: {shapes}", path=str(self.image_paths[t])
                )
        sample["image"] = images
        self._add_extras(sample, t)
        return sample

    def _add_source(self, sample: dict, name: str, T_src_tgt: np.ndarray) -> None:
        sample["T_src_tgt"][name] = T_src_tgt
        sample["T_tgt_src"][name] = self._invert(T_src_tgt)
