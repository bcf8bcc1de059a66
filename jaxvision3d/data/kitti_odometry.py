"""KITTI odometry reader: images, rectified calibration, ground-truth and neighbouring-frame poses.

Layout (as distributed by KITTI; ``root`` is the folder holding ``sequences/`` and ``poses/``)::

    root/sequences/NN/image_2/000000.png ...   left colour camera (cam2); image_3: right (cam3)
    root/sequences/NN/calib.txt                "P0: 12 numbers" ... "P3: ...", optional "Tr: ..."
    root/sequences/NN/times.txt                one timestamp (seconds) per frame
    root/poses/NN.txt                          one row of 12 numbers per frame (sequences 00-10)

Frames and poses
----------------
Row ``i`` of ``poses/NN.txt`` is ``T_world_cam0(i)`` (cam0 = left grey camera; world = cam0 at
frame 0), a 3x4 row-major matrix in metres. All cameras are rectified to cam0,
``P_k = K [I | t_k]``, so the colour cameras' poses follow from
``T_camk_cam0 = [I | K^-1 P_k[:, 3]]`` (:func:`jaxvision3d.geometry.poses.rig_extrinsic_from_P`).
A sample for target frame ``t`` holds, for every source frame ``s`` (``t - 1`` is ``"prev"``,
``t + 1`` is ``"next"``, other offsets ``"+k"``/``"-k"``, the other stereo camera ``"stereo"``):

* ``T_src_tgt[s]``: maps points from the target camera frame into source ``s``'s camera frame; this
  is the pose ``warp.reproject`` / ``warp.warp_image`` take to warp image ``s`` into the target;
* ``T_tgt_src[s]``: its inverse, the source camera's pose in the target frame (driving forward,
  ``T_tgt_src["next"]`` has translation z > 0).

All arrays are NumPy (float64 geometry, uint8 images); pose arithmetic runs in float64 on the host
because KITTI translations reach hundreds of metres.

Static frames
-------------
As FSNet (``is_filter_static=True``), a target frame is dropped when the camera moves less than
``static_threshold`` (0.03 m) to any of its temporal neighbours: the photometric loss of a standing
car teaches nothing about depth.

Errors
------
Malformed files raise :class:`~jaxvision3d.errors.CalibrationError` (calib.txt),
:class:`~jaxvision3d.errors.LabelError` (poses, the ground truth) or
:class:`~jaxvision3d.errors.FileFormatError` (times, images, layout), naming the file and the
1-based line.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

import numpy as np

from jaxvision3d.data.sequence import (
    PosedSequence,
    check_frame_offsets,
    frame_name,
    inverse,
    read_image,
    static_frames,
)
from jaxvision3d.errors import CalibrationError, FileFormatError, LabelError
from jaxvision3d.geometry.host import is_rotation, rotation_error

__all__ = [
    "KittiOdometrySequence",
    "frame_name",
    "read_calib",
    "read_image",
    "read_poses",
    "read_times",
    "relative_pose",
    "rig_extrinsic_from_P",
    "static_frames",
]

CAMERAS = ("image_0", "image_1", "image_2", "image_3")
_STEREO_PARTNER = {
    "image_0": "image_1",
    "image_1": "image_0",
    "image_2": "image_3",
    "image_3": "image_2",
}
# A rotation block is accepted when |R^T R - I| and |det R - 1| stay below this (KITTI: 7 digits).
_ORTHONORMAL_TOL = 1e-3


def _read_lines(path: pathlib.Path, error: type[FileFormatError]) -> list[str]:
    try:
        text = path.read_text()
    except OSError as e:
        raise error(f"cannot read file ({e.strerror or e})", path=str(path)) from e
    except UnicodeDecodeError as e:
        raise error(f"not a text file ({e})", path=str(path)) from e
    return text.rstrip().splitlines() if text.strip() else []


def _parse_floats(
    fields: Sequence[str], path: pathlib.Path, line: int, error: type[FileFormatError], what: str
) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError as e:
        raise error(f"{what}: non-numeric value ({e})", path=str(path), line=line) from e
    if not np.all(np.isfinite(values)):
        raise error(f"{what}: non-finite value", path=str(path), line=line)
    return values


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads an odometry ``calib.txt``.

    Args:
      path: the file; lines ``KEY: 12 numbers`` (row-major 3x4).

    Returns:
      ``{"P0": (3, 4), ..., "P3": (3, 4)}`` float64 projection matrices in pixels (cam0 frame to
      pixels of camera k), plus ``"Tr"`` (3, 4) velodyne -> cam0 (metres) when present. Every key of
      the file is returned.

    Raises:
      CalibrationError: unreadable file, a line without ``KEY:``, a wrong number of values, a
        non-numeric or non-finite value, a duplicate key, a projection matrix with a non-positive
        focal length or ``P[2, 2] != 1``, or a missing P0..P3.
    """
    path = pathlib.Path(path)
    calib: dict[str, np.ndarray] = {}
    for line_no, raw in enumerate(_read_lines(path, CalibrationError), start=1):
        if not raw.strip():
            continue
        key, sep, rest = raw.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise CalibrationError(
                f"expected 'KEY: values', got {raw[:40]!r}", path=str(path), line=line_no
            )
        if key in calib:
            raise CalibrationError(f"duplicate key {key!r}", path=str(path), line=line_no)
        values = _parse_floats(rest.split(), path, line_no, CalibrationError, key)
        if values.size != 12:
            raise CalibrationError(
                f"{key}: expected 12 values (3x4 matrix), got {values.size}",
                path=str(path),
                line=line_no,
            )
        M = values.reshape(3, 4)
        if key.startswith("P"):
            if not (M[0, 0] > 0 and M[1, 1] > 0):
                raise CalibrationError(
                    f"{key}: focal lengths must be positive, got fx={M[0, 0]}, fy={M[1, 1]}",
                    path=str(path),
                    line=line_no,
                )
            if M[2, 2] != 1.0 or M[2, 0] != 0.0 or M[2, 1] != 0.0:
                raise CalibrationError(
                    f"{key}: third row must be [0, 0, 1, t], got {M[2].tolist()}",
                    path=str(path),
                    line=line_no,
                )
        calib[key] = M
    missing = [k for k in ("P0", "P1", "P2", "P3") if k not in calib]
    if missing:
        raise CalibrationError(f"missing projection matrices {missing}", path=str(path))
    return calib


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Reads ``poses/NN.txt``.

    Args:
      path: the file; one line of 12 numbers per frame.

    Returns:
      ``(N, 4, 4)`` float64 ``T_world_cam0`` per frame (metres).

    Raises:
      LabelError: unreadable or empty file, a blank line, a wrong number of values, a non-numeric or
        non-finite value, or a rotation block that is not a rotation (names the line).
    """
    path = pathlib.Path(path)
    rows = []
    lines = _read_lines(path, LabelError)
    if not lines:
        raise LabelError("empty poses file", path=str(path))
    for line_no, raw in enumerate(lines, start=1):
        values = _parse_floats(raw.split(), path, line_no, LabelError, "pose")
        if values.size != 12:
            raise LabelError(
                f"pose: expected 12 values (3x4 matrix), got {values.size}",
                path=str(path),
                line=line_no,
            )
        T = np.eye(4)
        T[:3] = values.reshape(3, 4)
        _check_pose_rotation(T[:3, :3], path, line_no)
        rows.append(T)
    return np.stack(rows)


def _check_pose_rotation(R: np.ndarray, path: pathlib.Path, line_no: int) -> None:
    """Raises `LabelError` (naming the line) unless ``R`` is a rotation; NaN is not one."""
    if not is_rotation(R, _ORTHONORMAL_TOL):
        ortho, det = rotation_error(R)
        raise LabelError(
            f"pose: rotation block is not a rotation (|R^T R - I| = {ortho:.2e}, det = {det:.4f})",
            path=str(path),
            line=line_no,
        )


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Reads ``times.txt``: ``(N,)`` float64 timestamps in seconds, non-decreasing.

    Raises:
      FileFormatError: unreadable file, a line that is not exactly one finite number, or time going
        backwards (names the line).
    """
    path = pathlib.Path(path)
    times = []
    for line_no, raw in enumerate(_read_lines(path, FileFormatError), start=1):
        values = _parse_floats(raw.split(), path, line_no, FileFormatError, "time")
        if values.size != 1:
            raise FileFormatError(
                f"time: expected 1 value, got {values.size}", path=str(path), line=line_no
            )
        if times and values[0] < times[-1]:
            raise FileFormatError(
                f"time goes backwards ({values[0]} after {times[-1]})", path=str(path), line=line_no
            )
        times.append(values[0])
    return np.array(times, dtype=np.float64)


def rig_extrinsic_from_P(P: np.ndarray) -> np.ndarray:
    """``T_cam_cam0`` (4, 4) float64 of a rectified camera, ``P = K [I | t]``: ``t = K^-1 P[:, 3]``.

    NumPy twin of :func:`jaxvision3d.geometry.poses.rig_extrinsic_from_P` (host-side float64).
    """
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(P[:3, :3], P[:3, 3])
    return T


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_a_b = inv(T_world_a) @ T_world_b`` (float64; maps points from frame ``b`` into ``a``)."""
    return inverse(T_world_a) @ T_world_b


class KittiOdometrySequence(PosedSequence):
    """One KITTI odometry sequence as a map-style dataset of target frames with their sources.

    Args:
      root: folder holding ``sequences/`` and ``poses/``.
      sequence: sequence id, e.g. ``2`` or ``"02"``.
      camera: ``"image_2"`` (default, left colour), ``"image_3"``, ``"image_0"`` or ``"image_1"``.
      frame_offsets: temporal source offsets relative to the target (FSNet: ``(-1, 1)``). Targets
        whose sources fall outside the sequence are skipped.
      stereo: also return the other camera of the stereo pair as source ``"stereo"``.
      filter_static: drop targets that move less than ``static_threshold`` to a temporal source.
      static_threshold: metres.
      load_images: False returns geometry only (fast index building, tests).

    Samples (``seq[i]``, ``i`` indexes the kept targets; ``seq.frames[i]`` is the frame number) are
    dicts of NumPy arrays with string keys: ``frame`` (int), ``time`` (s), ``image``
    {``"cur"``, source names}: ``(H, W, 3)`` uint8 RGB, ``P`` (3, 4) and ``K`` (3, 3) of
    ``camera`` (pixels), ``T_world_cam`` (4, 4), ``T_src_tgt`` / ``T_tgt_src``
    {source name: (4, 4)} in ``camera``'s frame (see the module docstring).

    Raises:
      FileFormatError (or its subclasses): missing folders, malformed files, or frame counts that
        disagree between images, poses and times.
    """

    sample_fields = ("P", "K")
    _invert = staticmethod(inverse)

    def __init__(
        self,
        root: str | os.PathLike,
        sequence: int | str,
        *,
        camera: str = "image_2",
        frame_offsets: Sequence[int] = (-1, 1),
        stereo: bool = False,
        filter_static: bool = True,
        static_threshold: float = 0.03,
        load_images: bool = True,
    ):
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
        self.frame_offsets = check_frame_offsets(frame_offsets)
        self.root = pathlib.Path(root)
        self.sequence = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        self.camera = camera
        self.stereo = stereo
        self.load_images = load_images
        seq_dir = self.root / "sequences" / self.sequence
        self.sequence_dir = seq_dir

        self.calib = read_calib(seq_dir / "calib.txt")
        cam_index = int(camera[-1])
        self.P = self.calib[f"P{cam_index}"]
        self.K = self.P[:, :3].copy()
        self.T_cam_cam0 = rig_extrinsic_from_P(self.P)
        partner = _STEREO_PARTNER[camera]
        self.T_partner_cam0 = rig_extrinsic_from_P(self.calib[f"P{int(partner[-1])}"])
        # T_partner_cam = T_partner_cam0 @ T_cam0_cam (same time, rigid rig).
        self.T_partner_cam = self.T_partner_cam0 @ inverse(self.T_cam_cam0)

        self.image_paths = self._list_images(seq_dir / camera)
        self.partner_paths = self._list_images(seq_dir / partner) if stereo else None
        n = len(self.image_paths)
        if stereo:
            self._check_partner_count(partner, camera, seq_dir / partner)

        times_path = seq_dir / "times.txt"
        self.times = read_times(times_path) if times_path.is_file() else None
        if self.times is not None and len(self.times) != n:
            raise FileFormatError(
                f"{len(self.times)} timestamps but {n} images in {camera}", path=str(times_path)
            )

        poses_path = self.root / "poses" / f"{self.sequence}.txt"
        if not poses_path.is_file():
            raise LabelError("ground-truth poses not found", path=str(poses_path))
        T_world_cam0 = read_poses(poses_path)
        if len(T_world_cam0) != n:
            raise LabelError(
                f"{len(T_world_cam0)} poses but {n} images in {camera}", path=str(poses_path)
            )
        self.T_world_cam0 = T_world_cam0
        # T_world_cam = T_world_cam0 @ T_cam0_cam.
        self.T_world_cam = T_world_cam0 @ inverse(self.T_cam_cam0)
        self._index_frames(range(n), filter_static=filter_static, static_threshold=static_threshold)

    @staticmethod
    def _list_images(folder: pathlib.Path) -> list[pathlib.Path]:
        if not folder.is_dir():
            raise FileFormatError("image folder not found", path=str(folder))
        paths = sorted(folder.glob("*.png"))
        if not paths:
            raise FileFormatError("no .png images", path=str(folder))
        for i, p in enumerate(paths):
            if p.stem != f"{i:06d}":
                raise FileFormatError(
                    f"expected frame {i:06d}.png (frames must be consecutive)", path=str(p)
                )
        return paths
