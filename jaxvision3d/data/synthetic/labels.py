"""KITTI object labels of a rendered view: 3D boxes, 2D boxes, truncation, occlusion, alpha.

For every labelled object (``Car``, ``Van``, ``Pedestrian``, ``Cyclist``) with at least one
visible pixel in the left image:

* **3D box** ``[x, y, z, h, w, l, ry]`` in the left (= rectified reference) camera frame, bottom
  centre on the ground (``y = mount_height``), ``ry`` the yaw about the camera y axis. It is the
  tight box of the object's parts, so it is exact.
* **2D box** ``x1 y1 x2 y2``: the rectangle covered by the object's *visible* pixels (their
  edges, clipped to ``[0, W - 1] x [0, H - 1]``), as KITTI's annotators drew around what they
  saw. For unoccluded objects it matches the rectangle of the projected parts to within the
  pixel grid (IoU >= 0.94 at 20 px and more, measured) and the projected 3D box up to the
  compound shape (IoU >= 0.7, median 0.93: the cabin of a car is shorter than its box).
* **truncated** in [0, 1]: ``1 - area(R clipped to the image) / area(R)`` with ``R`` the
  rectangle of the projected 3D box (its part in front of ``z = 0.1 m``); the image is
  ``[0, W - 1] x [0, H - 1]``.
* **occluded**: from the visible fraction ``f = visible pixels / amodal pixels`` (amodal: the
  pixels the object would cover with nothing in front of it, inside the image, so truncation is
  not occlusion): 0 (fully visible) if ``f >= 0.9``, 1 (partly) if ``f >= 0.5``, 2 (largely)
  if ``f >= 0.1``, else 3 (unknown; the KITTI evaluator ignores such boxes at every difficulty).
* **alpha** = ``ry - atan2(x, z)`` wrapped to ``[-pi, pi)`` (the observation angle).

Objects too small or too far to annotate become ``DontCare`` regions (the 2D box of their visible
pixels, placeholders elsewhere): fewer than ``min_visible_pixels`` visible pixels, a 2D box lower
than ``min_box_height`` pixels, or a depth beyond ``max_depth``. Objects with fewer than
``min_listed_pixels`` visible pixels (a quarter of ``min_visible_pixels``, at least 2) are not
listed at all.
"""

from __future__ import annotations

import numpy as np

from jaxvision3d.data.synthetic import scene as sc
from jaxvision3d.data.synthetic.render import View, _corners, box_rectangles
from jaxvision3d.data.synthetic.rig import CameraRig

__all__ = ["OCCLUSION_THRESHOLDS", "object_labels", "truncation", "wrap_angle"]

#: Visible fractions at or above which an object gets occlusion level 0, 1, 2 (else 3).
OCCLUSION_THRESHOLDS = (0.9, 0.5, 0.1)


def wrap_angle(a):
    """Angles wrapped to ``[-pi, pi)``."""
    return np.mod(np.asarray(a, np.float64) + np.pi, 2 * np.pi) - np.pi


def boxes_in_camera(boxes_world: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """KITTI boxes ``(N, 7)`` moved from the world into a level camera's frame."""
    R, p = T_world_cam[:3, :3], T_world_cam[:3, 3]
    theta = np.arctan2(R[0, 2], R[0, 0])
    loc = (boxes_world[:, :3] - p) @ R  # R^T (x - p) for each row
    ry = wrap_angle(boxes_world[:, 6] - theta)
    return np.concatenate([loc, boxes_world[:, 3:6], ry[:, None]], axis=1)


def truncation(boxes_cam: np.ndarray, rig: CameraRig) -> np.ndarray:
    """Truncation ``(N,)`` of KITTI boxes from their projected rectangles (see module doc)."""
    if boxes_cam.shape[0] == 0:
        return np.zeros(0)
    h, w, l = boxes_cam[:, 3], boxes_cam[:, 4], boxes_cam[:, 5]
    centre = boxes_cam[:, :3].copy()
    centre[:, 1] -= h / 2
    half = np.stack([l / 2, h / 2, w / 2], -1)
    rect, valid = box_rectangles(_corners(centre, half, boxes_cam[:, 6]), rig.K, near=0.1)
    area = np.maximum(rect[:, 2] - rect[:, 0], 0) * np.maximum(rect[:, 3] - rect[:, 1], 0)
    cx1 = np.clip(rect[:, 0], 0, rig.width - 1)
    cx2 = np.clip(rect[:, 2], 0, rig.width - 1)
    cy1 = np.clip(rect[:, 1], 0, rig.height - 1)
    cy2 = np.clip(rect[:, 3], 0, rig.height - 1)
    inside = np.maximum(cx2 - cx1, 0) * np.maximum(cy2 - cy1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        trunc = np.where(area > 0, 1.0 - inside / area, 1.0)
    return np.where(valid, np.clip(trunc, 0.0, 1.0), 1.0)


def object_labels(
    scene: sc.Scene,
    view: View,
    rig: CameraRig,
    *,
    min_visible_pixels: int | None = None,
    min_box_height: float | None = None,
    max_depth: float = 80.0,
    min_listed_pixels: int | None = None,
) -> dict[str, np.ndarray]:
    """The KITTI label of a left view (see the module docstring for every field's definition).

    Args:
      scene: the world the view was rendered from.
      view: the rendered left view (:func:`render_view` with ``camera=2``).
      rig: the rig it was rendered with.
      min_visible_pixels: below this many visible pixels an object is DontCare (default: 0.03 %
        of the image, 140 px at 375 x 1242, at least 4).
      min_box_height: below this visible-box height (pixels) an object is DontCare (default:
        3 % of the image height, 11 px at 375 rows, at least 3).
      max_depth: metres; farther objects are DontCare.
      min_listed_pixels: objects with fewer visible pixels are left out (default: a quarter of
        ``min_visible_pixels``, at least 2).

    Returns:
      Arrays with the fields of :class:`jaxvision3d.data.kitti.KittiObjects` (``name``,
      ``truncated``, ``occluded``, ``alpha``, ``bbox (N, 4)``, ``dimensions (N, 3)`` h w l,
      ``location (N, 3)``, ``rotation_y``) plus ``object_index`` (index into the scene's
      objects), ``visible_fraction`` and ``visible_pixels``. Objects are ordered by depth; DontCare
      regions come last.
    """
    H, W = rig.height, rig.width
    if min_visible_pixels is None:
        min_visible_pixels = max(4, int(round(0.0003 * H * W)))
    if min_box_height is None:
        min_box_height = max(3.0, 0.03 * H)
    if min_listed_pixels is None:
        min_listed_pixels = max(2, min_visible_pixels // 4)
    vis = view.visible_pixels
    idx = np.flatnonzero((vis > 0) & (vis >= min_listed_pixels))
    boxes = boxes_in_camera(scene.object_boxes(view.time)[idx], view.T_world_cam)
    bbox = view.visible_box[idx]
    frac = vis[idx] / np.maximum(view.amodal_pixels[idx], 1)
    t1, t2, t3 = OCCLUSION_THRESHOLDS
    occ = np.where(frac >= t1, 0, np.where(frac >= t2, 1, np.where(frac >= t3, 2, 3)))
    height = bbox[:, 3] - bbox[:, 1]
    dontcare = (
        (vis[idx] < min_visible_pixels) | (height < min_box_height) | (boxes[:, 2] > max_depth)
    )
    names = scene.class_names()[idx].astype(object)
    names[dontcare] = "DontCare"
    trunc = truncation(boxes, rig)
    alpha = wrap_angle(boxes[:, 6] - np.arctan2(boxes[:, 0], boxes[:, 2]))
    # DontCare placeholders (KITTI devkit).
    trunc = np.where(dontcare, -1.0, trunc)
    occ = np.where(dontcare, -1, occ)
    alpha = np.where(dontcare, -10.0, alpha)
    dims = np.where(dontcare[:, None], -1.0, boxes[:, [3, 4, 5]])
    loc = np.where(dontcare[:, None], -1000.0, boxes[:, :3])
    ry = np.where(dontcare, -10.0, boxes[:, 6])
    order = np.lexsort((boxes[:, 2], dontcare))
    return {
        "name": np.asarray(names[order], dtype=str),
        "truncated": trunc[order],
        "occluded": occ[order].astype(np.int64),
        "alpha": alpha[order],
        "bbox": bbox[order].astype(np.float64),
        "dimensions": dims[order],
        "location": loc[order],
        "rotation_y": ry[order],
        "object_index": idx[order],
        "visible_fraction": frac[order],
        "visible_pixels": vis[idx][order],
    }
