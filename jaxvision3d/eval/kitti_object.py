"""The official KITTI object evaluation: 2D bbox, AOS, BEV and 3D AP (AP11 and AP40).

Reproduces the protocol of the KITTI devkit (``evaluate_object.cpp``) and of its python ports
(traveller59 / OpenPCDet ``kitti_object_eval_python``, ``get_official_eval_result``), as described
in ``reference/EVAL_PROTOCOLS.md`` §1.2, to every printed digit:

* **Difficulty** (cumulative): a GT counts for easy / moderate / hard if occluded <= 0 / 1 / 2,
  truncated <= 0.15 / 0.30 / 0.50 and its 2D height is above 40 / 25 / 25 px. By default a GT with
  ``height <= MIN_HEIGHT`` is ignored (official devkit and the python ports);
  ``height_convention="prclibo"`` ignores it only for ``height < MIN_HEIGHT`` (prclibo's offline
  C++ tool). Other GTs are "ignored": neither TP nor FN; a detection matched to one is neither TP
  nor FP.
* **Classes**: compared case-insensitively; Van GTs are ignored for Car, Person_sitting for
  Pedestrian; any other class is skipped (so a Car detection on a Truck is a Car FP).
* **Small detections** (2D height < MIN_HEIGHT, any class) are ignored: never FP; a GT matched
  only by one is neither TP nor FN.
* **Matching** per image with GTs in file order and ``overlap > min_overlap``: the threshold pass
  gives each GT the unassigned detection with the highest score; the precision/recall pass, for
  each score threshold, the one with the largest overlap among non-ignored detections (falling
  back to the first ignored one). Unassigned detections are FPs unless a DontCare region covers
  more than ``min_overlap`` of their area (2D bbox metric only).
* **Recall sampling**: 41 score thresholds chosen from the sorted TP scores (``getThresholds``),
  precision max-filtered from the right; ``AP11`` averages positions 0, 4, .., 40 and ``AP40``
  positions 1..40 (``*_R40``). The small-n_gt quirk is kept: with n_gt <= 40 every TP score is a
  threshold, so a perfect detector scores ``AP40 = 100 (n_gt - 1) / 40``.
* **AOS**: each TP adds ``(1 + cos(alpha_gt - alpha_det)) / 2``; computed with the 2D matching
  when the detections carry alpha (first non-empty frame's first alpha != -10).
* **Overlaps** (Car, Pedestrian, Cyclist): strict 0.7 / 0.5 / 0.5 for all metrics, loose bbox
  0.7 / 0.5 / 0.5 and BEV / 3D 0.5 / 0.25 / 0.25.

Where the references differ, the python port is followed: every listed frame is evaluated (a
missing result file is an empty frame, with a warning, instead of the C++ tool skipping the
frame) and a class without detections still scores 0.

IoUs: BEV and 3D come from :mod:`jaxvision3d.geometry.iou` (float32, like the python port's
``rotate_iou``), computed for all frames in a few padded, jitted calls; the 2D IoU and the
DontCare coverage are computed here in float64 with the devkit's arithmetic (both references use
double precision there, and the ``> min_overlap`` decisions must match theirs bit for bit).

Matching is vectorised: the qualifying (GT, detection) pairs are split into connected components
(GTs compete only for detections within their component), the components are padded into a few
dense batches and the per-GT greedy loop runs over all components and all 41 score thresholds at
once.

Usage::

    from jaxvision3d.eval import kitti_object as ko
    gt, dt, ids = ko.read_eval_folders("label_2", "results", split="val.txt")
    metrics = ko.evaluate(gt, dt)            # {"Car/3d/moderate/AP40@0.7": 12.3, ...}
    print(ko.format_table(metrics))          # the official printout

    python -m jaxvision3d.eval.kitti_object --gt label_2 --pred results --split val.txt \
        --json m.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from jaxvision3d.data.kitti import KittiObjects, read_label_folder, read_split_file
from jaxvision3d.errors import LabelError, ShapeError

__all__ = [
    "evaluate",
    "evaluate_detailed",
    "format_table",
    "get_official_eval_result",
    "read_eval_folders",
    "get_thresholds",
    "DEFAULT_CLASSES",
    "DEFAULT_OVERLAPS",
    "DEFAULT_NEIGHBOURS",
    "DIFFICULTIES",
    "METRICS",
    "MIN_HEIGHT",
    "KITTI_CLASSES",
    "MAX_OBJECTS_PER_FRAME",
    "MAX_OCCLUSION",
    "MAX_TRUNCATION",
    "N_SAMPLE_PTS",
    "main",
]

PathLike = str | os.PathLike

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40.0, 25.0, 25.0)  # px
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41
METRICS = ("bbox", "bev", "3d", "aos")
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: class -> overlap sets, each ``(bbox, bev, 3d)``: the strict (official) and the loose set, as in
#: the python port's ``overlap_0_7`` / ``overlap_0_5`` tables.
DEFAULT_OVERLAPS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "Car": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Pedestrian": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Cyclist": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Van": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Person_sitting": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Truck": ((0.7, 0.7, 0.7), (0.5, 0.5, 0.5)),
}
#: class -> GT classes that are ignored (neither TP nor FN) when evaluating it.
DEFAULT_NEIGHBOURS: dict[str, tuple[str, ...]] = {
    "Car": ("Van",),
    "Pedestrian": ("Person_sitting",),
}
#: Every class name of the KITTI object benchmark (others are "unknown" to the evaluation).
KITTI_CLASSES = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
    "DontCare",
)
#: Default limit on objects in one frame (KITTI frames hold < 100).
MAX_OBJECTS_PER_FRAME = 10_000
_PROGRESS_MIN_FRAMES = 2_000
_NO_DETECTION = -10000000.0  # the reference's "no detection yet" score sentinel
_PAIR_CHUNK = 1 << 15  # largest padded IoU call
_MIN_BUCKET = 1 << 10


# --------------------------------------------------------------------------------------- inputs


def _as_objects(frame, what: str, index: int) -> KittiObjects:
    if isinstance(frame, KittiObjects):
        return frame
    if isinstance(frame, Mapping):
        fields = {f.name for f in dataclasses.fields(KittiObjects)}
        unknown = set(frame) - fields
        if unknown:
            raise LabelError(f"{what} frame {index}: unknown keys {sorted(unknown)}")
        try:
            return KittiObjects.from_arrays(**frame)
        except (ShapeError, ValueError, TypeError) as exc:
            raise LabelError(f"{what} frame {index}: {exc}") from None
    raise LabelError(
        f"{what} frame {index}: expected KittiObjects or a mapping, got {type(frame).__name__}"
    )


def _where(what: str, index: int, frame_ids) -> str:
    fid = frame_ids[index] if frame_ids is not None and index < len(frame_ids) else None
    return f"{what} frame {index}" + (f" ({fid})" if fid is not None else "")


def _check_shapes(obj: KittiObjects, what: str, index: int, frame_ids) -> None:
    n = len(obj)
    for name, shape in (
        ("bbox", (n, 4)),
        ("dimensions", (n, 3)),
        ("location", (n, 3)),
        ("truncated", (n,)),
        ("occluded", (n,)),
        ("alpha", (n,)),
        ("rotation_y", (n,)),
        ("score", (n,)),
    ):
        got = np.shape(getattr(obj, name))
        if got != shape:
            raise LabelError(
                f"{_where(what, index, frame_ids)}: {name} has shape {got}, expected {shape}"
            )


def _check_finite(flat: _Flat, what: str, frame_ids, need_score: bool) -> None:
    """Raises LabelError naming the first frame / object holding a NaN or inf."""
    numeric = {
        "truncated": flat.truncated,
        "occluded": flat.occluded,
        "alpha": flat.alpha,
        "bbox": flat.bbox,
        "location": flat.boxes3d[:, :3],
        "dimensions": flat.boxes3d[:, 3:6],
        "rotation_y": flat.boxes3d[:, 6],
    }
    if need_score:
        numeric["score"] = flat.score
    for name, values in numeric.items():
        bad = ~np.isfinite(values)
        if bad.ndim > 1:
            bad = bad.any(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            frame = int(flat.frame[k])
            row = k - int(flat.offsets[frame])
            raise LabelError(
                f"{_where(what, frame, frame_ids)}: object {row} ({flat.raw_name[k]}) has a "
                f"non-finite {name}: {values[k]}"
            )


@dataclasses.dataclass
class _Flat:
    """Objects of all frames, concatenated."""

    frame: np.ndarray  # (K,) frame index
    name: np.ndarray  # (K,) lower-case names
    raw_name: np.ndarray  # (K,) names as written
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray  # (K, 4) float64
    boxes3d: np.ndarray  # (K, 7) float64 [x, y, z, h, w, l, ry]
    score: np.ndarray
    counts: np.ndarray  # (F,) objects per frame
    offsets: np.ndarray  # (F,) first index per frame

    @property
    def height(self) -> np.ndarray:
        return self.bbox[:, 3] - self.bbox[:, 1]


def _flatten(frames: Sequence[KittiObjects]) -> _Flat:
    counts = np.asarray([len(f) for f in frames], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)

    def cat(attr, shape, dtype=np.float64):
        parts = [np.asarray(getattr(f, attr), dtype=dtype).reshape(shape) for f in frames]
        return np.concatenate(parts) if parts else np.zeros((0,) + shape[1:], dtype)

    raw = (
        np.concatenate([np.asarray(f.name, dtype=str) for f in frames])
        if frames
        else np.zeros((0,), dtype=str)
    )
    raw = raw.astype(str)
    return _Flat(
        frame=np.repeat(np.arange(len(frames)), counts),
        name=np.char.lower(raw) if raw.size else raw,
        raw_name=raw,
        truncated=cat("truncated", (-1,)),
        occluded=cat("occluded", (-1,)),
        alpha=cat("alpha", (-1,)),
        bbox=cat("bbox", (-1, 4)),
        boxes3d=np.concatenate(
            [cat("location", (-1, 3)), cat("dimensions", (-1, 3)), cat("rotation_y", (-1, 1))],
            axis=1,
        ),
        score=cat("score", (-1,)),
        counts=counts,
        offsets=offsets,
    )


def _frame_pairs(a_sel: np.ndarray, a: _Flat, b_sel: np.ndarray, b: _Flat):
    """All (i, j) with a[i], b[j] selected and in the same frame; a-major, file order."""
    n_frames = a.counts.shape[0]
    ia = np.flatnonzero(a_sel)
    ib = np.flatnonzero(b_sel)
    fa, fb = a.frame[ia], b.frame[ib]
    ca = np.bincount(fa, minlength=n_frames)
    cb = np.bincount(fb, minlength=n_frames)
    ob = np.concatenate([[0], np.cumsum(cb)[:-1]])
    per_a = cb[fa]  # pairs contributed by each selected a
    total = int(per_a.sum())
    rep_a = np.repeat(np.arange(ia.shape[0]), per_a)
    start = np.concatenate([[0], np.cumsum(per_a)[:-1]])
    k = np.arange(total) - start[rep_a]
    jb = ob[fa[rep_a]] + k
    del ca
    return ia[rep_a], ib[jb]


def _interval_pairs(frame_a, lo_a, hi_a, frame_b, lo_b, hi_b):
    """All (i, j) with ``frame_a[i] == frame_b[j]`` and closed intervals that intersect
    (``lo_b[j] <= hi_a[i]`` and ``lo_a[i] <= hi_b[j]``), without forming all same-frame pairs.

    The bounds are replaced by their exact ranks among all bounds (ties kept), so that the frame
    can be folded into one integer key; each intersecting pair is found once, either as "b
    starts inside a" or as "a starts strictly inside b".
    """
    na = lo_a.shape[0]
    allv = np.concatenate([lo_a, hi_a, lo_b, hi_b])
    _, rank = np.unique(allv, return_inverse=True)
    rank = rank.reshape(-1).astype(np.int64)
    span = int(rank.max()) + 2 if rank.size else 2
    ka_lo = frame_a * span + rank[:na]
    ka_hi = frame_a * span + rank[na : 2 * na]
    nb = lo_b.shape[0]
    kb_lo = frame_b * span + rank[2 * na : 2 * na + nb]
    kb_hi = frame_b * span + rank[2 * na + nb :]

    def starts_inside(k_lo_x, k_hi_x, k_lo_y, strict):
        # pairs (x, y) with lo_y in [lo_x, hi_x] (lo_y in (lo_x, hi_x] when strict)
        order = np.argsort(k_lo_y, kind="stable")
        sorted_lo = k_lo_y[order]
        first = np.searchsorted(sorted_lo, k_lo_x, side="right" if strict else "left")
        last = np.searchsorted(sorted_lo, k_hi_x, side="right")
        count = np.maximum(last - first, 0)
        rep = np.repeat(np.arange(k_lo_x.shape[0]), count)
        start = np.cumsum(count) - count
        offs = np.arange(rep.shape[0]) - start[rep]
        return rep, order[first[rep] + offs]

    i1, j1 = starts_inside(ka_lo, ka_hi, kb_lo, strict=False)
    j2, i2 = starts_inside(kb_lo, kb_hi, ka_lo, strict=True)
    return np.concatenate([i1, i2]), np.concatenate([j1, j2])


def _near_pairs(a_sel, a: _Flat, b_sel, b: _Flat, need_2d: bool, need_bev: bool):
    """The (i, j) of :func:`_frame_pairs` whose IoU can be non-zero in some metric: 2D boxes
    that intersect (``need_2d``) or BEV footprints that :func:`_rotated_ious` does not skip
    (``need_bev``); same a-major order. Every other same-frame pair has IoU 0 everywhere."""
    ia = np.flatnonzero(a_sel)
    ib = np.flatnonzero(b_sel)
    keys = []
    if need_2d:
        ba, bb = a.bbox[ia], b.bbox[ib]
        i, j = _interval_pairs(a.frame[ia], ba[:, 0], ba[:, 2], b.frame[ib], bb[:, 0], bb[:, 2])
        gi, gj = ia[i], ib[j]
        # the exact test of _iou_2d_f64 (iw > 0 and ih > 0)
        iw = np.minimum(a.bbox[gi, 2], b.bbox[gj, 2]) - np.maximum(a.bbox[gi, 0], b.bbox[gj, 0])
        ih = np.minimum(a.bbox[gi, 3], b.bbox[gj, 3]) - np.maximum(a.bbox[gi, 1], b.bbox[gj, 1])
        ok = (iw > 0) & (ih > 0)
        keys.append(gi[ok] * b.frame.shape[0] + gj[ok])
    if need_bev:
        xa, xb = a.boxes3d[ia], b.boxes3d[ib]
        # Superset of _rotated_ious's "near" test, widened against rounding; exact test below.
        ra = (0.5 * np.hypot(xa[:, 4], xa[:, 5])) * (1.0 + 2e-4) + 1e-3
        rb = (0.5 * np.hypot(xb[:, 4], xb[:, 5])) * (1.0 + 2e-4) + 1e-3
        i, j = _interval_pairs(
            a.frame[ia], xa[:, 0] - ra, xa[:, 0] + ra, b.frame[ib], xb[:, 0] - rb, xb[:, 0] + rb
        )
        gi, gj = ia[i], ib[j]
        keep = _bev_near(b.boxes3d[gj], a.boxes3d[gi])
        keys.append(gi[keep] * b.frame.shape[0] + gj[keep])
    if not keys:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    key = np.unique(np.concatenate(keys))
    return key // b.frame.shape[0], key % b.frame.shape[0]


# ----------------------------------------------------------------------------------------- IoUs


def _iou_2d_f64(a: np.ndarray, b: np.ndarray, criterion: int) -> np.ndarray:
    """The devkit's ``boxoverlap`` in float64 (``a`` = detections), elementwise."""
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    if criterion == -1:
        area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        union = area_a + area_b - inter
    else:
        union = area_a
    ok = (iw > 0) & (ih > 0)
    out = np.zeros(a.shape[0], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[ok] = inter[ok] / union[ok]
    return out


def _bucket(n: int) -> int:
    return max(_MIN_BUCKET, 1 << max(0, (n - 1)).bit_length())


def _batched_pairs(fn, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``fn(a, b)`` elementwise over (P, 7) float32 pairs, in padded power-of-two chunks."""
    n = a.shape[0]
    out = np.zeros(n, dtype=np.float64)
    if n == 0:
        return out
    pad_box = np.array([0.0, 1.0, 10.0, 1.0, 1.0, 1.0, 0.0], dtype=np.float32)
    for lo in range(0, n, _PAIR_CHUNK):
        hi = min(n, lo + _PAIR_CHUNK)
        size = _bucket(hi - lo)
        pa = np.broadcast_to(pad_box, (size, 7)).copy()
        pb = pa.copy()
        pa[: hi - lo] = a[lo:hi]
        pb[: hi - lo] = b[lo:hi]
        out[lo:hi] = np.asarray(fn(pa, pb), dtype=np.float64)[: hi - lo]
    np.nan_to_num(out, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def _bev_near(det_boxes: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """Whether the BEV footprints of (P, 7) pairs may touch (else BEV and 3D IoU are 0)."""
    dims_ok = np.all(det_boxes[:, 3:6] > 0, axis=1) & np.all(gt_boxes[:, 3:6] > 0, axis=1)
    r_det = 0.5 * np.hypot(det_boxes[:, 4], det_boxes[:, 5])
    r_gt = 0.5 * np.hypot(gt_boxes[:, 4], gt_boxes[:, 5])
    dist = np.hypot(det_boxes[:, 0] - gt_boxes[:, 0], det_boxes[:, 2] - gt_boxes[:, 2])
    # Circumscribed circles apart (with a generous margin): the footprints are disjoint.
    return dims_ok & (dist <= (r_det + r_gt) * (1.0 + 1e-4) + 1e-3)


def _rotated_ious(det_boxes: np.ndarray, gt_boxes: np.ndarray, need: Sequence[str]):
    """BEV and 3D IoU of (P, 7) pairs; pairs whose footprints cannot touch are skipped (IoU 0)."""
    from jaxvision3d.geometry import iou as iou_lib

    n = det_boxes.shape[0]
    result = {m: np.zeros(n, dtype=np.float64) for m in need}
    if n == 0 or not need:
        return result
    idx = np.flatnonzero(_bev_near(det_boxes, gt_boxes))
    a = det_boxes[idx].astype(np.float32)
    b = gt_boxes[idx].astype(np.float32)
    if "bev" in need:
        result["bev"][idx] = _batched_pairs(iou_lib.bev_iou_pairs, a, b)
    if "3d" in need:
        result["3d"][idx] = _batched_pairs(iou_lib.iou_3d_pairs, a, b)
    return result


# ------------------------------------------------------------------------------ recall sampling


def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS):
    """Score thresholds sampled from the TP scores (the reference's ``getThresholds``).

    Walking down the sorted scores with ``l = (i + 1) / n_gt`` and ``r = (i + 2) / n_gt``
    (``r = l`` for the last one), score ``i`` is skipped when ``r - recall < recall - l`` (and it
    is not the last); otherwise it becomes a threshold and ``recall += 1 / (num_sample_pts - 1)``.
    Computed with the same float64 operations as the reference; each next threshold (the first
    score after the previous one that is not skipped) is found with one vectorised search.

    Args:
      scores: TP scores of the threshold pass.
      num_gt: number of valid (non-ignored) GT objects.
      num_sample_pts: 41.

    Returns:
      (T,) float64 thresholds, descending, T <= num_sample_pts.
    """
    scores = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    n = scores.shape[0]
    if n == 0:
        return scores
    i = np.arange(n, dtype=np.float64)
    l_recall = (i + 1.0) / num_gt
    r_recall = (i + 2.0) / num_gt
    r_recall[-1] = l_recall[-1]
    step = 1 / (num_sample_pts - 1.0)
    current = 0.0
    taken = []
    start = 0
    while start < n and len(taken) < num_sample_pts:
        ok = (r_recall[start:] - current) >= (current - l_recall[start:])
        ok[-1] = True
        k = start + int(np.argmax(ok))
        taken.append(scores[k])
        current += step
        start = k + 1
    return np.asarray(taken, dtype=np.float64)


# --------------------------------------------------------------------------------------- matching


@dataclasses.dataclass
class _Batch:
    """Connected components of the qualifying-pair graph, padded to (C, G, D)."""

    ov: np.ndarray  # (C, G, D) overlap, -inf where the pair does not qualify
    gt_ign: np.ndarray  # (C, G) 0 valid, 1 ignored, 2 padding
    det_ign: np.ndarray  # (C, D) 0 / 1, 2 padding
    det_score: np.ndarray  # (C, D), -inf padding
    det_count_fp: np.ndarray  # (C, D) bool: would count as FP when unassigned (ign 0, not DC)
    sim: np.ndarray | None  # (C, G, D) AOS similarity


def _components(pg, pd, n_gt_nodes, n_det_nodes):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = n_gt_nodes + n_det_nodes
    graph = coo_matrix(
        (np.ones(pg.shape[0], dtype=np.int8), (pg, pd + n_gt_nodes)), shape=(n, n)
    ).tocsr()
    _, labels = connected_components(graph, directed=False)
    return labels[:n_gt_nodes], labels[n_gt_nodes:]


def _rank_within(groups: np.ndarray, order_key: np.ndarray):
    """Stable rank of each element inside its group (by order_key)."""
    order = np.lexsort((order_key, groups))
    sorted_groups = groups[order]
    first = np.r_[True, sorted_groups[1:] != sorted_groups[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(order.shape[0]), 0))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0]) - start
    return rank


def _make_batches(pg, pd, pov, psim, gt_ign, det_ign, det_score, det_count_fp):
    """Groups qualifying pairs (global gt / det indices) into padded component batches."""
    ug, gnode = np.unique(pg, return_inverse=True)
    ud, dnode = np.unique(pd, return_inverse=True)
    comp_g, comp_d = _components(gnode, dnode, ug.shape[0], ud.shape[0])
    n_comp = int(comp_g.max()) + 1
    g_rank = _rank_within(comp_g, ug)  # GT file order == global index order
    d_rank = _rank_within(comp_d, ud)
    n_g = np.bincount(comp_g, minlength=n_comp)
    n_d = np.bincount(comp_d, minlength=n_comp)
    # Bucket components by padded size so that one large component does not pad all others.
    key_g = np.ceil(np.log2(n_g)).astype(np.int64)
    key_d = np.ceil(np.log2(n_d)).astype(np.int64)
    key = key_g * 64 + key_d
    batches = []
    pair_comp = comp_g[gnode]
    for k in np.unique(key):
        comps = np.flatnonzero(key == k)
        local = np.full(n_comp, -1, dtype=np.int64)
        local[comps] = np.arange(comps.shape[0])
        C = comps.shape[0]
        G = int(n_g[comps].max())
        D = int(n_d[comps].max())
        ov = np.full((C, G, D), -np.inf)
        sel = local[pair_comp] >= 0
        pc = local[pair_comp[sel]]
        gi = g_rank[gnode[sel]]
        di = d_rank[dnode[sel]]
        ov[pc, gi, di] = pov[sel]
        sim = None
        if psim is not None:
            sim = np.zeros((C, G, D))
            sim[pc, gi, di] = psim[sel]
        b_gt_ign = np.full((C, G), 2, dtype=np.int8)
        gsel = local[comp_g] >= 0
        b_gt_ign[local[comp_g[gsel]], g_rank[gsel]] = gt_ign[ug[gsel]]
        b_det_ign = np.full((C, D), 2, dtype=np.int8)
        b_score = np.full((C, D), -np.inf)
        b_fp = np.zeros((C, D), dtype=bool)
        dsel = local[comp_d] >= 0
        rows, cols = local[comp_d[dsel]], d_rank[dsel]
        b_det_ign[rows, cols] = det_ign[ud[dsel]]
        b_score[rows, cols] = det_score[ud[dsel]]
        b_fp[rows, cols] = det_count_fp[ud[dsel]]
        batches.append(_Batch(ov, b_gt_ign, b_det_ign, b_score, b_fp, sim))
    return batches


def _threshold_pass(batch: _Batch) -> np.ndarray:
    """TP scores of the threshold pass: each GT takes the best-scoring free qualifying det."""
    C, G, D = batch.ov.shape
    assigned = np.zeros((C, D), dtype=bool)
    scores = batch.det_score
    eligible = scores > _NO_DETECTION
    out = []
    rows_all = np.arange(C)
    for g in range(G):
        cand = (batch.ov[:, g, :] > -np.inf) & ~assigned & eligible
        has = cand.any(axis=1)
        j = np.where(cand, scores, -np.inf).argmax(axis=1)
        rows, jj = rows_all[has], j[has]
        assigned[rows, jj] = True
        tp = (batch.gt_ign[rows, g] == 0) & (batch.det_ign[rows, jj] == 0)
        out.append(scores[rows[tp], jj[tp]])
    return np.concatenate(out) if out else np.zeros(0)


def _pr_pass(batch: _Batch, thresholds: np.ndarray):
    """Per threshold: TP, valid GTs absorbed by small dets, assigned would-be FPs, AOS sum."""
    C, G, D = batch.ov.shape
    T = thresholds.shape[0]
    above = batch.det_score[None, :, :] >= thresholds[:, None, None]  # (T, C, D)
    assigned = np.zeros((T, C, D), dtype=bool)
    det0 = (batch.det_ign == 0)[None]
    det1 = (batch.det_ign == 1)[None]
    tp = np.zeros(T, dtype=np.int64)
    small = np.zeros(T, dtype=np.int64)
    sim = np.zeros(T)
    for g in range(G):
        ov_g = batch.ov[:, g, :][None]  # (1, C, D)
        avail = (ov_g > -np.inf) & above & ~assigned
        a0 = avail & det0
        has0 = a0.any(axis=-1)
        j0 = np.where(a0, ov_g, -np.inf).argmax(axis=-1)
        a1 = avail & det1
        has1 = a1.any(axis=-1)
        j1 = a1.argmax(axis=-1)
        j = np.where(has0, j0, j1)
        has = has0 | has1
        tt, cc = np.nonzero(has)
        jj = j[tt, cc]
        assigned[tt, cc, jj] = True
        valid = batch.gt_ign[cc, g] == 0
        is_tp = valid & has0[tt, cc]
        tp += np.bincount(tt[is_tp], minlength=T)
        small += np.bincount(tt[valid & ~has0[tt, cc]], minlength=T)
        if batch.sim is not None:
            sim += np.bincount(tt[is_tp], weights=batch.sim[cc[is_tp], g, jj[is_tp]], minlength=T)
    fp_assigned = (assigned & batch.det_count_fp[None]).sum(axis=(1, 2))
    return tp, small, fp_assigned, sim


@dataclasses.dataclass
class _Curve:
    precision: np.ndarray  # (41,)
    aos: np.ndarray | None  # (41,)
    thresholds: np.ndarray
    num_valid_gt: int


def _eval_one(
    pg, pd, pov, psim, gt_ign, det_ign, det_score, det_fp_candidate, num_valid_gt
) -> _Curve:
    """One (class, difficulty, metric, min_overlap): the 41-point precision (and AOS) curve."""
    batches = []
    if pg.shape[0]:
        batches = _make_batches(pg, pd, pov, psim, gt_ign, det_ign, det_score, det_fp_candidate)
    tp_scores = [_threshold_pass(b) for b in batches]
    tp_scores = np.concatenate(tp_scores) if tp_scores else np.zeros(0)
    thresholds = get_thresholds(tp_scores, num_valid_gt)
    T = thresholds.shape[0]
    precision = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS) if psim is not None else None
    if T == 0:
        return _Curve(precision, aos, thresholds, num_valid_gt)
    tp = np.zeros(T, dtype=np.int64)
    fp_assigned = np.zeros(T, dtype=np.int64)
    sim = np.zeros(T)
    for b in batches:
        b_tp, _, b_fp, b_sim = _pr_pass(b, thresholds)
        tp += b_tp
        fp_assigned += b_fp
        sim += b_sim
    fp_scores = np.sort(det_score[det_fp_candidate])
    above = fp_scores.shape[0] - np.searchsorted(fp_scores, thresholds, side="left")
    fp = above - fp_assigned
    with np.errstate(divide="ignore", invalid="ignore"):
        prec = tp / (tp + fp).astype(np.float64)
        precision[:T] = np.maximum.accumulate(prec[::-1])[::-1]
        if aos is not None:
            a = sim / (tp + fp).astype(np.float64)
            aos[:T] = np.maximum.accumulate(a[::-1])[::-1]
    return _Curve(precision, aos, thresholds, num_valid_gt)


def _ap11(precision: np.ndarray) -> float:
    total = 0.0
    for i in range(0, precision.shape[-1], 4):
        total = total + precision[i]
    return float(total / 11 * 100)


def _ap40(precision: np.ndarray) -> float:
    total = 0.0
    for i in range(1, precision.shape[-1]):
        total = total + precision[i]
    return float(total / 40 * 100)


def _ov_key(value: float) -> str:
    return f"{value:g}"


# -------------------------------------------------------------------------------------- evaluate


def _resolve_overlaps(classes, overlaps):
    table = {k.lower(): v for k, v in DEFAULT_OVERLAPS.items()}
    if overlaps is not None:
        table.update({k.lower(): v for k, v in overlaps.items()})
    out = {}
    for cls in classes:
        if cls.lower() not in table:
            raise ValueError(
                f"no overlaps for class {cls!r}: pass overlaps={{{cls!r}: ((bbox, bev, 3d), ...)}}"
            )
        sets = tuple(tuple(float(v) for v in s) for s in table[cls.lower()])
        if not sets or any(len(s) != 3 for s in sets):
            raise ValueError(
                f"overlaps for {cls!r} must be a sequence of (bbox, bev, 3d), "
                f"got {table[cls.lower()]!r}"
            )
        out[cls] = sets
    return out


def evaluate_detailed(
    gt_annotations: Sequence[KittiObjects | Mapping],
    predictions: Sequence[KittiObjects | Mapping],
    classes: Sequence[str] = DEFAULT_CLASSES,
    *,
    overlaps: Mapping[str, Sequence[Sequence[float]]] | None = None,
    metrics: Sequence[str] = METRICS,
    height_convention: str = "official",
    compute_aos: bool | None = None,
    neighbours: Mapping[str, Sequence[str]] | None = None,
    frame_ids: Sequence[str] | None = None,
    strict: bool = False,
    max_objects_per_frame: int | None = MAX_OBJECTS_PER_FRAME,
    progress: bool | None = None,
) -> dict:
    """Like :func:`evaluate` (same arguments), also returning the precision curves.

    Returns:
      ``{"metrics": evaluate's dict, "curves": {"<Class>/<metric>/<difficulty>@<overlap>":
      (41,) max-filtered precision (AOS for ``aos``)}, "num_valid_gt": {"<Class>/<difficulty>":
      n}, "thresholds": {same keys as curves: score thresholds}, "overlaps": per-class overlap
      sets used, "compute_aos": bool}``.
    """
    _check_options(height_convention, metrics, gt_annotations, predictions)
    classes = tuple(classes)
    ov_sets = _resolve_overlaps(classes, overlaps)
    if neighbours is None:
        neighbours = DEFAULT_NEIGHBOURS
    neigh = {k.lower(): tuple(n.lower() for n in v) for k, v in neighbours.items()}
    gts, dts = _checked_frames(gt_annotations, predictions, frame_ids)
    if compute_aos is None:
        compute_aos = _predictions_have_alpha(dts)
    want_aos = compute_aos and "aos" in metrics

    _check_frame_sizes(gts, dts, frame_ids, max_objects_per_frame)
    gt = _flatten(gts)
    dt = _flatten(dts)
    _check_finite(gt, "ground-truth", frame_ids, need_score=False)
    _check_finite(dt, "prediction", frame_ids, need_score=True)
    _check_unknown_classes(gt, dt, classes, neigh, ov_sets, frame_ids, strict)
    min_overlap = min(v for sets in ov_sets.values() for s in sets for v in s)
    pairs = _pair_tables(
        gt, dt, [c.lower() for c in classes], neigh, metrics, want_aos, all_pairs=min_overlap < 0
    )
    out = {"metrics": {}, "curves": {}, "thresholds": {}, "num_valid_gt": {}}
    if progress is None:
        progress = len(gts) >= _PROGRESS_MIN_FRAMES or _stderr_isatty()
    steps = [(cls, d, diff) for cls in classes for d, diff in enumerate(DIFFICULTIES)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps), desc="KITTI eval", unit="class/difficulty", file=sys.stderr)
    for cls, d, diff in steps:
        c = cls.lower()
        valid_class = np.where(gt.name == c, 1, np.where(np.isin(gt.name, neigh.get(c, ())), 0, -1))
        if bar is not None:
            bar.set_postfix_str(f"{cls} {diff}")
        gt_ign, det_ign = _ignore_flags(gt, dt, c, valid_class, d, height_convention)
        n_valid = int(np.count_nonzero(gt_ign == 0))
        out["num_valid_gt"][f"{cls}/{diff}"] = n_valid
        key = f"{cls}/{{}}/{diff}"
        _curves_of(
            out, key, pairs, gt_ign, det_ign, n_valid, dt.score, ov_sets[cls], metrics, want_aos
        )
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return {
        "metrics": out["metrics"],
        "curves": out["curves"],
        "thresholds": out["thresholds"],
        "num_valid_gt": out["num_valid_gt"],
        "overlaps": ov_sets,
        "compute_aos": bool(want_aos),
    }


def _stderr_isatty() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _check_frame_sizes(gts, dts, frame_ids, limit) -> None:
    """Raises LabelError naming the first frame with more than ``limit`` objects."""
    if limit is None:
        return
    for what, frames in (("ground-truth", gts), ("prediction", dts)):
        for i, f in enumerate(frames):
            if len(f) > limit:
                raise LabelError(
                    f"{_where(what, i, frame_ids)}: {len(f)} objects in one frame, more than "
                    f"max_objects_per_frame={limit} (KITTI frames hold < 100; pass a larger "
                    "max_objects_per_frame, or --max-objects-per-frame, if this is intended)"
                )


def _check_unknown_classes(gt, dt, classes, neigh, ov_sets, frame_ids, strict) -> None:
    """Warns once (or raises with ``strict``) about objects whose class the evaluation ignores
    although it is neither a KITTI class nor an evaluated / neighbouring / DontCare class."""
    known = {n.lower() for n in KITTI_CLASSES}
    known |= {c.lower() for c in classes} | {c.lower() for c in ov_sets}
    known |= set(neigh) | {n for v in neigh.values() for n in v}
    found = []
    for what, flat in (("ground truth", gt), ("predictions", dt)):
        if not flat.name.size:
            continue
        unknown = ~np.isin(flat.name, list(known))
        if unknown.any():
            names, counts = np.unique(flat.raw_name[unknown], return_counts=True)
            k = int(np.flatnonzero(unknown)[0])
            frame = int(flat.frame[k])
            listed = ", ".join(
                f"{n!r} x{c}" for n, c in zip(names.tolist(), counts.tolist(), strict=True)
            )
            found.append(
                f"{what}: {int(counts.sum())} objects of unknown classes {listed} (first in "
                f"{_where(what, frame, frame_ids)})"
            )
    if not found:
        return
    message = (
        "objects of classes that are not KITTI classes nor evaluated are ignored, as by the "
        "official devkit: " + "; ".join(found)
    )
    if strict:
        raise LabelError(message + " (strict=True)")
    warnings.warn(message, stacklevel=3)


def _check_options(height_convention, metrics, gt_annotations, predictions) -> None:
    if height_convention not in ("official", "prclibo"):
        raise ValueError(
            f"height_convention must be 'official' (height <= MIN_HEIGHT ignored) or 'prclibo' "
            f"(height < MIN_HEIGHT ignored), got {height_convention!r}"
        )
    unknown = set(metrics) - set(METRICS)
    if unknown:
        raise ValueError(f"unknown metrics {sorted(unknown)}; choose from {METRICS}")
    if len(gt_annotations) != len(predictions):
        raise ShapeError(
            f"{len(gt_annotations)} ground-truth frames but {len(predictions)} prediction frames"
        )


def _checked_frames(gt_annotations, predictions, frame_ids) -> tuple[list, list]:
    """The frames as :class:`KittiObjects`, their field shapes checked."""
    gts, dts = [], []
    for i, (g, d) in enumerate(zip(gt_annotations, predictions, strict=True)):
        g = _as_objects(g, "ground-truth", i)
        d = _as_objects(d, "prediction", i)
        _check_shapes(g, "ground-truth", i, frame_ids)
        _check_shapes(d, "prediction", i, frame_ids)
        gts.append(g)
        dts.append(d)
    return gts, dts


def _predictions_have_alpha(dts) -> bool:
    """Whether the first detection of the first non-empty frame has an alpha (not -10)."""
    for d in dts:
        if len(d):
            return bool(d.alpha[0] != -10)
    return False


@dataclasses.dataclass
class _Pairs:
    """Same-frame (ground truth, detection) candidate pairs and their overlaps."""

    pg: np.ndarray  # ground-truth index of each pair
    pd: np.ndarray  # detection index of each pair
    iou: dict  # metric -> (pairs,) IoU
    sim: np.ndarray | None  # (pairs,) orientation similarity, None without AOS
    dc_cover: np.ndarray  # (detections,) max 2D IoU with the frame's DontCare regions


def _pair_tables(gt, dt, cls_lower, neigh, metrics, want_aos, all_pairs=False) -> _Pairs:
    """Candidate pairs and overlaps. Unless ``all_pairs`` (needed only for a negative minimum
    overlap), pairs whose IoU is 0 in every metric are left out: they never qualify."""
    relevant_gt_names = set(cls_lower) | {n for c in cls_lower for n in neigh.get(c, ())}
    gt_rel = np.isin(gt.name, list(relevant_gt_names)) & (gt.raw_name != "DontCare")
    dt_rel = np.isin(dt.name, cls_lower) | (dt.height < max(MIN_HEIGHT))
    rot_needed = [m for m in ("bev", "3d") if m in metrics]
    need_bbox = "bbox" in metrics or want_aos
    if all_pairs:
        pg, pd = _frame_pairs(gt_rel, gt, dt_rel, dt)
    else:
        pg, pd = _near_pairs(gt_rel, gt, dt_rel, dt, need_2d=need_bbox, need_bev=bool(rot_needed))
    pair_iou = {"bbox": _iou_2d_f64(dt.bbox[pd], gt.bbox[pg], -1)}
    pair_iou.update(_rotated_ious(dt.boxes3d[pd], gt.boxes3d[pg], rot_needed))
    pair_sim = None
    if want_aos:
        pair_sim = (1.0 + np.cos(gt.alpha[pg] - dt.alpha[pd])) / 2.0
    # DontCare coverage of each detection: max over the frame's DontCare regions.
    dc_sel = gt.raw_name == "DontCare"
    dc_cover = np.zeros(dt.name.shape[0])
    if need_bbox and dc_sel.any():
        dt_cls = np.isin(dt.name, cls_lower)
        if all_pairs:
            qd, qg = _frame_pairs(dt_cls, dt, dc_sel, gt)
        else:  # coverage is 0 unless the boxes intersect
            qd, qg = _near_pairs(dt_cls, dt, dc_sel, gt, need_2d=True, need_bev=False)
        cover = _iou_2d_f64(dt.bbox[qd], gt.bbox[qg], 0)
        np.maximum.at(dc_cover, qd, cover)
    return _Pairs(pg, pd, pair_iou, pair_sim, dc_cover)


def _ignore_flags(gt, dt, c: str, valid_class, d: int, height_convention: str) -> tuple:
    """int8 flags of the ground truth and the detections for class ``c`` at difficulty ``d``:
    0 counted, 1 ignored (neighbouring class, too hard, too small), -1 other class."""
    if height_convention == "official":
        too_small = gt.height <= MIN_HEIGHT[d]
    else:
        too_small = gt.height < MIN_HEIGHT[d]
    ignore = (gt.occluded > MAX_OCCLUSION[d]) | (gt.truncated > MAX_TRUNCATION[d]) | too_small
    gt_ign = np.where(
        (valid_class == 1) & ~ignore,
        0,
        np.where((valid_class == 0) | (valid_class == 1), 1, -1),
    ).astype(np.int8)
    det_ign = np.where(dt.height < MIN_HEIGHT[d], 1, np.where(dt.name == c, 0, -1)).astype(np.int8)
    return gt_ign, det_ign


def _curves_of(
    out, key, pairs: _Pairs, gt_ign, det_ign, n_valid, score, sets, metrics, want_aos
) -> None:
    """Precision curves, thresholds and APs of one class and difficulty, for every requested
    metric and overlap, written into ``out`` (``key``: ``"<Class>/{}/<difficulty>"``)."""
    pg, pd = pairs.pg, pairs.pd
    pair_ok = (gt_ign[pg] != -1) & (det_ign[pd] != -1)
    for m, metric in enumerate(("bbox", "bev", "3d")):
        with_aos = metric == "bbox" and want_aos
        if metric not in metrics and not with_aos:
            continue
        for ov in dict.fromkeys(s[m] for s in sets):  # unique, in order
            q = pair_ok & (pairs.iou[metric] > ov)
            fp_cand = det_ign == 0
            if metric == "bbox":
                fp_cand = fp_cand & ~(pairs.dc_cover > ov)
            curve = _eval_one(
                pg[q],
                pd[q],
                pairs.iou[metric][q],
                pairs.sim[q] if with_aos else None,
                gt_ign,
                det_ign,
                score,
                fp_cand,
                n_valid,
            )
            names = []
            if metric in metrics:
                names.append((metric, curve.precision))
            if with_aos:
                names.append(("aos", curve.aos))
            for name, prec in names:
                base = key.format(name)
                out["curves"][f"{base}@{_ov_key(ov)}"] = prec
                out["thresholds"][f"{base}@{_ov_key(ov)}"] = curve.thresholds
                out["metrics"][f"{base}/AP11@{_ov_key(ov)}"] = _ap11(prec)
                out["metrics"][f"{base}/AP40@{_ov_key(ov)}"] = _ap40(prec)


def evaluate(
    gt_annotations: Sequence[KittiObjects | Mapping],
    predictions: Sequence[KittiObjects | Mapping],
    classes: Sequence[str] = DEFAULT_CLASSES,
    *,
    overlaps: Mapping[str, Sequence[Sequence[float]]] | None = None,
    metrics: Sequence[str] = METRICS,
    height_convention: str = "official",
    compute_aos: bool | None = None,
    neighbours: Mapping[str, Sequence[str]] | None = None,
    frame_ids: Sequence[str] | None = None,
    strict: bool = False,
    max_objects_per_frame: int | None = MAX_OBJECTS_PER_FRAME,
    progress: bool | None = None,
) -> dict[str, float]:
    """Evaluates detections with the official KITTI object protocol (module docstring).

    Args:
      gt_annotations: per frame, the ground truth (:class:`KittiObjects`, or a mapping with its
        field names; ``dimensions`` are h, w, l as in the files), DontCare regions included.
      predictions: per frame (same order and length), the detections; every object needs a
        finite score. An empty frame means no detections.
      classes: classes to evaluate (case-insensitive matching; the names given are used in the
        keys).
      overlaps: per class, overlap sets ``((bbox, bev, 3d), ...)`` overriding / extending
        :data:`DEFAULT_OVERLAPS` (needed for classes outside it).
      metrics: subset of ``("bbox", "bev", "3d", "aos")``.
      height_convention: ``"official"`` ignores GTs with ``height <= MIN_HEIGHT`` (devkit, python
        ports), ``"prclibo"`` those with ``height < MIN_HEIGHT``.
      compute_aos: None: AOS when the first non-empty prediction frame's first alpha is not -10
        (the python port's rule); True / False force it.
      neighbours: per class, GT classes ignored for it (default: Van for Car, Person_sitting for
        Pedestrian).
      frame_ids: frame names for error messages.
      strict: objects whose class is neither a KITTI class (:data:`KITTI_CLASSES`) nor an
        evaluated class, a neighbour or a class with overlaps are ignored like the devkit does,
        with one warning per call naming the classes and counts; True raises LabelError instead.
      max_objects_per_frame: a frame with more objects raises LabelError naming it and the count
        (None: no limit).
      progress: a tqdm bar on stderr over the (class, difficulty) steps; None shows it when there
        are at least 2000 frames or stderr is a terminal.

    Returns:
      ``{"<Class>/<bbox|bev|3d|aos>/<easy|moderate|hard>/<AP11|AP40>@<overlap>": AP in percent}``
      for each overlap value of the class's sets, e.g. ``Car/3d/moderate/AP40@0.7``,
      ``Pedestrian/bev/hard/AP11@0.25``; ``aos`` uses the bbox overlaps.

    Raises:
      LabelError: a non-finite value (NaN score, box, ...), a malformed frame, a frame over
        ``max_objects_per_frame``, or (``strict``) an unknown class.
      ShapeError: the two sequences have different lengths.
      ValueError: unknown metric, class without overlaps, bad ``height_convention``.
    """
    return evaluate_detailed(
        gt_annotations,
        predictions,
        classes,
        overlaps=overlaps,
        metrics=metrics,
        height_convention=height_convention,
        compute_aos=compute_aos,
        neighbours=neighbours,
        frame_ids=frame_ids,
        strict=strict,
        max_objects_per_frame=max_objects_per_frame,
        progress=progress,
    )["metrics"]


# -------------------------------------------------------------------------------------- printing


def format_table(
    metrics: Mapping[str, float],
    classes: Sequence[str] = DEFAULT_CLASSES,
    overlaps: Mapping[str, Sequence[Sequence[float]]] | None = None,
) -> str:
    """The official printout (``get_official_eval_result`` layout) of :func:`evaluate`'s dict.

    For each class and overlap set: a ``<Class> AP@b, v, t:`` block (AP11) then a
    ``<Class> AP_R40@b, v, t:`` block (AP40), each with ``bbox AP:``, ``bev  AP:``, ``3d   AP:``
    (4 decimals) and ``aos  AP:`` (2 decimals) lines for easy, moderate, hard; lines of metrics
    that were not computed are left out.

    Args:
      metrics: the dict returned by :func:`evaluate`.
      classes: classes to print, in order.
      overlaps: the overlap sets used (default :data:`DEFAULT_OVERLAPS`).

    Returns:
      The text, one line per row, each ending with a newline.
    """
    ov_sets = _resolve_overlaps(tuple(classes), overlaps)
    lines = []
    rows = (
        ("bbox", "bbox AP:", 4, 0),
        ("bev", "bev  AP:", 4, 1),
        ("3d", "3d   AP:", 4, 2),
        ("aos", "aos  AP:", 2, 0),
    )
    for cls in classes:
        for s in ov_sets[cls]:
            for kind, label in (("AP11", "AP"), ("AP40", "AP_R40")):
                lines.append(f"{cls} {label}@{s[0]:.2f}, {s[1]:.2f}, {s[2]:.2f}:")
                for metric, prefix, decimals, m in rows:
                    keys = [f"{cls}/{metric}/{d}/{kind}@{_ov_key(s[m])}" for d in DIFFICULTIES]
                    if not all(k in metrics for k in keys):
                        continue
                    vals = ", ".join(f"{metrics[k]:.{decimals}f}" for k in keys)
                    lines.append(prefix + vals)
    return "".join(line + "\n" for line in lines)


def get_official_eval_result(
    gt_annotations: Sequence[KittiObjects | Mapping],
    predictions: Sequence[KittiObjects | Mapping],
    classes: Sequence[str] = DEFAULT_CLASSES,
    **kwargs,
) -> tuple[str, dict[str, float]]:
    """Evaluates and formats: ``(printed table, metrics dict)`` (kwargs as for :func:`evaluate`)."""
    result = evaluate(gt_annotations, predictions, classes, **kwargs)
    return format_table(result, classes, kwargs.get("overlaps")), result


# --------------------------------------------------------------------------------------- folders


def _result_data_dir(pred_dir: PathLike) -> pathlib.Path:
    pred_dir = pathlib.Path(pred_dir)
    if (pred_dir / "data").is_dir():
        return pred_dir / "data"
    return pred_dir


def read_eval_folders(
    gt_dir: PathLike,
    pred_dir: PathLike,
    split: PathLike | Sequence[str | int] | None = None,
) -> tuple[list[KittiObjects], list[KittiObjects], list[str]]:
    """Reads a GT label folder and a result folder for evaluation.

    Args:
      gt_dir: the ``label_2`` folder (15-field files).
      pred_dir: the result folder holding ``data/`` (the devkit's layout) or that ``data``
        folder itself (16-field files with scores).
      split: a split file (one id per line), a list of ids, or None for every GT file.

    Returns:
      ``(gt_frames, pred_frames, ids)``. A missing result file is an empty frame ("no
      detections"), reported by one ``warnings.warn`` naming the files.

    Raises:
      LabelError: a missing GT file or folder, or a malformed file (a result line without a
        score included).
    """
    if split is None:
        ids = None
    elif isinstance(split, str | os.PathLike):
        ids = read_split_file(split)  # raises LabelError on an empty split file
    else:
        ids = list(split)
        if not ids:
            raise LabelError("the split lists no frame ids")
    gt = read_label_folder(gt_dir, ids)
    if ids is None:
        ids = sorted(p.stem for p in pathlib.Path(gt_dir).glob("*.txt"))
    ids = [f"{i:06d}" if isinstance(i, int | np.integer) else str(i) for i in ids]
    data_dir = _result_data_dir(pred_dir)
    if not data_dir.is_dir():
        raise LabelError("result folder not found", path=pred_dir)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dt = read_label_folder(data_dir, ids, with_score=True, missing="warn")
    for w in caught:
        warnings.warn(f"no detections assumed: {w.message}", stacklevel=2)
    return gt, dt, ids


# ------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m jaxvision3d.eval.kitti_object --gt DIR --pred DIR [--split FILE] ...``."""
    parser = argparse.ArgumentParser(
        prog="python -m jaxvision3d.eval.kitti_object",
        description="Official KITTI object evaluation (2D bbox, AOS, BEV, 3D; AP11 and AP40).",
    )
    parser.add_argument("--gt", required=True, help="ground-truth label_2 folder")
    parser.add_argument(
        "--pred", required=True, help="result folder (holding data/, or the data folder itself)"
    )
    parser.add_argument(
        "--split", help="split file with one frame id per line (default: every GT file)"
    )
    parser.add_argument(
        "--classes",
        nargs="+",
        default=list(DEFAULT_CLASSES),
        help="classes to evaluate (default: Car Pedestrian Cyclist)",
    )
    parser.add_argument("--json", help="write the metrics dict to this JSON file")
    parser.add_argument(
        "--height-convention",
        choices=("official", "prclibo"),
        default="official",
        help="GT ignored at height <= MIN_HEIGHT (official) or < (prclibo)",
    )
    parser.add_argument(
        "--strict",
        action="store_true",
        help="raise on objects of unknown classes instead of warning and ignoring them",
    )
    parser.add_argument(
        "--max-objects-per-frame",
        type=int,
        default=MAX_OBJECTS_PER_FRAME,
        help=f"raise on a frame with more objects (default {MAX_OBJECTS_PER_FRAME}; 0: no limit)",
    )
    args = parser.parse_args(argv)
    gt, dt, ids = read_eval_folders(args.gt, args.pred, args.split)
    text, result = get_official_eval_result(
        gt,
        dt,
        args.classes,
        height_convention=args.height_convention,
        frame_ids=ids,
        strict=args.strict,
        max_objects_per_frame=args.max_objects_per_frame or None,
    )
    sys.stdout.write(text)
    if args.json:
        path = pathlib.Path(args.json)
        if path.parent != pathlib.Path(""):
            path.parent.mkdir(parents=True, exist_ok=True)
        clean = {k: (None if math.isnan(v) else v) for k, v in result.items()}
        path.write_text(json.dumps(clean, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
