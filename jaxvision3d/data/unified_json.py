"""One JSON format for custom data (any camera model, 2D and/or 3D labels, optional poses).

Joint-dataset training (thesis chapter 4, visionfactory's "unified JSON") mixes datasets with
different cameras and label sets. Each dataset is written once in this format and read by one
reader; the dataset-level ``classes`` and ``is_labeled_3d`` tell selective training which heatmap
channels and which 3D losses a dataset may supervise (:meth:`UnifiedDataset.class_mask`).

Format (version 1)
------------------
A JSON object::

    {
      "format": "jaxvision3d.unified",          # required, exactly this string
      "version": 1,                             # required
      "name": "kitti_object",                   # optional
      "classes": ["Car", "Pedestrian", "Cyclist"],   # required: the classes LABELLED in this data
      "is_labeled_3d": true,                    # required: are 3D boxes labelled?
      "frames": [
        {
          "image": "training/image_2/000001.png",    # required; relative to the JSON's folder
          "image_size": [375, 1242],                 # required: [height, width], pixels
          "camera": {"model": "pinhole", "fx": 721.5377, "fy": 721.5377,
                     "cx": 609.5593, "cy": 172.854},  # required, see below
          "T_world_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],  # optional
          "boxes_3d": [                              # optional (default []): 3D-labelled objects
            {"class": "Car", "location": [-16.47, 2.39, 58.49], "dims": [1.67, 1.87, 3.69],
             "ry": 1.57, "box_2d": [387.63, 181.54, 423.81, 203.12],  # box_2d optional
             "truncation": 0.0, "occlusion": 0}                       # flags optional
          ],
          "boxes_2d": [                              # optional (default []): 2D-only objects
            {"class": "Pedestrian", "box": [676.6, 163.95, 688.98, 193.93], "visibility": 3}
          ],
          "ignore_2d": [[503.89, 169.71, 590.61, 190.13]],  # optional: DontCare regions
          "sequence": "drive_0001", "timestamp": 0.1,       # optional: for temporal neighbours
          "depth": "depth/000001.png", "depth_type": "z",   # optional: uint16/256 depth map
          "mask": "mask.png",                               # optional: validity / ego mask
          "meta": {"kitti_id": "000001"}                    # optional: anything, kept verbatim
        }
      ]
    }

* **Camera** ``{"model": ..., parameters}`` (pixels; pixel centres at integers):
  ``"pinhole"``: ``fx fy cx cy`` and optional ``skew`` (default 0);
  ``"kannala_brandt"`` (OpenCV fisheye): ``fx fy cx cy k1 k2 k3 k4``;
  ``"mei"`` (unified omnidirectional, KITTI-360): ``fx fy cx cy xi k1 k2 p1 p2``
  (KITTI-360's ``gamma1 gamma2 u0 v0`` are ``fx fy cx cy``). See
  :mod:`jaxvision3d.geometry.cameras`; :func:`camera_from_json` / :func:`camera_to_json`.
* **3D boxes** are in **this camera's frame** (x right, y down, z forward; metres, radians) in the
  KITTI convention: ``location`` is the centre of the box's **bottom** face, ``dims`` is
  ``[h, w, l]``, ``ry`` the yaw about the camera y axis (``ry = 0`` heads along +x), as
  :mod:`jaxvision3d.geometry.boxes3d`. There is no rectified reference camera: a KITTI label
  (rectified camera 0) is moved into camera 2 by :func:`from_kitti_object`.
* **2D boxes** ``[x1, y1, x2, y2]`` in pixels, ``x2 >= x1``, ``y2 >= y1``.
* An object appears once: in ``boxes_3d`` when it has a 3D box (its labelled 2D box, if any, in
  ``box_2d``), else in ``boxes_2d``. Each ``class`` must be one of ``classes``.
* Flags (optional, per object): ``truncation`` in [0, 1], ``occlusion`` an integer (KITTI: 0
  visible .. 3 unknown), ``visibility`` a number (e.g. nuScenes visibility level 1-4).
* ``T_world_cam`` (4x4, rigid, last row ``0 0 0 1``) maps camera points to a world frame shared by
  the frames of one ``sequence``.
* ``is_labeled_3d: false`` requires every ``boxes_3d`` to be empty (a 2D-only dataset).
* No ``NaN`` / ``Infinity``, no duplicate keys, no unknown keys (typos fail loudly; put extras in
  ``meta``).

Errors: :func:`read_unified_json` / :func:`parse_unified` raise :class:`UnifiedJsonError` (a
:class:`~jaxvision3d.errors.LabelError`) naming the file and the JSON path of the offending entry,
e.g. ``data.json: frames[3].boxes_3d[1].dims: expected 3 positive numbers [h, w, l], got
[1.5, -2, 4]``
(syntax errors name the line).

Converters: :func:`from_kitti_object` (KITTI object layout) and :func:`from_nuscenes_sample`
(mmdetection3d-style nuScenes ``sample_info.json``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from jaxvision3d.errors import CameraParameterError, FileFormatError, LabelError
from jaxvision3d.geometry.cameras import Camera, KannalaBrandt, MeiUnified, Pinhole
from jaxvision3d.geometry.host import is_rotation, rotation_error
from jaxvision3d.io import atomic_write_text

__all__ = [
    "FORMAT",
    "VERSION",
    "KITTI_CLASSES",
    "CAMERA_MODELS",
    "UnifiedJsonError",
    "Objects",
    "Frame",
    "UnifiedDataset",
    "camera_from_json",
    "camera_to_json",
    "parse_unified",
    "read_unified_json",
    "to_json_dict",
    "write_unified_json",
    "from_kitti_object",
    "from_nuscenes_sample",
    "lidar_boxes_to_camera",
]

PathLike = str | os.PathLike

FORMAT = "jaxvision3d.unified"
VERSION = 1
#: The KITTI object classes that carry 3D labels (``DontCare`` becomes ``ignore_2d``).
KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")

#: JSON model name -> (camera class, required parameters, optional parameters with defaults).
CAMERA_MODELS: dict[str, tuple[type, tuple[str, ...], dict[str, float]]] = {
    "pinhole": (Pinhole, ("fx", "fy", "cx", "cy"), {"skew": 0.0}),
    "kannala_brandt": (KannalaBrandt, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"), {}),
    "mei": (MeiUnified, ("fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2"), {}),
}

_DATASET_KEYS = {"format", "version", "name", "classes", "is_labeled_3d", "frames"}
_FRAME_KEYS = {
    "image",
    "image_size",
    "camera",
    "T_world_cam",
    "boxes_3d",
    "boxes_2d",
    "ignore_2d",
    "sequence",
    "timestamp",
    "depth",
    "depth_type",
    "mask",
    "meta",
}
_FLAG_KEYS = {"truncation", "occlusion", "visibility"}
_BOX3D_KEYS = {"class", "location", "dims", "ry", "box_2d"} | _FLAG_KEYS
_BOX2D_KEYS = {"class", "box"} | _FLAG_KEYS


class UnifiedJsonError(LabelError):
    """A unified-JSON file is malformed.

    Attributes:
      path: the file (None for in-memory objects). line: the line of a syntax error, else None.
      json_path: the offending entry, e.g. ``frames[3].boxes_3d[1].dims`` (None for syntax errors).
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        json_path: str | None = None,
    ):
        self.json_path = json_path
        super().__init__(f"{json_path}: {message}" if json_path else message, path=path, line=line)


# =================================================================================================
# Data model
# =================================================================================================
@dataclasses.dataclass(frozen=True)
class Objects:
    """Objects of one frame as arrays (NaN / -1 where a value is absent).

    Attributes:
      name: (N,) str class names.
      box3d: (N, 7) float64 ``[x, y, z, h, w, l, ry]`` (camera frame, bottom centre); NaN rows for
        2D-only objects.
      box2d: (N, 4) float64 ``[x1, y1, x2, y2]`` pixels; NaN rows where absent.
      truncation: (N,) float64, NaN where absent. occlusion: (N,) int64, -1 where absent.
      visibility: (N,) float64, NaN where absent.
    """

    name: np.ndarray
    box3d: np.ndarray
    box2d: np.ndarray
    truncation: np.ndarray
    occlusion: np.ndarray
    visibility: np.ndarray

    def __len__(self) -> int:
        return int(self.name.shape[0])

    @classmethod
    def empty(cls) -> Objects:
        return cls.build([])

    @classmethod
    def build(
        cls,
        name: Sequence[str],
        box3d=None,
        box2d=None,
        truncation=None,
        occlusion=None,
        visibility=None,
    ) -> Objects:
        """From array-likes; None fields get the "absent" placeholders (NaN, -1)."""
        names = np.asarray(list(name), dtype=str).reshape(-1)
        n = len(names)

        def arr(v, shape, fill, dtype=np.float64):
            if v is None:
                return np.full(shape, fill, dtype=dtype)
            out = np.asarray(v, dtype=dtype).reshape(shape)
            return out

        return cls(
            name=names,
            box3d=arr(box3d, (n, 7), np.nan),
            box2d=arr(box2d, (n, 4), np.nan),
            truncation=arr(truncation, (n,), np.nan),
            occlusion=arr(occlusion, (n,), -1, np.int64),
            visibility=arr(visibility, (n,), np.nan),
        )

    def select(self, index) -> Objects:
        """The objects picked by a boolean mask or an index array."""
        return Objects(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})


@dataclasses.dataclass(frozen=True)
class Frame:
    """One image with its camera and labels.

    Attributes:
      image: image path as written (relative paths are relative to the dataset's ``base_dir``).
      image_size: ``(height, width)`` pixels.
      camera_params: the camera's JSON object (``{"model": ..., parameters}``, Python floats): the
        numbers as read, so files round-trip exactly. :attr:`camera` is the model built from it.
        A camera model may be passed instead; it is converted with :func:`camera_to_json`.
      objects_3d: 3D-labelled objects (:class:`Objects`, ``box3d`` filled).
      objects_2d: 2D-only objects (``box3d`` NaN).
      ignore_2d: (K, 4) float64 ignored regions (KITTI DontCare).
      T_world_cam: (4, 4) float64 camera -> world, or None.
      sequence, timestamp, depth, depth_type, mask: optional (see the module docstring).
      meta: free-form dict, written back verbatim.
    """

    image: str
    image_size: tuple[int, int]
    camera_params: Mapping[str, Any]
    objects_3d: Objects = dataclasses.field(default_factory=Objects.empty)
    objects_2d: Objects = dataclasses.field(default_factory=Objects.empty)
    ignore_2d: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4)))
    T_world_cam: np.ndarray | None = None
    sequence: str | None = None
    timestamp: float | None = None
    depth: str | None = None
    depth_type: str | None = None
    mask: str | None = None
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.camera_params, Mapping):
            object.__setattr__(self, "camera_params", camera_to_json(self.camera_params))

    @functools.cached_property
    def camera(self) -> Camera:
        """The :mod:`jaxvision3d.geometry.cameras` model (JAX scalars; float32 unless x64)."""
        return camera_from_json(self.camera_params)


@dataclasses.dataclass(frozen=True)
class UnifiedDataset:
    """A dataset in the unified format.

    Attributes:
      classes: the classes labelled in this dataset (an unlisted class is *unlabelled*, not
        absent: selective training must not treat its pixels as negatives).
      is_labeled_3d: whether 3D boxes are labelled (False: a 2D-only dataset).
      frames: the frames.
      name: optional dataset name.
      base_dir: folder that relative paths are relative to (the JSON file's folder), or None.
    """

    classes: tuple[str, ...]
    is_labeled_3d: bool
    frames: list[Frame]
    name: str | None = None
    base_dir: pathlib.Path | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def resolve(self, relative: str) -> pathlib.Path:
        """A frame path (image, depth, mask) resolved against ``base_dir``."""
        p = pathlib.Path(relative)
        if p.is_absolute() or self.base_dir is None:
            return p
        return self.base_dir / p

    def image_path(self, i: int) -> pathlib.Path:
        """Path of frame ``i``'s image."""
        return self.resolve(self.frames[i].image)

    def class_mask(self, all_classes: Sequence[str]) -> np.ndarray:
        """``(len(all_classes),)`` bool: which classes of a joint label space are labelled here.

        The heatmap / classification loss of a frame from this dataset is applied only to the
        True channels; 3D losses additionally need :attr:`is_labeled_3d`.
        """
        labelled = set(self.classes)
        return np.asarray([c in labelled for c in all_classes], dtype=bool)


# =================================================================================================
# Validation helpers
# =================================================================================================
class _Ctx:
    def __init__(self, path: str | None):
        self.path = path

    def fail(self, where: str, message: str):
        raise UnifiedJsonError(message, path=self.path, json_path=where)


def _is_number(v) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer beyond the float range
        return False


def _is_count(v, low: int = 0) -> bool:
    """A JSON integer (not a bool) in ``[low, 2**31)``."""
    return isinstance(v, int) and not isinstance(v, bool) and low <= v < 2**31


def _number(ctx: _Ctx, v, where: str, what: str = "a finite number") -> float:
    if not _is_number(v):
        ctx.fail(where, f"expected {what}, got {v!r}")
    return float(v)


def _vector(ctx: _Ctx, v, n: int, where: str, what: str | None = None) -> list[float]:
    what = what or f"a list of {n} finite numbers"
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        ctx.fail(where, f"expected {what}, got {_short(v)}")
    return [float(x) for x in v]


def _short(v) -> str:
    text = json.dumps(v) if _jsonable(v) else repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _jsonable(v) -> bool:
    try:
        json.dumps(v, allow_nan=False)
    except (TypeError, ValueError):
        return False
    return True


def _keys(ctx: _Ctx, obj, allowed: set[str], required: Iterable[str], where: str) -> dict:
    if not isinstance(obj, dict):
        ctx.fail(where, f"expected an object, got {_short(obj)}")
    for key in required:
        if key not in obj:
            ctx.fail(where, f"missing key {key!r}")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        ctx.fail(
            f"{where}.{unknown[0]}" if where else unknown[0],
            f"unknown key (allowed: {', '.join(sorted(allowed))})",
        )
    return obj


def _string(ctx: _Ctx, v, where: str) -> str:
    if not isinstance(v, str) or not v:
        ctx.fail(where, f"expected a non-empty string, got {_short(v)}")
    return v


def _box2d(ctx: _Ctx, v, where: str) -> list[float]:
    b = _vector(ctx, v, 4, where, "[x1, y1, x2, y2] (4 finite numbers)")
    if b[2] < b[0] or b[3] < b[1]:
        ctx.fail(where, f"inverted box: x2 < x1 or y2 < y1 in {b}")
    return b


def _flags(ctx: _Ctx, obj: dict, where: str) -> tuple[float, int, float]:
    trunc, occ, vis = math.nan, -1, math.nan
    if "truncation" in obj:
        trunc = _number(ctx, obj["truncation"], f"{where}.truncation", "a number in [0, 1]")
        if not 0.0 <= trunc <= 1.0:
            ctx.fail(f"{where}.truncation", f"expected a number in [0, 1], got {trunc}")
    if "occlusion" in obj:
        v = obj["occlusion"]
        if not _is_count(v):
            ctx.fail(f"{where}.occlusion", f"expected a non-negative integer, got {_short(v)}")
        occ = int(v)
    if "visibility" in obj:
        vis = _number(ctx, obj["visibility"], f"{where}.visibility")
    return trunc, occ, vis


# =================================================================================================
# Cameras
# =================================================================================================
def camera_from_json(obj: Mapping[str, Any], *, where: str = "camera", path=None) -> Camera:
    """A camera model from its JSON object (see the module docstring).

    Args:
      obj: ``{"model": "pinhole" | "kannala_brandt" | "mei", parameters...}``.
      where: JSON path of ``obj`` (for error messages).
      path: the file (for error messages).

    Raises:
      UnifiedJsonError: unknown model, missing / unknown / non-numeric parameter, or parameters
        the model rejects (non-positive focal length, negative ``xi``...).
    """
    return _camera(_Ctx(None if path is None else str(path)), obj, where)[0]


def _camera(ctx: _Ctx, obj, where: str) -> tuple[Camera, dict[str, Any]]:
    """The model and the normalised JSON object (defaults filled in, numbers as floats)."""
    if not isinstance(obj, dict):
        ctx.fail(where, f"expected a camera object, got {_short(obj)}")
    model = obj.get("model")
    if not isinstance(model, str) or model not in CAMERA_MODELS:
        ctx.fail(f"{where}.model", f"expected one of {sorted(CAMERA_MODELS)}, got {_short(model)}")
    cls, required, optional = CAMERA_MODELS[model]
    _keys(ctx, obj, {"model", *required, *optional}, required, where)
    values = {k: _number(ctx, obj[k], f"{where}.{k}") for k in required}
    for k, default in optional.items():
        values[k] = _number(ctx, obj[k], f"{where}.{k}") if k in obj else default
    try:
        camera = cls(**values)
    except CameraParameterError as exc:
        ctx.fail(where, str(exc))
    return camera, {"model": model, **values}


def _pinhole_json(K: np.ndarray) -> dict[str, Any]:
    K = np.asarray(K, dtype=np.float64)
    return {"model": "pinhole", "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "skew": float(K[0, 1])}  # fmt: skip


def camera_to_json(camera: Camera) -> dict[str, Any]:
    """The JSON object of a single (unbatched) camera; inverse of :func:`camera_from_json`.

    The values are the model's (float32 unless x64 is enabled): keep a frame's
    :attr:`Frame.camera_params` to preserve the numbers of a file exactly.
    """
    for model, (cls, required, optional) in CAMERA_MODELS.items():
        if type(camera) is cls:
            out: dict[str, Any] = {"model": model}
            for k in (*required, *optional):
                v = np.asarray(getattr(camera, k))
                if v.shape != ():
                    raise ValueError(f"camera_to_json takes one camera, {k} has shape {v.shape}")
                out[k] = float(v)
            return out
    raise TypeError(f"unsupported camera type {type(camera).__name__}")


# =================================================================================================
# Reader
# =================================================================================================
def _reject_constant(name: str):
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def parse_unified(
    obj: Any, *, path: PathLike | None = None, base_dir: PathLike | None = None
) -> UnifiedDataset:
    """Validates a decoded unified-JSON object and builds the dataset.

    Args:
      obj: the decoded JSON (a dict).
      path: the file, for error messages.
      base_dir: folder relative paths refer to (default: the file's folder, or None).

    Returns:
      The :class:`UnifiedDataset`.

    Raises:
      UnifiedJsonError: naming the JSON path of the first offending entry.
    """
    ctx = _Ctx(None if path is None else str(path))
    _keys(ctx, obj, _DATASET_KEYS, ("format", "version", "classes", "is_labeled_3d", "frames"), "")
    if obj["format"] != FORMAT:
        ctx.fail("format", f"expected {FORMAT!r}, got {_short(obj['format'])}")
    if obj["version"] != VERSION or isinstance(obj["version"], bool):
        ctx.fail("version", f"unsupported version {_short(obj['version'])} (this reader: 1)")
    name = obj.get("name")
    if name is not None:
        name = _string(ctx, name, "name")
    classes = obj["classes"]
    if not isinstance(classes, list) or not classes:
        ctx.fail("classes", f"expected a non-empty list of class names, got {_short(classes)}")
    for i, c in enumerate(classes):
        _string(ctx, c, f"classes[{i}]")
        if c in classes[:i]:
            ctx.fail(f"classes[{i}]", f"duplicate class {c!r}")
    labelled = set(classes)
    is_3d = obj["is_labeled_3d"]
    if not isinstance(is_3d, bool):
        ctx.fail("is_labeled_3d", f"expected true or false, got {_short(is_3d)}")
    frames_obj = obj["frames"]
    if not isinstance(frames_obj, list):
        ctx.fail("frames", f"expected a list, got {_short(frames_obj)}")
    frames = [
        _parse_frame(ctx, f, f"frames[{i}]", labelled, is_3d) for i, f in enumerate(frames_obj)
    ]
    if base_dir is None and path is not None:
        base_dir = pathlib.Path(path).parent
    return UnifiedDataset(
        classes=tuple(classes),
        is_labeled_3d=is_3d,
        frames=frames,
        name=name,
        base_dir=None if base_dir is None else pathlib.Path(base_dir),
    )


def _parse_frame(ctx: _Ctx, f, where: str, labelled: set[str], is_3d: bool) -> Frame:
    _keys(ctx, f, _FRAME_KEYS, ("image", "image_size", "camera"), where)
    image = _string(ctx, f["image"], f"{where}.image")
    size = f["image_size"]
    if not isinstance(size, list) or len(size) != 2 or not all(_is_count(s, 1) for s in size):
        ctx.fail(
            f"{where}.image_size",
            f"expected [height, width] (positive integers), got {_short(size)}",
        )
    _, camera_params = _camera(ctx, f["camera"], f"{where}.camera")

    T = None
    if f.get("T_world_cam") is not None:
        T = _pose(ctx, f["T_world_cam"], f"{where}.T_world_cam")

    def check_class(obj, w):
        c = _string(ctx, obj["class"], f"{w}.class")
        if c not in labelled:
            ctx.fail(
                f"{w}.class", f"class {c!r} is not in the dataset's classes {sorted(labelled)}"
            )
        return c

    boxes_3d = f.get("boxes_3d", [])
    if not isinstance(boxes_3d, list):
        ctx.fail(f"{where}.boxes_3d", f"expected a list, got {_short(boxes_3d)}")
    if boxes_3d and not is_3d:
        ctx.fail(f"{where}.boxes_3d", "3D boxes in a dataset with is_labeled_3d = false")
    names, b3, b2, tr, oc, vi = [], [], [], [], [], []
    for j, b in enumerate(boxes_3d):
        w = f"{where}.boxes_3d[{j}]"
        _keys(ctx, b, _BOX3D_KEYS, ("class", "location", "dims", "ry"), w)
        names.append(check_class(b, w))
        loc = _vector(ctx, b["location"], 3, f"{w}.location", "[x, y, z] (3 finite numbers)")
        dims = b["dims"]
        if (
            not isinstance(dims, list)
            or len(dims) != 3
            or not all(_is_number(x) and x > 0 for x in dims)
        ):
            ctx.fail(f"{w}.dims", f"expected 3 positive numbers [h, w, l], got {_short(dims)}")
        ry = _number(ctx, b["ry"], f"{w}.ry")
        b3.append([*loc, *(float(x) for x in dims), ry])
        b2.append(_box2d(ctx, b["box_2d"], f"{w}.box_2d") if "box_2d" in b else [math.nan] * 4)
        t, o, v = _flags(ctx, b, w)
        tr.append(t), oc.append(o), vi.append(v)
    objects_3d = Objects.build(names, b3, b2, tr, oc, vi)

    boxes_2d = f.get("boxes_2d", [])
    if not isinstance(boxes_2d, list):
        ctx.fail(f"{where}.boxes_2d", f"expected a list, got {_short(boxes_2d)}")
    names, b2, tr, oc, vi = [], [], [], [], []
    for j, b in enumerate(boxes_2d):
        w = f"{where}.boxes_2d[{j}]"
        _keys(ctx, b, _BOX2D_KEYS, ("class", "box"), w)
        names.append(check_class(b, w))
        b2.append(_box2d(ctx, b["box"], f"{w}.box"))
        t, o, v = _flags(ctx, b, w)
        tr.append(t), oc.append(o), vi.append(v)
    objects_2d = Objects.build(names, None, b2, tr, oc, vi)

    ignore = f.get("ignore_2d", [])
    if not isinstance(ignore, list):
        ctx.fail(f"{where}.ignore_2d", f"expected a list of boxes, got {_short(ignore)}")
    ignore_arr = np.asarray(
        [_box2d(ctx, b, f"{where}.ignore_2d[{j}]") for j, b in enumerate(ignore)], dtype=np.float64
    ).reshape(-1, 4)

    sequence = f.get("sequence")
    if sequence is not None:
        sequence = _string(ctx, sequence, f"{where}.sequence")
    timestamp = f.get("timestamp")
    if timestamp is not None:
        timestamp = _number(ctx, timestamp, f"{where}.timestamp")
    depth = f.get("depth")
    if depth is not None:
        depth = _string(ctx, depth, f"{where}.depth")
    depth_type = f.get("depth_type")
    if depth_type is not None and depth_type not in ("z", "radial"):
        ctx.fail(f"{where}.depth_type", f"expected 'z' or 'radial', got {_short(depth_type)}")
    if depth_type is not None and depth is None:
        ctx.fail(f"{where}.depth_type", "depth_type without depth")
    mask = f.get("mask")
    if mask is not None:
        mask = _string(ctx, mask, f"{where}.mask")
    meta = f.get("meta", {})
    if not isinstance(meta, dict):
        ctx.fail(f"{where}.meta", f"expected an object, got {_short(meta)}")
    return Frame(
        image=image,
        image_size=(int(size[0]), int(size[1])),
        camera_params=camera_params,
        objects_3d=objects_3d,
        objects_2d=objects_2d,
        ignore_2d=ignore_arr,
        T_world_cam=T,
        sequence=sequence,
        timestamp=timestamp,
        depth=depth,
        depth_type=depth_type if depth_type is not None else (None if depth is None else "z"),
        mask=mask,
        meta=meta,
    )


def _pose(ctx: _Ctx, v, where: str) -> np.ndarray:
    if (
        not isinstance(v, list)
        or len(v) != 4
        or not all(isinstance(r, list) and len(r) == 4 and all(_is_number(x) for x in r) for r in v)
    ):
        ctx.fail(where, f"expected a 4x4 matrix (list of 4 rows of 4 numbers), got {_short(v)}")
    T = np.asarray(v, dtype=np.float64)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        ctx.fail(where, f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not is_rotation(R, 1e-3):  # NaN is not a rotation
        err, _ = rotation_error(R)
        ctx.fail(where, f"rotation block is not a rotation (|R^T R - I| = {err:.2e})")
    return T


def read_unified_json(path: PathLike, *, base_dir: PathLike | None = None) -> UnifiedDataset:
    """Reads and validates a unified-JSON file.

    Args:
      path: the ``.json`` file.
      base_dir: folder relative paths refer to (default: the file's folder).

    Raises:
      UnifiedJsonError: unreadable file, invalid JSON (names the line), ``NaN`` / ``Infinity``,
        duplicate keys, or an invalid entry (names its JSON path).
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UnifiedJsonError("file not found", path=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UnifiedJsonError(f"cannot read file: {exc}", path=str(path)) from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise UnifiedJsonError(
            f"invalid JSON: {exc.msg} (column {exc.colno})", path=str(path), line=exc.lineno
        ) from None
    except ValueError as exc:
        raise UnifiedJsonError(f"invalid JSON: {exc}", path=str(path)) from None
    except RecursionError:
        raise UnifiedJsonError(
            "invalid JSON: nested too deeply (a unified-JSON file is a few levels deep)",
            path=str(path),
        ) from None
    return parse_unified(obj, path=path, base_dir=base_dir)


# =================================================================================================
# Writer
# =================================================================================================
def _objects_flags(objs: Objects, i: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if np.isfinite(objs.truncation[i]):
        out["truncation"] = float(objs.truncation[i])
    if objs.occlusion[i] >= 0:
        out["occlusion"] = int(objs.occlusion[i])
    if np.isfinite(objs.visibility[i]):
        out["visibility"] = float(objs.visibility[i])
    return out


def to_json_dict(dataset: UnifiedDataset, *, relative_to: PathLike | None = None) -> dict:
    """The dataset as a JSON-serialisable dict.

    Args:
      dataset: the dataset.
      relative_to: folder that relative paths should refer to in the output (the folder of the
        JSON file being written). Paths are rewritten from ``dataset.base_dir`` to it; None keeps
        them as they are.
    """

    def rel(p: str | None) -> str | None:
        if p is None or relative_to is None:
            return p
        full = dataset.resolve(p)
        if not full.is_absolute() and dataset.base_dir is None:
            return p
        return os.path.relpath(os.path.abspath(full), os.path.abspath(relative_to))

    frames = []
    for fr in dataset.frames:
        out: dict[str, Any] = {
            "image": rel(fr.image),
            "image_size": [int(fr.image_size[0]), int(fr.image_size[1])],
            "camera": dict(fr.camera_params),
        }
        if fr.T_world_cam is not None:
            out["T_world_cam"] = np.asarray(fr.T_world_cam, dtype=np.float64).tolist()
        o3 = fr.objects_3d
        out["boxes_3d"] = []
        for i in range(len(o3)):
            b = o3.box3d[i]
            entry: dict[str, Any] = {
                "class": str(o3.name[i]),
                "location": b[:3].tolist(),
                "dims": b[3:6].tolist(),
                "ry": float(b[6]),
            }
            if np.all(np.isfinite(o3.box2d[i])):
                entry["box_2d"] = o3.box2d[i].tolist()
            entry.update(_objects_flags(o3, i))
            out["boxes_3d"].append(entry)
        o2 = fr.objects_2d
        out["boxes_2d"] = [
            {"class": str(o2.name[i]), "box": o2.box2d[i].tolist(), **_objects_flags(o2, i)}
            for i in range(len(o2))
        ]
        if len(fr.ignore_2d):
            out["ignore_2d"] = np.asarray(fr.ignore_2d, dtype=np.float64).tolist()
        for key in ("sequence", "timestamp"):
            if getattr(fr, key) is not None:
                out[key] = getattr(fr, key)
        if fr.depth is not None:
            out["depth"] = rel(fr.depth)
            out["depth_type"] = fr.depth_type or "z"
        if fr.mask is not None:
            out["mask"] = rel(fr.mask)
        if fr.meta:
            out["meta"] = dict(fr.meta)
        frames.append(out)
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    if dataset.name is not None:
        doc["name"] = dataset.name
    doc.update(
        classes=list(dataset.classes), is_labeled_3d=bool(dataset.is_labeled_3d), frames=frames
    )
    return doc


def write_unified_json(path: PathLike, dataset: UnifiedDataset, *, indent: int | None = 1) -> None:
    """Writes a dataset (relative paths are rewritten to be relative to the file's folder).

    The output is validated by :func:`parse_unified` before writing, so an invalid dataset raises
    :class:`UnifiedJsonError` instead of producing a file the reader rejects.
    """
    path = pathlib.Path(path)
    doc = to_json_dict(dataset, relative_to=path.parent)
    text = json.dumps(doc, indent=indent, allow_nan=False)
    parse_unified(json.loads(text), path=path)
    atomic_write_text(path, text + "\n")


# =================================================================================================
# Converters
# =================================================================================================
def _image_size(path: pathlib.Path) -> tuple[int, int]:
    """``(height, width)`` of an image, from the PNG / JPEG header (else a full OpenCV decode)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"cannot read image: {exc.strerror or exc}", path=str(path)) from None
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(h), int(w)
    if data[:2] == b"\xff\xd8":  # JPEG: walk the markers to the first start-of-frame
        i = 2
        while i + 9 < len(data) and data[i] == 0xFF:
            marker = data[i + 1]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[i + 5 : i + 9])
                return int(h), int(w)
            i += 2 + struct.unpack(">H", data[i + 2 : i + 4])[0]
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileFormatError("cannot decode image", path=str(path))
    return int(image.shape[0]), int(image.shape[1])


def _kitti_split_dir(root: pathlib.Path) -> pathlib.Path:
    for cand in (root, root / "training"):
        if (cand / "label_2").is_dir() and (cand / "calib").is_dir():
            return cand
    raise FileFormatError("no KITTI object layout (label_2/, calib/, image_2/)", path=str(root))


def from_kitti_object(
    root: PathLike,
    ids: Iterable[str | int] | None = None,
    *,
    classes: Sequence[str] = KITTI_CLASSES,
    class_map: Mapping[str, str] | None = None,
    name: str = "kitti_object",
) -> UnifiedDataset:
    """Converts KITTI object frames (``image_2`` / ``label_2`` / ``calib``) to the unified format.

    KITTI labels are in the **rectified camera 0** frame while ``image_2`` is seen by camera 2,
    ``P2 = K [I | t]`` with ``t = K^-1 P2[:, 3]`` (about 6 cm along x plus millimetres in y, z).
    The converter moves every location into the camera-2 frame, ``location_cam2 = location + t``
    (the cameras are rectified: no rotation, so ``ry`` and the dimensions are unchanged), and the
    camera becomes ``Pinhole(K)``. Projecting a converted box with ``K [I | 0]`` is then exactly
    projecting the label with ``P2``. ``t`` is kept in ``meta["P2_offset"]`` (subtract it to
    return to the KITTI frame), with ``meta["kitti_id"]``.

    Args:
      root: a folder holding ``label_2/``, ``calib/``, ``image_2/`` (or its ``training/``).
      ids: frame ids (ints are zero-padded to 6 digits); None: every label file.
      classes: the classes to keep (after ``class_map``); others are dropped. ``DontCare``
        rows become ``ignore_2d`` regions.
      class_map: optional renaming, e.g. ``{"Car": "car", "Pedestrian": "pedestrian"}``.
      name: the dataset name.

    Returns:
      A 3D-labelled :class:`UnifiedDataset` with ``base_dir`` = the layout folder and image
      paths ``image_2/<id>.png``.

    Raises:
      FileFormatError / LabelError / CalibrationError: missing or malformed KITTI files.
    """
    from jaxvision3d.data import kitti

    split = _kitti_split_dir(pathlib.Path(root))
    if ids is None:
        ids = sorted(p.stem for p in (split / "label_2").glob("*.txt"))
    ids = [f"{int(i):06d}" if isinstance(i, int | np.integer) else str(i) for i in ids]
    keep = set(classes)
    frames = []
    for frame_id in ids:
        calib = kitti.read_calib_file(split / "calib" / f"{frame_id}.txt")
        labels = kitti.read_label_file(split / "label_2" / f"{frame_id}.txt", with_score=False)
        image_rel = f"image_2/{frame_id}.png"
        size = _image_size(split / image_rel)
        P2 = np.asarray(calib.P2, dtype=np.float64)
        K = P2[:, :3]
        t = np.linalg.solve(K, P2[:, 3])
        dont_care = labels.name == "DontCare"
        mapped = np.asarray([(class_map or {}).get(n, n) for n in labels.name], dtype=str)
        sel = ~dont_care & np.isin(mapped, list(keep))
        objs = labels.select(sel)
        box3d = objs.boxes3d.copy()
        box3d[:, :3] += t
        objects_3d = Objects.build(
            mapped[sel],
            box3d,
            objs.bbox,
            np.clip(objs.truncated, 0.0, 1.0),
            np.where(objs.occluded >= 0, objs.occluded, -1),
        )
        frames.append(
            Frame(
                image=image_rel,
                image_size=size,
                camera_params=_pinhole_json(K),
                objects_3d=objects_3d,
                ignore_2d=labels.bbox[dont_care].copy(),
                meta={"kitti_id": frame_id, "P2_offset": t.tolist()},
            )
        )
    return UnifiedDataset(tuple(classes), True, frames, name=name, base_dir=split)


def lidar_boxes_to_camera(boxes_lidar: np.ndarray, T_cam_lidar: np.ndarray) -> np.ndarray:
    """mmdetection3d LiDAR boxes -> KITTI camera boxes.

    Args:
      boxes_lidar: ``(N, 7)`` ``[x, y, z_bottom, l, w, h, yaw]`` in the LiDAR frame (z up; the
        length lies along ``(cos yaw, sin yaw, 0)``), metres / radians.
      T_cam_lidar: (4, 4) LiDAR -> camera (x right, y down, z forward).

    Returns:
      ``(N, 7)`` ``[x, y, z, h, w, l, ry]``: the gravity centre ``c = (x, y, z_bottom + h/2)`` is
      moved into the camera, the bottom centre is ``c_cam + (0, h/2, 0)`` and
      ``ry = atan2(-d_z, d_x)`` for the heading ``d = R_cam_lidar (cos yaw, sin yaw, 0)``. The
      box is thus re-aligned with the camera's y axis; the LiDAR's up axis and the camera's -y
      differ by the camera's mounting tilt (about 1 degree on nuScenes), which this ignores.
    """
    b = np.asarray(boxes_lidar, dtype=np.float64).reshape(-1, 7)
    T = np.asarray(T_cam_lidar, dtype=np.float64)
    centre = b[:, :3].copy()
    centre[:, 2] += b[:, 5] / 2
    c_cam = centre @ T[:3, :3].T + T[:3, 3]
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], -1) @ T[:3, :3].T
    ry = np.arctan2(-heading[:, 2], heading[:, 0])
    bottom = c_cam + np.stack([np.zeros(len(b)), b[:, 5] / 2, np.zeros(len(b))], -1)
    return np.concatenate([bottom, b[:, [5, 4, 3]], ry[:, None]], axis=1)


def from_nuscenes_sample(
    sample_info_json: PathLike,
    data_root: PathLike,
    *,
    cameras: Sequence[str] | None = None,
    min_depth: float = 0.1,
    keep_invalid: bool = False,
    name: str = "nuscenes",
) -> UnifiedDataset:
    """Converts an mmdetection3d-style nuScenes sample (``sample_info.json``) to unified frames.

    The file holds ``metainfo.categories`` ``{name: index}`` and ``sample`` with ``images``
    (per camera ``img_path``, ``cam2img`` 3x3, ``lidar2cam`` 4x4, ``timestamp``),
    ``lidar_points.lidar2ego``, ``ego2global`` and ``instances`` (``bbox_3d`` LiDAR boxes
    ``[x, y, z_bottom, l, w, h, yaw]``, ``bbox_label_3d``, ``bbox_3d_isvalid``). One frame per
    camera: every valid instance is moved into the camera with :func:`lidar_boxes_to_camera`
    (``lidar2cam`` includes the ego motion between the LiDAR and camera timestamps) and kept when
    its centre is at least ``min_depth`` in front of the camera and its projection (edges clipped
    at the near plane, rectangle clipped to the image) has a positive area inside the image; that
    rectangle is the object's ``box_2d``. ``T_world_cam = ego2global @ lidar2ego @ inv(lidar2cam)``
    (the global frame). Images are ``samples/<CAMERA>/<img_path>`` under ``data_root``.

    Args:
      sample_info_json: the JSON file.
      data_root: the folder holding ``samples/``.
      cameras: camera channels to convert (default: all in the file, in file order).
      min_depth: metres.
      keep_invalid: also convert instances with ``bbox_3d_isvalid = false`` (no LiDAR or radar
        point inside; mmdetection3d's training pipeline drops them, its ``cam_instances`` keep
        them).
      name: the dataset name.

    Raises:
      FileFormatError: missing file or keys, malformed matrices, missing images.
    """
    from jaxvision3d.geometry.boxes3d import project_box

    path = pathlib.Path(sample_info_json)
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError("file not found", path=str(path)) from None
    except (OSError, ValueError, RecursionError) as exc:
        reason = "nested too deeply" if isinstance(exc, RecursionError) else exc
        raise FileFormatError(f"cannot read JSON: {reason}", path=str(path)) from None

    def get(obj, key, where):
        if not isinstance(obj, dict) or key not in obj:
            raise FileFormatError(f"missing {where}{key}", path=str(path))
        return obj[key]

    def matrix(v, shape, where):
        try:
            m = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            m = None
        if m is None or m.shape[-2:] != shape[-2:] or m.ndim != 2 or not np.all(np.isfinite(m)):
            raise FileFormatError(
                f"{where}: expected a finite {shape[0]}x{shape[1]} matrix", path=str(path)
            )
        return m

    categories = get(get(info, "metainfo", ""), "categories", "metainfo.")
    label_names = {int(v): str(k) for k, v in categories.items()}
    classes = tuple(label_names[i] for i in sorted(label_names))
    sample = get(info, "sample", "")
    images = get(sample, "images", "sample.")
    lidar2ego = matrix(
        get(get(sample, "lidar_points", "sample."), "lidar2ego", "sample.lidar_points."),
        (4, 4),
        "lidar2ego",
    )
    ego2global = matrix(get(sample, "ego2global", "sample."), (4, 4), "ego2global")
    instances = get(sample, "instances", "sample.")
    rows, labels = [], []
    for i, inst in enumerate(instances):
        if not keep_invalid and not inst.get("bbox_3d_isvalid", True):
            continue
        label = int(get(inst, "bbox_label_3d", f"sample.instances[{i}]."))
        if label not in label_names:
            continue
        box = np.asarray(get(inst, "bbox_3d", f"sample.instances[{i}]."), dtype=np.float64)
        if box.shape != (7,) or not np.all(np.isfinite(box)) or np.any(box[3:6] <= 0):
            raise FileFormatError(
                f"sample.instances[{i}].bbox_3d: expected 7 finite numbers with positive l, w, h",
                path=str(path),
            )
        rows.append(box)
        labels.append(label_names[label])
    boxes_lidar = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    labels_arr = np.asarray(labels, dtype=str)

    root = pathlib.Path(data_root)
    frames = []
    for cam in cameras if cameras is not None else list(images):
        im = get(images, cam, "sample.images.")
        K = matrix(get(im, "cam2img", f"sample.images.{cam}."), (3, 3), f"{cam}.cam2img")
        T_cam_lidar = matrix(
            get(im, "lidar2cam", f"sample.images.{cam}."), (4, 4), f"{cam}.lidar2cam"
        )
        image_rel = f"samples/{cam}/{get(im, 'img_path', f'sample.images.{cam}.')}"
        size = _image_size(root / image_rel)
        boxes = lidar_boxes_to_camera(boxes_lidar, T_cam_lidar)
        P = np.hstack([K, np.zeros((3, 1))])
        rect, valid = project_box(P, boxes, image_size=size, near=min_depth)
        rect, valid = np.asarray(rect, np.float64), np.asarray(valid)
        centre_z = boxes[:, 2]
        area = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
        keep = valid & (centre_z >= min_depth) & (area > 0)
        T_world_cam = ego2global @ lidar2ego @ _rigid_inverse(T_cam_lidar)
        frames.append(
            Frame(
                image=image_rel,
                image_size=size,
                camera_params=_pinhole_json(K),
                objects_3d=Objects.build(labels_arr[keep], boxes[keep], rect[keep]),
                T_world_cam=T_world_cam,
                sequence=str(pathlib.Path(image_rel).name.split("__")[0]),
                timestamp=float(im["timestamp"]) if "timestamp" in im else None,
                meta={"camera": cam, "sample_token": sample.get("token")},
            )
        )
    return UnifiedDataset(classes, True, frames, name=name, base_dir=root)


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out
