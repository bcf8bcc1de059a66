"""Cityscapes-3D detection score (DS), following cityscapesscripts 2.3.0 ``evalObjectDetection3d``.

Semantics (``reference/EVAL_PROTOCOLS.md`` §4), re-implemented from the protocol description; no
code of the reference is reproduced:

1. **Matching**, per image and class, for each of the score thresholds
   ``np.arange(0, 1.01, 1 / num_conf)`` (51 for ``num_conf = 50``): predictions with
   ``score >= threshold`` are matched greedily on 2D IoU (amodal boxes by default) with the
   **+1-pixel** convention (``area = (x2 - x1 + 1) (y2 - y1 + 1)``, ``1e-10`` added to the union):
   repeatedly the largest IoU ``> min_iou`` (first in row-major order on ties) becomes a TP and its
   row and column are removed. The *predicted* amodal box is always **recomputed** from the
   predicted 3D box and the GT camera (:func:`amodal_box_2d`); the GT amodal box is taken from the
   json. An unmatched prediction whose **modal** box overlaps an ignore region by
   ``|pred ∩ ignore| / |pred| > min_iou`` (+1 px as well) is dropped; one region may absorb many.
2. **AP**: over the thresholds, ``precision = TP / (TP + FP)`` and ``recall = TP / (TP + FN)``
   (both 0 when ``TP = 0``), summed over images; the (recall, precision) points sorted by recall,
   padded with (0, 0) in front and (1, 0) at the end, the precision made non-increasing from the
   right, and AP = ``sum (r_i - r_{i-1}) p_i`` over the indices where recall changes.
3. **Working point**: the first threshold maximising ``precision x recall`` (0 when all products
   are 0), unless a fixed ``working_confidence`` is given (snapped to the next threshold >= it).
4. **True-positive metrics** at the working point, binned by the GT's BEV distance
   ``int(sqrt(x^2 + y^2))`` into ``step_size`` bins (``int(d / step) * step``); TPs with
   ``d >= max_depth`` are skipped:

   * ``BEVCD`` (reference: ``Center_Dist``) = ``1 - min(|Δ(x, y)| / max_depth, 1)``;
   * ``SizeSim`` (``Size_Similarity``) = ``prod over (l, w, h) of min(d / d', d' / d)``;
   * ``YawSim`` (``OS_Yaw``) = ``(1 + cos Δyaw) / 2``;
   * ``PRSim`` (``OS_Pitch_Roll``) = ``0.5 + (cos Δpitch + cos Δroll) / 4``,

   with the angles of :func:`yaw_pitch_roll` (pyquaternion's ``yaw_pitch_roll``). Each is reduced
   to an "AUC" = the mean over the bins that hold data of the per-bin means, and **0 when at most
   one bin holds data**.
5. ``DS = AP x (BEVCD + SizeSim + YawSim + PRSim) / 4`` per class; ``mDS`` (and ``mAP``,
   ``mBEVCD``, ...) = the mean over the evaluated classes that have at least one GT object.

Coordinates: 3D boxes are in ISO 8855 vehicle coordinates (x forward, y left, z up, metres;
origin on the ground below the rear axle), ``dimensions = (length, width, height)`` along the box's
(x, y, z), ``rotation = (qw, qx, qy, qz)``; ``sensor_T_ISO_8855`` (3 x 4) maps vehicle to camera
coordinates with the same axis orientation; the image frame has u right, v down, pixels as in the
reference (no half-pixel shift). 2D boxes in the json are ``[x, y, w, h]`` pixels.

Deliberate differences from the reference (stricter input checking; the numbers are the same on
valid input): malformed objects raise :class:`~jaxvision3d.errors.LabelError` instead of being
skipped; GT objects need no ``"score"`` and GT files no ``"ignore"`` key; a GT image without a
prediction is an error unless ``allow_missing=True`` (the reference treats it as empty); a json file
name without ``_`` keys on its whole stem (the reference drops its last character).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from jaxvision3d.errors import FileFormatError, Jaxvision3dError, LabelError, ShapeError

__all__ = [
    "DEFAULT_LABELS",
    "CsCamera",
    "CsBox3d",
    "CsGroundTruth",
    "Cityscapes3dResult",
    "parse_gt",
    "parse_prediction",
    "image_key",
    "load_gt_folder",
    "load_prediction_folder",
    "quaternion_to_matrix",
    "yaw_pitch_roll",
    "box_corners",
    "amodal_box_2d",
    "iou_matrix",
    "ignore_overlap_matrix",
    "greedy_match",
    "score_thresholds",
    "evaluate_cityscapes3d_detailed",
    "evaluate_cityscapes3d",
    "evaluate_cityscapes3d_folders",
]

DEFAULT_LABELS = ("car", "truck", "bus", "train", "motorcycle", "bicycle")
"""The reference's default evaluated classes."""

_CAMERA_PLANE_Z = 0.01  # m; corners closer than this to the image plane are clipped away
_EPS_AREA = 1e-10  # added to IoU / overlap denominators, as the reference
_TP_METRICS = ("BEVCD", "SizeSim", "YawSim", "PRSim")

# Corner order (vehicle frame offsets / (l/2, w/2, h/2)): back-left-bottom, back-right-bottom,
# front-right-bottom, front-left-bottom, then the same four on top.
_CORNER_SIGNS = np.array(
    [
        [-1, 1, -1],
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, 1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
    ],
    dtype=np.float64,
)
_BOX_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Data structures and parsing
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CsCamera:
    """Pinhole camera of one Cityscapes image.

    Attributes:
      fx, fy: focal lengths [px].
      u0, v0: principal point [px].
      sensor_T_ISO_8855: ``(3, 4)`` vehicle (ISO 8855) -> camera transform, camera axes as ISO 8855.
      width, height: image size [px] used to clip amodal boxes (the reference fixes 2048 x 1024).
    """

    fx: float
    fy: float
    u0: float
    v0: float
    sensor_T_ISO_8855: np.ndarray
    width: int = 2048
    height: int = 1024


@dataclasses.dataclass(frozen=True)
class CsBox3d:
    """One 3D box as in the Cityscapes-3D json.

    Attributes:
      label: class name.
      center: ``(3,)`` box centre in ISO 8855 vehicle coordinates [m].
      dims: ``(3,)`` (length, width, height) [m], all > 0.
      rotation: ``(4,)`` quaternion (qw, qx, qy, qz), not necessarily normalised.
      amodal: ``(4,)`` amodal 2D box ``[x, y, w, h]`` [px] from the json.
      modal: ``(4,)`` modal 2D box ``[x, y, w, h]`` [px] (the amodal box when the json has none).
      score: confidence in [0, 1] (1 for GT objects without a score).
    """

    label: str
    center: np.ndarray
    dims: np.ndarray
    rotation: np.ndarray
    amodal: np.ndarray
    modal: np.ndarray
    score: float = 1.0


@dataclasses.dataclass(frozen=True)
class CsGroundTruth:
    """Ground truth of one image: camera, objects, ignore regions (``(K, 4)`` ``[x, y, w, h]``)."""

    camera: CsCamera
    objects: tuple[CsBox3d, ...]
    ignores: np.ndarray


def _vector(value, n: int, what: str, path, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise LabelError(f"{where}: {what} must be {n} numbers, got {value!r}", path=path) from None
    if arr.shape != (n,):
        raise LabelError(f"{where}: {what} must be {n} numbers, got {value!r}", path=path)
    if not np.all(np.isfinite(arr)):
        raise LabelError(f"{where}: {what} has non-finite values {value!r}", path=path)
    return arr


def _get(d: Any, key: str, path, where: str):
    if not isinstance(d, Mapping):
        raise LabelError(f"{where} must be a json object, got {type(d).__name__}", path=path)
    if key not in d:
        raise LabelError(f"{where}: missing key {key!r}", path=path)
    return d[key]


def _parse_box(obj: Any, *, path, where: str, require_score: bool) -> CsBox3d:
    label = _get(obj, "label", path, where)
    if not isinstance(label, str):
        raise LabelError(f"{where}: label must be a string, got {label!r}", path=path)
    box2d = _get(obj, "2d", path, where)
    amodal = _vector(_get(box2d, "amodal", path, where + ".2d"), 4, "2d.amodal", path, where)
    modal = amodal
    if isinstance(box2d, Mapping) and "modal" in box2d:
        modal = _vector(box2d["modal"], 4, "2d.modal", path, where)
    box3d = _get(obj, "3d", path, where)
    center = _vector(_get(box3d, "center", path, where + ".3d"), 3, "3d.center", path, where)
    dims = _vector(_get(box3d, "dimensions", path, where + ".3d"), 3, "3d.dimensions", path, where)
    if np.any(dims <= 0):
        raise LabelError(f"{where}: 3d.dimensions must be > 0, got {dims.tolist()}", path=path)
    rot = _vector(_get(box3d, "rotation", path, where + ".3d"), 4, "3d.rotation", path, where)
    if not np.linalg.norm(rot) > 0:
        raise LabelError(f"{where}: 3d.rotation is the zero quaternion", path=path)
    if require_score or "score" in obj:
        score = _get(obj, "score", path, where)
        if (
            isinstance(score, bool)
            or not isinstance(score, int | float)
            or not math.isfinite(score)
        ):
            raise LabelError(f"{where}: score must be a finite number, got {score!r}", path=path)
        score = float(score)
    else:
        score = 1.0
    return CsBox3d(label, center, dims, rot, amodal, modal, score)


def parse_gt(data: Mapping, *, path: str | None = None) -> CsGroundTruth:
    """Parses one GT json (already decoded) of the official layout.

    Args:
      data: ``{"sensor": {fx, fy, u0, v0, sensor_T_ISO_8855}, "objects": [...],
        "ignore": [{"2d": [x, y, w, h]}, ...]}``; ``"ignore"`` may be absent.
      path: file name for error messages.

    Returns:
      The parsed :class:`CsGroundTruth` (objects of every label are kept).

    Raises:
      LabelError: a missing key or a malformed value (named with its json location).
    """
    sensor = _get(data, "sensor", path, "GT")
    cam = {}
    for key in ("fx", "fy", "u0", "v0"):
        v = _get(sensor, key, path, "sensor")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise LabelError(f"sensor.{key} must be a finite number, got {v!r}", path=path)
        cam[key] = float(v)
    if cam["fx"] <= 0 or cam["fy"] <= 0:
        raise LabelError(
            f"sensor focal lengths must be > 0, got {cam['fx']}, {cam['fy']}", path=path
        )
    try:
        T = np.asarray(_get(sensor, "sensor_T_ISO_8855", path, "sensor"), dtype=np.float64)
    except (TypeError, ValueError):
        raise LabelError("sensor.sensor_T_ISO_8855 must be a 3 x 4 matrix", path=path) from None
    if T.shape != (3, 4) or not np.all(np.isfinite(T)):
        raise LabelError(
            f"sensor.sensor_T_ISO_8855 must be a finite 3 x 4 matrix, got shape {T.shape}",
            path=path,
        )
    objects = _get(data, "objects", path, "GT")
    if not isinstance(objects, list):
        raise LabelError("'objects' must be a list", path=path)
    boxes = tuple(
        _parse_box(o, path=path, where=f"objects[{i}]", require_score=False)
        for i, o in enumerate(objects)
    )
    ignores = data.get("ignore", [])
    if not isinstance(ignores, list):
        raise LabelError("'ignore' must be a list", path=path)
    ign = [
        _vector(_get(g, "2d", path, f"ignore[{i}]"), 4, "2d", path, f"ignore[{i}]")
        for i, g in enumerate(ignores)
    ]
    return CsGroundTruth(
        CsCamera(cam["fx"], cam["fy"], cam["u0"], cam["v0"], T),
        boxes,
        np.asarray(ign, dtype=np.float64).reshape(-1, 4),
    )


def parse_prediction(data: Mapping | Sequence, *, path: str | None = None) -> tuple[CsBox3d, ...]:
    """Parses one prediction json (``{"objects": [...]}``, or the bare list of objects).

    Every object needs ``"label"``, ``"score"``, ``"2d": {"amodal": ...}`` (``"modal"`` optional)
    and ``"3d"``; the amodal box is replaced during evaluation by the projection of the 3D box.

    Raises:
      LabelError: a missing key or a malformed value.
    """
    objects = data if isinstance(data, list) else _get(data, "objects", path, "prediction")
    if not isinstance(objects, list):
        raise LabelError("'objects' must be a list", path=path)
    return tuple(
        _parse_box(o, path=path, where=f"objects[{i}]", require_score=True)
        for i, o in enumerate(objects)
    )


def image_key(path: str | pathlib.Path) -> str:
    """Image key of a json file: its name up to the last ``_`` (the whole stem if it has none).

    ``aachen_000000_000019_gtBbox3d.json`` -> ``aachen_000000_000019``.
    """
    name = pathlib.Path(path).name
    cut = name.rfind("_")
    return name[:cut] if cut >= 0 else pathlib.Path(name).stem


def _load_folder(folder, parse) -> dict:
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise FileFormatError("folder not found", path=str(folder))
    out: dict = {}
    origin: dict[str, pathlib.Path] = {}
    for p in sorted(folder.rglob("*.json")):
        if p.name == "results.json":  # the reference's own output file
            continue
        key = image_key(p)
        if key in out:
            raise FileFormatError(f"image key {key!r} also used by {origin[key]}", path=str(p))
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise FileFormatError(
                f"invalid json: {exc.msg}", path=str(p), line=exc.lineno
            ) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise FileFormatError(f"cannot read: {exc}", path=str(p)) from None
        out[key] = parse(data, path=str(p))
        origin[key] = p
    return out


def load_gt_folder(folder: str | pathlib.Path) -> dict[str, CsGroundTruth]:
    """Loads every ``*.json`` under ``folder`` (recursively, ``results.json`` excluded) as GT.

    Returns:
      ``{image_key: CsGroundTruth}``.
    """
    return _load_folder(folder, parse_gt)


def load_prediction_folder(folder: str | pathlib.Path) -> dict[str, tuple[CsBox3d, ...]]:
    """Loads every ``*.json`` under ``folder`` (recursively) as predictions: ``{key: boxes}``."""
    return _load_folder(folder, parse_prediction)


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def _unit_quaternion(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ShapeError(f"quaternion must have shape (4,), got {q.shape}")
    n = np.linalg.norm(q)
    if not (np.isfinite(n) and n > 0):
        raise Jaxvision3dError(f"quaternion {q.tolist()} cannot be normalised")
    return q / n


def quaternion_to_matrix(q) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of the quaternion ``(qw, qx, qy, qz)`` (normalised first)."""
    w, x, y, z = _unit_quaternion(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_pitch_roll(q) -> np.ndarray:
    """Yaw, pitch, roll [rad] of ``(qw, qx, qy, qz)`` as pyquaternion's ``yaw_pitch_roll``.

    ``yaw = atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))``, ``pitch = asin(2 (w y + z x))`` (argument
    clipped to [-1, 1], where pyquaternion would return NaN from rounding),
    ``roll = atan2(2 (w x - y z), 1 - 2 (x^2 + y^2))``, after normalisation. These are the angles
    the reference compares; for a rotation about z alone, ``yaw`` is its angle.
    """
    w, x, y, z = _unit_quaternion(q)
    yaw = math.atan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))
    pitch = math.asin(min(1.0, max(-1.0, 2 * (w * y + z * x))))
    roll = math.atan2(2 * (w * x - y * z), 1 - 2 * (x * x + y * y))
    return np.array([yaw, pitch, roll])


def box_corners(box: CsBox3d) -> np.ndarray:
    """``(8, 3)`` corners of ``box`` in vehicle coordinates [m], reference corner order."""
    offsets = _CORNER_SIGNS * (np.asarray(box.dims, dtype=np.float64) / 2.0)
    return offsets @ quaternion_to_matrix(box.rotation).T + np.asarray(box.center, np.float64)


def amodal_box_2d(box: CsBox3d, camera: CsCamera) -> np.ndarray:
    """Amodal 2D box ``[x1, y1, x2, y2]`` [px] of a 3D box, as the reference recomputes it.

    The corners are moved to the camera (``sensor_T_ISO_8855``), turned to image axes
    (x right = -y, y down = -z, z forward = x) and the box is clipped by the plane ``z = 0.01 m``:
    corners in front of it are kept and every box edge crossing it contributes its crossing point.
    The kept points are projected with the pinhole model, and the extent is clipped to
    ``[0, width - 1] x [0, height - 1]``; a box entirely behind the plane gives ``[0, 0, 0, 0]``.
    """
    T = np.asarray(camera.sensor_T_ISO_8855, dtype=np.float64)
    pts = box_corners(box) @ T[:, :3].T + T[:, 3]
    pts = np.stack([-pts[:, 1], -pts[:, 2], pts[:, 0]], axis=1)  # ISO camera -> image axes
    front = pts[:, 2] > _CAMERA_PLANE_Z
    kept = [pts[i] for i in range(8) if front[i]]
    for a, b in _BOX_EDGES:
        if front[a] != front[b]:
            p, n = (pts[b], pts[a]) if front[a] else (pts[a], pts[b])  # p behind, n in front
            delta = p - n
            kept.append(p + ((_CAMERA_PLANE_Z - p[2]) / delta[2]) * delta)
    if not kept:
        return np.zeros(4)
    k = np.asarray(kept)
    u = (camera.fx * k[:, 0] + camera.u0 * k[:, 2]) / k[:, 2]
    v = (camera.fy * k[:, 1] + camera.v0 * k[:, 2]) / k[:, 2]
    w1, h1 = camera.width - 1, camera.height - 1
    x1 = min(w1, max(0.0, float(u.min())))
    y1 = min(h1, max(0.0, float(v.min())))
    x2 = min(w1, max(0.0, float(u.max())))
    y2 = min(h1, max(0.0, float(v.max())))
    # Stored as [x, y, w, h] and read back, as the reference does (same rounding).
    return _xywh_to_xyxy(np.array([x1, y1, x2 - x1, y2 - y1]))


def _xywh_to_xyxy(b) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    return np.concatenate([b[..., :2], b[..., :2] + b[..., 2:]], axis=-1)


def _as_boxes(b) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ShapeError(f"boxes must be (N, 4) [x1, y1, x2, y2], got {b.shape}")
    return b


def _area_px(b: np.ndarray) -> np.ndarray:
    return (b[:, 2] - b[:, 0] + 1) * (b[:, 3] - b[:, 1] + 1)


def _intersection_px(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.maximum(hi - lo + 1, 0)
    return wh[..., 0] * wh[..., 1]


def iou_matrix(gt_boxes, pred_boxes) -> np.ndarray:
    """Pairwise 2D IoU with the +1-pixel convention.

    Args:
      gt_boxes: ``(M, 4)`` ``[x1, y1, x2, y2]`` [px] (inclusive pixel bounds).
      pred_boxes: ``(N, 4)`` likewise.

    Returns:
      ``(M, N)`` IoU; the union carries ``+1e-10`` as in the reference.
    """
    a, b = _as_boxes(gt_boxes), _as_boxes(pred_boxes)
    inter = _intersection_px(a, b)
    return inter / (_area_px(a)[:, None] + _area_px(b)[None, :] - inter + _EPS_AREA)


def ignore_overlap_matrix(ignore_boxes, pred_boxes) -> np.ndarray:
    """``(K, N)`` fraction of each predicted box covered by each ignore region (+1 px convention).

    Args:
      ignore_boxes: ``(K, 4)`` ``[x1, y1, x2, y2]`` [px].
      pred_boxes: ``(N, 4)`` ``[x1, y1, x2, y2]`` [px] (the reference uses modal boxes).
    """
    a, b = _as_boxes(ignore_boxes), _as_boxes(pred_boxes)
    return _intersection_px(a, b) / (_area_px(b)[None, :] + _EPS_AREA)


def greedy_match(iou, min_iou: float) -> list[tuple[int, int]]:
    """Greedy one-to-one matching: repeatedly take the largest entry ``> min_iou``.

    Ties go to the first entry in row-major order; the chosen row and column are then removed.

    Args:
      iou: ``(M, N)`` similarity matrix.
      min_iou: strict lower bound for a match.

    Returns:
      ``[(row, col), ...]`` in the order matched.
    """
    m = np.array(iou, dtype=np.float64, copy=True)
    if m.ndim != 2:
        raise ShapeError(f"iou must be a matrix, got shape {m.shape}")
    pairs: list[tuple[int, int]] = []
    if m.size == 0:
        return pairs
    while True:
        flat = int(np.argmax(m))
        r, c = divmod(flat, m.shape[1])
        if not m[r, c] > min_iou:
            return pairs
        pairs.append((r, c))
        m[r, :] = 0.0
        m[:, c] = 0.0


def score_thresholds(num_conf: int = 50) -> np.ndarray:
    """The reference's score thresholds ``np.arange(0, 1.01, 1 / num_conf)`` (51 for 50)."""
    return np.arange(0.0, 1.01, 1.0 / num_conf)


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Cityscapes3dResult:
    """Everything the evaluation computes.

    Attributes:
      metrics: flat ``{name: float}`` with ``cityscapes3d/<label>/{AP, BEVCD, SizeSim, YawSim,
        PRSim, DS, working_confidence, num_gt}`` and ``cityscapes3d/{mAP, mBEVCD, mSizeSim,
        mYawSim, mPRSim, mDS}`` (means over labels with GT; NaN when no label has GT).
      thresholds: ``(T,)`` score thresholds.
      precision: ``{label: (T,) precision per threshold}``.
      recall: ``{label: (T,) recall per threshold}``.
      per_depth: ``{label: {metric: {bin_start_m: (mean, count)}}}`` at the working point.
    """

    metrics: dict[str, float]
    thresholds: np.ndarray
    precision: dict[str, np.ndarray]
    recall: dict[str, np.ndarray]
    per_depth: dict[str, dict[str, dict[int, tuple[float, int]]]]


def _average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    order = np.argsort(recall, kind="stable")
    r = np.concatenate([[0.0], recall[order], [1.0]])
    p = np.concatenate([[0.0], precision[order], [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    idx = np.flatnonzero(r[1:] != r[:-1]) + 1
    return float(np.sum((r[idx] - r[idx - 1]) * p[idx]))


def _snap_working_confidence(cw: float, thresholds: np.ndarray) -> float:
    if cw in thresholds:
        return float(cw)
    if cw < 0.0:
        return 0.0
    if cw > 1.0:
        return 1.0
    return float(min(t for t in thresholds if t >= cw))


def _match_image(gt, preds, label, thresholds, *, min_iou, matching):
    """Per threshold: (tp pairs [(gt_i, pred_i)], #fp, #fn) for one image and label."""
    gi = [i for i, o in enumerate(gt.objects) if o.label == label]
    pi = [i for i, o in enumerate(preds["boxes"]) if o.label == label]
    key = "amodal" if matching == "amodal" else "modal"
    g_boxes = np.array([_xywh_to_xyxy(getattr(gt.objects[i], key)) for i in gi]).reshape(-1, 4)
    if matching == "amodal":
        p_boxes = np.array([preds["amodal"][i] for i in pi]).reshape(-1, 4)
    else:
        p_boxes = np.array([_xywh_to_xyxy(preds["boxes"][i].modal) for i in pi]).reshape(-1, 4)
    p_modal = np.array([_xywh_to_xyxy(preds["boxes"][i].modal) for i in pi]).reshape(-1, 4)
    scores = np.array([preds["boxes"][i].score for i in pi])
    full_iou = iou_matrix(g_boxes, p_boxes)
    ign = _xywh_to_xyxy(gt.ignores).reshape(-1, 4)
    if len(ign) and len(pi):
        ignorable = np.max(ignore_overlap_matrix(ign, p_modal), axis=0) > min_iou
    else:
        ignorable = np.zeros(len(pi), dtype=bool)
    out = []
    for s in thresholds:
        cols = np.flatnonzero(scores >= s)
        pairs = greedy_match(full_iou[:, cols], min_iou) if len(cols) else []
        matched = {int(cols[c]) for _, c in pairs}
        unmatched = [c for c in cols if int(c) not in matched]
        fp = int(sum(1 for c in unmatched if not ignorable[c]))
        tp_pairs = [(gi[r], pi[int(cols[c])]) for r, c in pairs]
        out.append((tp_pairs, fp, len(gi) - len(pairs)))
    return out


def _auc(bins: dict[int, list[float]]) -> tuple[float, dict[int, tuple[float, int]]]:
    per = {d: (float(sum(v) / len(v)), len(v)) for d, v in bins.items() if v}
    if len(per) > 1:
        return float(np.mean([m for m, _ in per.values()])), per
    return 0.0, per


def _normalise_inputs(gts, preds, *, allow_missing: bool):
    gt_parsed: dict[str, CsGroundTruth] = {}
    for k, v in gts.items():
        gt_parsed[k] = v if isinstance(v, CsGroundTruth) else parse_gt(v, path=str(k))
    pred_parsed: dict[str, tuple[CsBox3d, ...]] = {}
    for k, v in preds.items():
        if isinstance(v, Mapping) or (isinstance(v, list) and v and isinstance(v[0], Mapping)):
            pred_parsed[k] = parse_prediction(v, path=str(k))
        else:
            boxes = tuple(v)
            for i, b in enumerate(boxes):
                if not isinstance(b, CsBox3d):
                    raise LabelError(f"prediction {i} of {k!r} is not a CsBox3d", path=str(k))
            pred_parsed[k] = boxes
    missing = [k for k in gt_parsed if k not in pred_parsed]
    if missing and not allow_missing:
        shown = ", ".join(missing[:20]) + (" ..." if len(missing) > 20 else "")
        raise FileFormatError(
            f"{len(missing)} of {len(gt_parsed)} GT image(s) have no prediction: {shown} "
            "(pass allow_missing=True to count them as empty, as the reference does)"
        )
    return gt_parsed, pred_parsed


def evaluate_cityscapes3d_detailed(
    gts: Mapping[str, CsGroundTruth | Mapping],
    preds: Mapping[str, Sequence[CsBox3d] | Mapping | list],
    *,
    labels: Iterable[str] = DEFAULT_LABELS,
    min_iou: float = 0.7,
    max_depth: int = 100,
    step_size: int = 5,
    matching: str = "amodal",
    working_confidence: float | None = None,
    num_conf: int = 50,
    allow_missing: bool = False,
) -> Cityscapes3dResult:
    """Cityscapes-3D detection score with all intermediate results (see the module docstring).

    Args:
      gts: ``{image_key: CsGroundTruth or the decoded GT json}``.
      preds: ``{image_key: boxes, or the decoded prediction json}``; keys without GT are ignored.
      labels: evaluated classes (objects of other classes are dropped).
      min_iou: strict IoU bound for a match, also the ignore-overlap bound.
      max_depth: TPs with GT BEV distance ``>= max_depth`` [m] are left out of the TP metrics.
      step_size: depth bin size [m].
      matching: ``"amodal"`` (default) or ``"modal"`` 2D boxes for matching.
      working_confidence: fixed working score; ``None`` (or -1) picks the best precision x recall.
      num_conf: number of threshold steps (``num_conf + 1`` thresholds).
      allow_missing: a GT image without predictions counts as empty instead of raising.

    Returns:
      A :class:`Cityscapes3dResult`.
    """
    if matching not in ("amodal", "modal"):
        raise Jaxvision3dError(f"matching must be 'amodal' or 'modal', got {matching!r}")
    if not (0 <= min_iou < 1):
        raise Jaxvision3dError(f"min_iou must be in [0, 1), got {min_iou}")
    if step_size <= 0 or max_depth <= 0:
        raise Jaxvision3dError(
            f"need max_depth > 0 and step_size > 0, got {max_depth}, {step_size}"
        )
    labels = tuple(labels)
    gts_p, preds_p = _normalise_inputs(gts, preds, allow_missing=allow_missing)
    thresholds = score_thresholds(num_conf)
    cw_fixed = None
    if working_confidence is not None and working_confidence != -1:
        cw_fixed = _snap_working_confidence(float(working_confidence), thresholds)

    keys = list(gts_p)
    images = {}
    for k in keys:
        gt = gts_p[k]
        boxes = tuple(b for b in preds_p.get(k, ()) if b.label in labels)
        amodal = [amodal_box_2d(b, gt.camera) for b in boxes] if matching == "amodal" else None
        images[k] = {"boxes": boxes, "amodal": amodal}

    metrics: dict[str, float] = {}
    precision_out: dict[str, np.ndarray] = {}
    recall_out: dict[str, np.ndarray] = {}
    per_depth_out: dict[str, dict] = {}
    accepted: list[str] = []
    for label in labels:
        num_gt = sum(1 for k in keys for o in gts_p[k].objects if o.label == label)
        per_image = {
            k: _match_image(
                gts_p[k], images[k], label, thresholds, min_iou=min_iou, matching=matching
            )
            for k in keys
        }
        prec = np.zeros(len(thresholds))
        rec = np.zeros(len(thresholds))
        for t in range(len(thresholds)):
            tp = sum(len(per_image[k][t][0]) for k in keys)
            fp = sum(per_image[k][t][1] for k in keys)
            fn = sum(per_image[k][t][2] for k in keys)
            if tp > 0:
                prec[t] = tp / (tp + fp)
                rec[t] = tp / (tp + fn)
        ap = _average_precision(rec, prec)
        if cw_fixed is None:
            prod = prec * rec
            t_work = int(np.argmax(prod)) if prod.max() > 0 else 0
        else:
            t_work = int(np.argmin(np.abs(thresholds - cw_fixed)))
        cw = float(thresholds[t_work])

        bins = {m: {d: [] for d in range(0, max_depth + 1, step_size)} for m in _TP_METRICS}
        for k in keys:
            for gi, pi in per_image[k][t_work][0]:
                g = gts_p[k].objects[gi]
                p = images[k]["boxes"][pi]
                dist = int(np.sqrt(g.center[0] ** 2 + g.center[1] ** 2))
                if dist >= max_depth:
                    continue
                d = int(dist / step_size) * step_size
                dxy = math.sqrt((g.center[0] - p.center[0]) ** 2 + (g.center[1] - p.center[1]) ** 2)
                ypr_g, ypr_p = yaw_pitch_roll(g.rotation), yaw_pitch_roll(p.rotation)
                bins["BEVCD"][d].append(1.0 - min(dxy / float(max_depth), 1.0))
                bins["SizeSim"][d].append(
                    float(np.prod(np.minimum(g.dims / p.dims, p.dims / g.dims)))
                )
                bins["YawSim"][d].append((1.0 + math.cos(ypr_g[0] - ypr_p[0])) / 2.0)
                bins["PRSim"][d].append(
                    0.5 + (math.cos(ypr_g[1] - ypr_p[1]) + math.cos(ypr_g[2] - ypr_p[2])) / 4.0
                )
        per_depth_out[label] = {}
        values = {"AP": ap}
        for m in _TP_METRICS:
            values[m], per_depth_out[label][m] = _auc(bins[m])
        values["DS"] = ap * sum(values[m] for m in _TP_METRICS) / 4.0
        for m, v in values.items():
            metrics[f"cityscapes3d/{label}/{m}"] = float(v)
        metrics[f"cityscapes3d/{label}/working_confidence"] = cw
        metrics[f"cityscapes3d/{label}/num_gt"] = float(num_gt)
        precision_out[label], recall_out[label] = prec, rec
        if num_gt > 0:
            accepted.append(label)
    for m in ("AP", *_TP_METRICS, "DS"):
        vals = [metrics[f"cityscapes3d/{lab}/{m}"] for lab in accepted]
        metrics[f"cityscapes3d/m{m}"] = float(np.mean(vals)) if vals else float("nan")
    return Cityscapes3dResult(metrics, thresholds, precision_out, recall_out, per_depth_out)


def evaluate_cityscapes3d(gts, preds, **kwargs) -> dict[str, float]:
    """Flat metrics dict of :func:`evaluate_cityscapes3d_detailed` (same arguments)."""
    return evaluate_cityscapes3d_detailed(gts, preds, **kwargs).metrics


def evaluate_cityscapes3d_folders(
    gt_dir: str | pathlib.Path, pred_dir: str | pathlib.Path, **kwargs
) -> dict[str, float]:
    """Evaluates folders of per-image jsons (official layout), matched by :func:`image_key`.

    Args:
      gt_dir: folder of GT jsons (recursive).
      pred_dir: folder of prediction jsons (recursive).
      **kwargs: options of :func:`evaluate_cityscapes3d_detailed`.

    Returns:
      The flat metrics dict.
    """
    gts = load_gt_folder(gt_dir)
    if not gts:
        raise FileFormatError("no GT *.json found", path=str(gt_dir))
    return evaluate_cityscapes3d(gts, load_prediction_folder(pred_dir), **kwargs)
