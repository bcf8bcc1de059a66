"""The official KITTI depth completion layout as ``{"image", "P2", "depth", "id"}`` samples.

Layout (the benchmark's download, plus the KITTI raw drives for the images and calibrations)::

    <root>/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_0{2,3}/
        <frame:010d>.png                     uint16, depth = value / 256, 0 = no depth
    <root>/depth_selection/val_selection_cropped/{image,groundtruth_depth,intrinsics}/
        <drive>_image_<frame>_image_02.png, <drive>_groundtruth_depth_<frame>_image_02.png,
        <drive>_image_<frame>_image_02.txt   (9 numbers: K, row-major)
    <raw_root>/<date>/<drive>/image_0{2,3}/data/<frame:010d>.png
    <raw_root>/<date>/calib_cam_to_cam.txt   (P_rect_02 / P_rect_03: P2 / P3)

``<date>`` is the first 10 characters of ``<drive>`` (``2011_09_26_drive_0001_sync`` ->
``2011_09_26``). A frame is one ground-truth PNG; samples match `jaxvision3d.depth_unet.
DepthDataset`'s: ``image`` (H, W, 3) uint8 RGB, ``P2`` (3, 4) float64 (the projection of the
camera the frame comes from, ``P_rect_02`` or ``P_rect_03``), ``depth`` (H, W) float32 metres and
``id`` (a string, unique in the dataset, usable as a file name).

Bad input raises typed errors naming the file: `jaxvision3d.errors.CalibrationError` for a
missing or malformed calibration (at construction), `jaxvision3d.errors.FileFormatError` for a
missing image (when the sample is read), a ground truth of another size than its image, or a
layout folder without frames.
"""

from __future__ import annotations

import os
import pathlib
import re
from collections.abc import Sequence

import numpy as np

from jaxvision3d import io
from jaxvision3d.data import kitti_raw
from jaxvision3d.errors import CalibrationError, FileFormatError

PathLike = str | os.PathLike

__all__ = ["CAMERAS", "KittiDepthCompletion", "KittiDepthSelection", "drive_date"]

#: The depth completion cameras and their index in ``calib_cam_to_cam.txt``.
CAMERAS = {"image_02": 2, "image_03": 3}
_FRAME = re.compile(r"\d{10}\.png")
_SELECTION = re.compile(r"(?P<drive>.+)_groundtruth_depth_(?P<frame>\d+)_(?P<cam>image_0[23])\.png")


def drive_date(drive: str) -> str:
    """``2011_09_26_drive_0001_sync`` -> ``2011_09_26`` (the raw date folder)."""
    if len(drive) < 10 or not re.fullmatch(r"\d{4}_\d\d_\d\d", drive[:10]):
        raise ValueError(f"not a KITTI raw drive name (<yyyy_mm_dd>_drive_...): {drive!r}")
    return drive[:10]


#: The depth range a map's median must fall in (metres): outside it, the PNG scale is wrong.
PLAUSIBLE_MEDIAN_DEPTH = (0.1, 100.0)


def check_depth_scale(depth: np.ndarray, path, *, scale: float = 256.0) -> None:
    """Raises `FileFormatError` naming ``path`` when the median of the map's valid depths is
    outside `PLAUSIBLE_MEDIAN_DEPTH` (0.1-100 m, the range the loss trains on): the PNG was
    written with another scale than the ``scale`` it is read with (millimetres, say, or
    metres as integers). A map without valid depth passes."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return
    median = float(np.median(valid))
    low, high = PLAUSIBLE_MEDIAN_DEPTH
    if not low < median < high:
        raise FileFormatError(
            f"median depth {median:.4g} m is outside {low}-{high} m at the PNG scale {scale} "
            "(value / scale = metres): was it written with another scale?",
            path=str(path),
        )


def check_depth_map(depth: np.ndarray, image: np.ndarray, depth_path, image_path) -> None:
    """`check_depth_scale`, then `FileFormatError` (naming ``depth_path``) when the map's size
    differs from its image's."""
    check_depth_scale(depth, depth_path)
    if depth.shape != image.shape[:2]:
        raise FileFormatError(
            f"ground truth is {depth.shape} but its image {image_path} is {image.shape[:2]}",
            path=str(depth_path),
        )


class KittiDepthCompletion:
    """The train or val drives of KITTI depth completion (see the module docstring).

    Args:
      root: the depth completion folder (holding ``data_depth_annotated``).
      raw_root: the KITTI raw folder (``<date>/<drive>/image_0x/data``, ``<date>/calib_*.txt``).
      split: ``"train"`` or ``"val"``.
      cameras: ``("image_02",)`` (default), ``("image_03",)`` or both.
      drives: only these drives (names as in ``data_depth_annotated/<split>``); None: all.

    Attributes:
      root, raw_root, split, cameras, drives.
      ids: ``"<drive>_<camera>_<frame:010d>"`` per frame, in order (drive, camera, frame).
      frames: ``(drive, camera, frame)`` per frame.
      sparse: None (the ground truth as it is; the attribute `depth_unet.compute_prior` keys on).

    Raises:
      ValueError: an unknown split or camera, or a drive name without its date.
      FileFormatError: no ``data_depth_annotated/<split>`` folder, a requested drive missing, or
        no ground-truth frame at all.
      CalibrationError: a missing or malformed ``calib_cam_to_cam.txt`` (or one without the
        camera's ``P_rect``), naming the file.
    """

    def __init__(
        self,
        root: PathLike,
        raw_root: PathLike,
        split: str = "train",
        cameras: Sequence[str] = ("image_02",),
        drives: Sequence[str] | None = None,
    ):
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if isinstance(cameras, str):
            cameras = (cameras,)
        cameras = tuple(cameras)
        bad = [c for c in cameras if c not in CAMERAS]
        if bad or not cameras:
            raise ValueError(f"cameras must be among {sorted(CAMERAS)}, got {cameras!r}")
        self.root = pathlib.Path(root)
        self.raw_root = pathlib.Path(raw_root)
        self.split = split
        self.cameras = cameras
        self.sparse = None
        split_dir = self.root / "data_depth_annotated" / split
        if not split_dir.is_dir():
            raise FileFormatError(
                "not a KITTI depth completion folder: no data_depth_annotated/" + split,
                path=str(split_dir),
            )
        found = sorted(p.name for p in split_dir.iterdir() if p.is_dir())
        if drives is not None:
            drives = [str(d) for d in drives]
            missing = [d for d in drives if d not in found]
            if missing:
                raise FileFormatError(f"drives not in the split: {missing}", path=str(split_dir))
            found = [d for d in found if d in set(drives)]
        self.drives = found
        self.frames: list[tuple[str, str, int]] = []
        for drive in self.drives:
            for cam in cameras:
                gt_dir = split_dir / drive / "proj_depth" / "groundtruth" / cam
                if gt_dir.is_dir():
                    names = sorted(p.name for p in gt_dir.iterdir() if _FRAME.fullmatch(p.name))
                    self.frames += [(drive, cam, int(n[:10])) for n in names]
        if not self.frames:
            raise FileFormatError(
                f"no ground-truth frames for cameras {list(cameras)}", path=str(split_dir)
            )
        self.ids = [f"{d}_{c}_{f:010d}" for d, c, f in self.frames]
        self._P: dict[tuple[str, str], np.ndarray] = {}
        for date in sorted({drive_date(d) for d in self.drives}):
            path = self.raw_root / date / "calib_cam_to_cam.txt"
            calib = kitti_raw.read_cam_to_cam(path, required=tuple(CAMERAS[c] for c in cameras))
            for c in cameras:
                self._P[date, c] = calib[CAMERAS[c]].P_rect.copy()

    def __len__(self) -> int:
        return len(self.frames)

    def depth_path(self, index: int) -> pathlib.Path:
        drive, cam, frame = self.frames[index]
        return (
            (self.root / "data_depth_annotated" / self.split / drive / "proj_depth" / "groundtruth")
            / cam
            / f"{frame:010d}.png"
        )

    def image_path(self, index: int) -> pathlib.Path:
        drive, cam, frame = self.frames[index]
        return self.raw_root / drive_date(drive) / drive / cam / "data" / f"{frame:010d}.png"

    def __getitem__(self, index: int) -> dict:
        drive, cam, _ = self.frames[index]
        image_path, depth_path = self.image_path(index), self.depth_path(index)
        image = io.read_image(image_path)
        depth = io.read_depth_png(depth_path)
        check_depth_map(depth, image, depth_path, image_path)
        return {
            "image": image,
            "P2": self._P[drive_date(drive), cam].copy(),
            "depth": depth.astype(np.float32),
            "id": self.ids[index],
        }


class KittiDepthSelection:
    """``depth_selection/val_selection_cropped``: the benchmark's 1000 selected validation
    frames (352x1216), ``P2 = [K | 0]`` from each frame's ``intrinsics/*.txt``.

    Args:
      folder: the ``val_selection_cropped`` folder (``image``, ``groundtruth_depth``,
        ``intrinsics``).

    Attributes:
      root, ids (``"<drive>_<frame>_<camera>"``, sorted), sparse (None).

    Raises:
      FileFormatError: no ``groundtruth_depth`` frame (at construction); a missing image, or a
        ground truth of another size than its image (when read).
      CalibrationError: a missing intrinsics file or one without 9 numbers (when read).
    """

    def __init__(self, folder: PathLike):
        self.root = pathlib.Path(folder)
        self.sparse = None
        gt_dir = self.root / "groundtruth_depth"
        names = sorted(p.name for p in gt_dir.iterdir()) if gt_dir.is_dir() else []
        self._keys = [m.groups() for n in names if (m := _SELECTION.fullmatch(n))]
        if not self._keys:
            raise FileFormatError("no <drive>_groundtruth_depth_<frame>_image_0x.png", path=gt_dir)
        self.ids = [f"{d}_{f}_{c}" for d, f, c in self._keys]

    def __len__(self) -> int:
        return len(self._keys)

    def _paths(self, index: int) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
        drive, frame, cam = self._keys[index]
        stem = f"{drive}_image_{frame}_{cam}"
        return (
            self.root / "image" / f"{stem}.png",
            self.root / "groundtruth_depth" / f"{drive}_groundtruth_depth_{frame}_{cam}.png",
            self.root / "intrinsics" / f"{stem}.txt",
        )

    def __getitem__(self, index: int) -> dict:
        image_path, depth_path, k_path = self._paths(index)
        try:
            values = [float(t) for t in k_path.read_text().split()]
        except FileNotFoundError:
            raise CalibrationError("file not found", path=str(k_path)) from None
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise CalibrationError(f"cannot read the intrinsics: {e}", path=str(k_path)) from None
        if len(values) != 9 or not np.all(np.isfinite(values)):
            raise CalibrationError(
                f"expected the 9 numbers of K, got {len(values)}", path=str(k_path)
            )
        K = np.asarray(values, np.float64).reshape(3, 3)
        image = io.read_image(image_path)
        depth = io.read_depth_png(depth_path)
        check_depth_map(depth, image, depth_path, image_path)
        return {
            "image": image,
            "P2": np.concatenate([K, np.zeros((3, 1))], 1),
            "depth": depth.astype(np.float32),
            "id": self.ids[index],
        }
