"""KITTI-360 readers: fisheye (Mei) and perspective calibration, poses, images, depth and masks.

Layout (``root`` is the KITTI-360 folder; ``<drive>`` e.g. ``2013_05_28_drive_0000_sync``)::

    root/calibration/image_02.yaml, image_03.yaml   fisheyes, Mei model (OpenCV YAML)
    root/calibration/perspective.txt                S_0x K_0x D_0x R_0x T_0x S_rect_0x R_rect_0x
                                                    P_rect_0x (the KITTI raw cam_to_cam layout)
    root/calibration/calib_cam_to_pose.txt          "image_0x: 12 numbers" camera -> GPS/IMU
    root/calibration/calib_cam_to_velo.txt          12 numbers: perspective camera 0 -> Velodyne
    root/data_2d_raw/<drive>/image_00/data_rect/0000000000.png   rectified perspective (and 01)
    root/data_2d_raw/<drive>/image_02/data_rgb/0000000000.png    fisheye (and image_03)
    root/data_2d_raw/<drive>/image_0x/timestamps.txt
    root/data_poses/<drive>/poses.txt               "frame r11 r12 r13 t1 ... r33 t3": T_world_pose
    root/data_poses/<drive>/cam0_to_world.txt       "frame + 16 numbers": T_world_rect0 (4x4)

Frames and poses
----------------
``poses.txt`` holds ``T_world_pose`` (GPS/IMU "pose" frame to the world, metres) for a subset of
the frames (KITTI-360 poses are sparse where the car stands still); ``frame`` is the image number.
``calib_cam_to_pose.txt`` holds ``T_pose_cam`` per camera. As in the official ``kitti360scripts``
(``Camera.cam2world``) the camera-to-world pose is::

    T_world_cam = T_world_pose @ T_pose_cam @ inv(R_rect)

with ``R_rect = R_rect_0k`` (4x4) for the rectified perspective cameras and the identity for the
fisheyes; perspective pixels are then ``K = P_rect_0k[:, :3]`` times these camera coordinates (the
``P_rect`` translation is not used: each camera's own ``T_pose_cam`` places it). Relative poses
follow the project convention: ``T_src_tgt = inv(T_world_src) @ T_world_tgt`` maps target camera
points into the source camera (what ``warp.reproject`` takes).

Fisheye images, depth and masks
-------------------------------
The fisheyes use the Mei unified model (:class:`~jaxvision3d.geometry.cameras.MeiUnified`, read
with :func:`~jaxvision3d.geometry.cameras.read_kitti360_yaml`), 1400x1400 px. LiDAR depth maps for
them (FSNet, Depth Any Camera) are 16-bit PNGs of ``depth * 256`` (0 = no measurement) holding the
**radial distance** from the optical centre (``depth_type="radial"``), not z; perspective depth maps
hold z. The ego-vehicle mask (FSNet ``meta_data/kitti360_trainsub/fisheye_mask.png``) is an 8-bit
image, non-zero where the pixel sees the scene (not the car body / outside the lens circle).

Errors
------
Malformed calibration raises :class:`~jaxvision3d.errors.CalibrationError`; malformed pose files
:class:`~jaxvision3d.errors.LabelError`; images, depth maps, masks and layouts
:class:`~jaxvision3d.errors.FileFormatError`; each names the file and, for text files, the 1-based
line.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

import numpy as np

from jaxvision3d import io
from jaxvision3d.data import kitti_raw
from jaxvision3d.data.kitti_raw import RawCameraCalib, read_timestamps
from jaxvision3d.data.sequence import PosedSequence, check_frame_offsets, read_image
from jaxvision3d.errors import CalibrationError, FileFormatError, LabelError
from jaxvision3d.geometry.cameras import MeiUnified, Pinhole, read_kitti360_yaml
from jaxvision3d.geometry.host import is_rotation, rotation_error

__all__ = [
    "FISHEYE_CAMERAS",
    "PERSPECTIVE_CAMERAS",
    "Kitti360Drive",
    "read_perspective_calib",
    "read_cam_to_pose",
    "read_cam_to_velo",
    "read_fisheye_calib",
    "write_fisheye_yaml",
    "read_poses",
    "read_cam0_to_world",
    "parse_poses_text",
    "read_depth_png",
    "write_depth_png",
    "read_mask",
    "read_image",
    "read_timestamps",
]

PathLike = str | os.PathLike

FISHEYE_CAMERAS = ("image_02", "image_03")
PERSPECTIVE_CAMERAS = ("image_00", "image_01")
_ROTATION_TOL = 1e-3


def _text(path: PathLike, error) -> str:
    return kitti_raw._read_text(path, error)


def _numbers(tokens: Sequence[str], what: str, path, line: int, error) -> list[float]:
    values = []
    for token in tokens:
        value = kitti_raw._number(token)
        if value is None:
            raise error(f"{what}: value {token!r} is not a finite number", path=path, line=line)
        values.append(value)
    return values


def _rigid(values: Sequence[float], what: str, path, line, error) -> np.ndarray:
    T = np.eye(4)
    T[:3] = np.asarray(values, dtype=np.float64).reshape(3, 4)
    R = T[:3, :3]
    if not is_rotation(R, _ROTATION_TOL):  # NaN is not a rotation
        err, det = rotation_error(R)
        raise error(
            f"{what}: rotation block is not a rotation (|R^T R - I| = {err:.2e}, det = {det:.4f})",
            path=path,
            line=line,
        )
    return T


# =================================================================================================
# Calibration
# =================================================================================================
def read_perspective_calib(path: PathLike) -> dict[int, RawCameraCalib]:
    """Reads ``calibration/perspective.txt`` (the KITTI raw ``calib_cam_to_cam.txt`` layout).

    Returns:
      ``{0: RawCameraCalib, 1: ...}``: ``P_rect`` (3, 4), ``R_rect`` (3, 3), ``S_rect``
      ``(width, height)`` and the unrectified ``K``, ``D``, ``R``, ``T`` where present.

    Raises:
      CalibrationError: see :func:`jaxvision3d.data.kitti_raw.read_cam_to_cam`.
    """
    return kitti_raw.read_cam_to_cam(path, required=(0,))


def read_cam_to_pose(path: PathLike) -> dict[str, np.ndarray]:
    """Reads ``calibration/calib_cam_to_pose.txt``.

    Returns:
      ``{"image_00": T_pose_cam (4, 4), ...}`` float64: camera -> GPS/IMU pose frame, metres.

    Raises:
      CalibrationError: a line that is not ``image_0x: 12 numbers``, a repeated camera or a
        rotation block that is not a rotation (names the line).
    """
    out: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(_text(path, CalibrationError).split("\n"), start=1):
        line = raw.strip(" \t\r")
        if not line:
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not kitti_raw._KEY.fullmatch(key):
            raise CalibrationError(
                f"expected 'image_0x: 12 numbers', got {line[:40]!r}", path=str(path), line=lineno
            )
        if key in out:
            raise CalibrationError(f"{key} appears twice", path=str(path), line=lineno)
        values = _numbers(
            kitti_raw._SEP.split(rest.strip()), key, str(path), lineno, CalibrationError
        )
        if len(values) != 12:
            raise CalibrationError(
                f"{key}: expected 12 values (3x4), got {len(values)}", path=str(path), line=lineno
            )
        out[key] = _rigid(values, key, str(path), lineno, CalibrationError)
    if not out:
        raise CalibrationError("no cameras", path=str(path))
    return out


def read_cam_to_velo(path: PathLike) -> np.ndarray:
    """Reads ``calibration/calib_cam_to_velo.txt``: one line of 12 numbers (optionally ``key:``).

    Returns:
      (4, 4) float64 ``T_velo_cam0`` (perspective camera 0, unrectified -> Velodyne), metres.

    Raises:
      CalibrationError: not exactly one line of 12 finite numbers forming a rigid transform.
    """
    lines = [
        (i, ln.strip(" \t\r"))
        for i, ln in enumerate(_text(path, CalibrationError).split("\n"), start=1)
        if ln.strip(" \t\r")
    ]
    if len(lines) != 1:
        raise CalibrationError(
            f"expected one line of 12 numbers, got {len(lines)} lines", path=str(path)
        )
    lineno, line = lines[0]
    tokens = kitti_raw._SEP.split(line.partition(":")[2].strip() if ":" in line else line)
    values = _numbers(tokens, "T_velo_cam0", str(path), lineno, CalibrationError)
    if len(values) != 12:
        raise CalibrationError(
            f"expected 12 values (3x4), got {len(values)}", path=str(path), line=lineno
        )
    return _rigid(values, "T_velo_cam0", str(path), lineno, CalibrationError)


def read_fisheye_calib(path: PathLike) -> tuple[MeiUnified, tuple[int, int]]:
    """Reads ``calibration/image_02.yaml`` / ``image_03.yaml``: ``(camera, (height, width))``.

    A thin wrapper of :func:`jaxvision3d.geometry.cameras.read_kitti360_yaml`.
    """
    return read_kitti360_yaml(path)


def write_fisheye_yaml(
    path: PathLike, camera: MeiUnified, image_size: tuple[int, int], *, name: str = "image_02"
) -> None:
    """Writes a Mei camera in the KITTI-360 ``image_0x.yaml`` layout (OpenCV YAML 1.0).

    Args:
      path: the file to write (parent folders are created).
      camera: the fisheye (``fx, fy, cx, cy`` are written as ``gamma1, gamma2, u0, v0``).
      image_size: ``(height, width)`` in pixels.
      name: ``camera_name``.
    """
    if not isinstance(camera, MeiUnified):
        raise TypeError(f"expected a MeiUnified camera, got {type(camera).__name__}")

    def f(v) -> str:
        return f"{float(np.asarray(v)):.16e}"

    h, w = (int(v) for v in image_size)
    text = "\n".join(
        [
            "%YAML:1.0",
            "---",
            "model_type: MEI",
            f"camera_name: {name}",
            f"image_width: {w}",
            f"image_height: {h}",
            "mirror_parameters:",
            f"   xi: {f(camera.xi)}",
            "distortion_parameters:",
            f"   k1: {f(camera.k1)}",
            f"   k2: {f(camera.k2)}",
            f"   p1: {f(camera.p1)}",
            f"   p2: {f(camera.p2)}",
            "projection_parameters:",
            f"   gamma1: {f(camera.fx)}",
            f"   gamma2: {f(camera.fy)}",
            f"   u0: {f(camera.cx)}",
            f"   v0: {f(camera.cy)}",
        ]
    )
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


# =================================================================================================
# Poses
# =================================================================================================
def parse_poses_text(text: str, *, path: PathLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Parses a KITTI-360 pose file: ``frame`` followed by 12 (3x4) or 16 (4x4) numbers per line.

    Args:
      text: the contents of ``poses.txt`` or ``cam0_to_world.txt``.
      path: for error messages.

    Returns:
      ``(frames (M,) int64, T (M, 4, 4) float64)``, frames strictly increasing.

    Raises:
      LabelError: a line with another field count, a frame number that is not a non-negative
        integer, frames not increasing, a non-finite value, a 4x4 last row other than
        ``[0, 0, 0, 1]`` or a rotation block that is not a rotation (names the line). An empty
        file is an error too.
    """
    frames, poses = [], []
    for lineno, raw in enumerate(text.split("\n"), start=1):
        line = raw.strip(" \t\r")
        if not line:
            continue
        tokens = kitti_raw._SEP.split(line)
        if len(tokens) not in (13, 17):
            raise LabelError(
                f"expected a frame number and 12 or 16 values, got {len(tokens)} fields",
                path=path,
                line=lineno,
            )
        if not (tokens[0].isascii() and tokens[0].isdigit()):
            raise LabelError(
                f"frame number must be a non-negative integer, got {tokens[0]!r}",
                path=path,
                line=lineno,
            )
        frame = int(tokens[0])
        if frames and frame <= frames[-1]:
            raise LabelError(
                f"frame {frame} after frame {frames[-1]} (must increase)", path=path, line=lineno
            )
        values = _numbers(tokens[1:], f"frame {frame}", path, lineno, LabelError)
        if len(values) == 16:
            last = values[12:]
            if np.abs(np.asarray(last) - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
                raise LabelError(
                    f"frame {frame}: last row must be 0 0 0 1, got {last}", path=path, line=lineno
                )
            values = values[:12]
        poses.append(_rigid(values, f"frame {frame}", path, lineno, LabelError))
        frames.append(frame)
    if not frames:
        raise LabelError("empty pose file", path=path)
    return np.asarray(frames, dtype=np.int64), np.stack(poses)


def read_poses(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads ``data_poses/<drive>/poses.txt``: ``(frames (M,), T_world_pose (M, 4, 4))``.

    Raises:
      LabelError: see :func:`parse_poses_text`.
    """
    return parse_poses_text(_text(path, LabelError), path=str(path))


def read_cam0_to_world(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads ``data_poses/<drive>/cam0_to_world.txt``: ``(frames, T_world_rect0 (M, 4, 4))``.

    ``T_world_rect0`` maps the rectified perspective camera 0 to the world.
    """
    return parse_poses_text(_text(path, LabelError), path=str(path))


# =================================================================================================
# Depth maps and masks
# =================================================================================================
def read_depth_png(path: PathLike, scale: float = 256.0) -> np.ndarray:
    """Reads a KITTI-360 depth map: a uint16 PNG of ``value / scale`` metres.

    Returns:
      ``(H, W)`` float32 metres, 0 where there is no measurement. For the KITTI-360 fisheyes the
      value is the radial distance from the optical centre, for perspective cameras z.

    Raises:
      FileFormatError: missing or undecodable file, or not a single-channel uint16 image.
    """
    return io.read_depth_png(path, scale=scale)


def write_depth_png(path: PathLike, depth: np.ndarray, *, scale: float = 256.0) -> None:
    """Writes ``(H, W)`` metres as a uint16 PNG of ``round(depth * scale)`` (0 = invalid).

    Raises:
      FileFormatError: negative or non-finite depth, or depth beyond ``65535 / scale`` metres.
    """
    io.write_depth_png(path, depth, scale=scale)


def read_mask(path: PathLike, *, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Reads an ego-vehicle / validity mask: ``(H, W)`` bool, True where the pixel is usable.

    Any 8- or 16-bit image; a pixel is True when any channel is non-zero.

    Raises:
      FileFormatError: missing or undecodable file, or a size other than ``image_size``
        ``(H, W)``.
    """
    import cv2

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileFormatError("mask not found", path=str(path))
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise FileFormatError("cannot decode mask", path=str(path))
    mask = mask.reshape(mask.shape[0], mask.shape[1], -1).max(axis=-1) > 0
    if image_size is not None and tuple(mask.shape) != tuple(image_size):
        raise FileFormatError(
            f"mask is {mask.shape[0]}x{mask.shape[1]}, expected "
            f"{image_size[0]}x{image_size[1]} (H x W)",
            path=str(path),
        )
    return mask


# =================================================================================================
# Drive
# =================================================================================================
def _list_frames(folder: pathlib.Path) -> dict[int, pathlib.Path]:
    if not folder.is_dir():
        raise FileFormatError("image folder not found", path=str(folder))
    out = {}
    for p in sorted(folder.glob("*.png")):
        if not (p.stem.isascii() and p.stem.isdigit() and len(p.stem) == 10):
            raise FileFormatError("image names must be %010d.png", path=str(p))
        out[int(p.stem)] = p
    if not out:
        raise FileFormatError("no .png images", path=str(folder))
    return out


class Kitti360Drive(PosedSequence):
    """One KITTI-360 drive as a map-style dataset of target frames with temporal sources.

    Args:
      root: the KITTI-360 folder (holding ``calibration/``, ``data_2d_raw/``, ``data_poses/``).
      drive: e.g. ``"2013_05_28_drive_0000_sync"``.
      camera: ``"image_02"`` (default, left fisheye), ``"image_03"``, or the rectified
        perspective ``"image_00"`` / ``"image_01"``.
      frame_offsets: source offsets in frame numbers (FSNet: ``(-1, 1)``). A target needs images
        and poses for itself and every source.
      filter_static: drop targets moving less than ``static_threshold`` (m) to a source.
      static_threshold: metres.
      load_images: False returns geometry only.
      mask_path: optional ego mask (see :func:`read_mask`), returned as ``sample["mask"]``.
      depth_dir: optional folder of ``%010d.png`` depth maps (see :func:`read_depth_png`);
        ``sample["depth"]`` where the file exists, else absent.

    Attributes:
      camera: :class:`MeiUnified` (fisheye) or :class:`Pinhole` (perspective).
      image_size: ``(H, W)``. depth_type: ``"radial"`` (fisheye) or ``"z"``.
      T_pose_cam: (4, 4). pose_frames: ``(M,)`` frames with a pose; T_world_cam: ``(M, 4, 4)``.
      frames: kept target frame numbers.

    Samples (``drive[i]``): ``frame``, ``time`` (s or None), ``image`` {``"cur"``, sources},
    ``camera``, ``image_size``, ``depth_type``, ``T_world_cam``, ``T_src_tgt`` / ``T_tgt_src``
    {source: (4, 4)}, and ``mask`` / ``depth`` when configured.
    """

    sample_fields = ("camera", "image_size", "depth_type")
    # Each image is checked against the calibrated size instead (see load_image).
    check_image_shapes = False

    def __init__(
        self,
        root: PathLike,
        drive: str,
        *,
        camera: str = "image_02",
        frame_offsets: Sequence[int] = (-1, 1),
        filter_static: bool = True,
        static_threshold: float = 0.03,
        load_images: bool = True,
        mask_path: PathLike | None = None,
        depth_dir: PathLike | None = None,
    ):
        if camera not in FISHEYE_CAMERAS + PERSPECTIVE_CAMERAS:
            raise ValueError(
                f"camera must be one of {FISHEYE_CAMERAS + PERSPECTIVE_CAMERAS}, got {camera!r}"
            )
        self.frame_offsets = check_frame_offsets(frame_offsets)
        self.root = pathlib.Path(root)
        self.drive = drive
        self.camera_name = camera
        self.load_images = load_images
        calib = self.root / "calibration"
        cam_to_pose_path = calib / "calib_cam_to_pose.txt"
        cam_to_pose = read_cam_to_pose(cam_to_pose_path)
        if camera not in cam_to_pose:
            raise CalibrationError(
                f"no {camera} in {sorted(cam_to_pose)}", path=str(cam_to_pose_path)
            )
        R_rect = np.eye(4)
        if camera in FISHEYE_CAMERAS:
            self.camera, self.image_size = read_fisheye_calib(calib / f"{camera}.yaml")
            self.depth_type = "radial"
            image_dir = "data_rgb"
        else:
            persp_path = calib / "perspective.txt"
            cams = read_perspective_calib(persp_path)
            cam_id = int(camera[-1])
            if cam_id not in cams:
                raise CalibrationError(f"no P_rect_{cam_id:02d}", path=str(persp_path))
            self.camera: Pinhole | MeiUnified = cams[cam_id].pinhole()
            self.image_size = cams[cam_id].image_size
            R_rect[:3, :3] = cams[cam_id].R_rect
            self.depth_type = "z"
            image_dir = "data_rect"
        # T_world_cam = T_world_pose @ T_pose_cam @ inv(R_rect)  (kitti360scripts Camera.cam2world)
        self.T_pose_cam = cam_to_pose[camera] @ R_rect.T

        drive_dir = self.root / "data_2d_raw" / drive / camera
        self.image_paths = _list_frames(drive_dir / image_dir)
        times_path = drive_dir / "timestamps.txt"
        self.times = read_timestamps(times_path) if times_path.is_file() else None
        if self.times is not None and max(self.image_paths) >= len(self.times):
            raise FileFormatError(
                f"{len(self.times)} timestamps but images up to frame {max(self.image_paths)}",
                path=str(times_path),
            )
        poses_path = self.root / "data_poses" / drive / "poses.txt"
        self.pose_frames, T_world_pose = read_poses(poses_path)
        self.T_world_cam = T_world_pose @ self.T_pose_cam
        self._pose_index = {int(f): i for i, f in enumerate(self.pose_frames)}

        self.mask = None
        if mask_path is not None:
            self.mask = read_mask(mask_path, image_size=self.image_size)
        self.depth_dir = None if depth_dir is None else pathlib.Path(depth_dir)

        self._index_frames(
            set(self.image_paths) & set(self._pose_index),
            filter_static=filter_static,
            static_threshold=static_threshold,
        )

    def pose(self, frame: int) -> np.ndarray:
        """``T_world_cam`` (4, 4) of a frame number.

        Raises:
          LabelError: the frame has no pose.
        """
        i = self._pose_index.get(int(frame))
        if i is None:
            raise LabelError(
                f"no pose for frame {frame}",
                path=str(self.root / "data_poses" / self.drive / "poses.txt"),
            )
        return self.T_world_cam[i]

    def _add_extras(self, sample: dict, frame: int) -> None:
        if self.mask is not None:
            sample["mask"] = self.mask
        if self.depth_dir is not None:
            path = self.depth_dir / f"{frame:010d}.png"
            if path.is_file():
                depth = read_depth_png(path)
                if depth.shape != tuple(self.image_size):
                    raise FileFormatError(
                        f"depth map is {depth.shape}, expected {self.image_size}", path=str(path)
                    )
                sample["depth"] = depth

    def load_image(self, frame: int) -> np.ndarray:
        """The image of a frame number, checked against the calibrated ``image_size``."""
        path = self.image_paths[frame]
        image = read_image(path)
        if image.shape[:2] != tuple(self.image_size):
            raise FileFormatError(
                f"image is {image.shape[0]}x{image.shape[1]}, calibration says "
                f"{self.image_size[0]}x{self.image_size[1]}",
                path=str(path),
            )
        return image
