"""Drawing helpers on uint8 RGB images (numpy in, numpy out; inputs are never modified)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from jaxvision3d.geometry import boxes3d

# A cross on the front face (corners 0, 3, 7, 4 of ``boxes3d.box_corners``) shows the heading.
_FRONT_CROSS = ((0, 7), (3, 4))


def _color(c) -> tuple[int, int, int]:
    return tuple(int(x) for x in c)


def draw_polylines(
    image: np.ndarray,
    lines: Iterable[np.ndarray],
    *,
    color=(255, 255, 0),
    thickness: int = 1,
    valid: Iterable[np.ndarray] | None = None,
) -> np.ndarray:
    """Draw pixel polylines ``(n, 2)``; segments touching an invalid point are skipped."""
    out = np.ascontiguousarray(image).copy()
    valid = list(valid) if valid is not None else None
    for i, line in enumerate(lines):
        line = np.asarray(line, np.float64)
        ok = np.isfinite(line).all(1) if valid is None else np.asarray(valid[i], bool)
        for a in range(len(line) - 1):
            if ok[a] and ok[a + 1]:
                p, q = np.round(line[a]).astype(int), np.round(line[a + 1]).astype(int)
                cv2.line(out, tuple(p), tuple(q), _color(color), thickness, cv2.LINE_AA)
    return out


def draw_boxes3d(
    image: np.ndarray,
    P: np.ndarray,
    boxes: np.ndarray,
    *,
    colors: Sequence | None = None,
    thickness: int = 2,
    labels: Sequence[str] | None = None,
) -> np.ndarray:
    """Draw KITTI boxes ``(N, 7)`` = ``[x, y, z, h, w, l, ry]`` projected with ``P`` (3x4).

    Edges with an endpoint behind the camera are skipped; the front face gets a cross so that the
    heading is visible.
    """
    out = np.ascontiguousarray(image).copy()
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(boxes) == 0:
        return out
    corners = np.asarray(boxes3d.box_corners(boxes))
    uv, z = boxes3d.project_points(np.asarray(P, np.float64), corners)
    uv, z = np.asarray(uv), np.asarray(z)
    for i in range(len(boxes)):
        color = _color(colors[i] if colors is not None else (0, 255, 0))
        for a, b in tuple(boxes3d.BOX_EDGES) + _FRONT_CROSS:
            if z[i, a] > 0.1 and z[i, b] > 0.1:
                p, q = np.round(uv[i, a]).astype(int), np.round(uv[i, b]).astype(int)
                cv2.line(out, tuple(p), tuple(q), color, thickness, cv2.LINE_AA)
        if labels is not None and z[i].min() > 0.1:
            x0, y0 = np.round(uv[i].min(0)).astype(int)
            cv2.putText(
                out,
                str(labels[i]),
                (x0, max(y0 - 3, 10)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                color,
                1,
                cv2.LINE_AA,
            )
    return out


def colorize_depth(
    depth: np.ndarray, *, max_depth: float | None = None, invalid_color=(0, 0, 0)
) -> np.ndarray:
    """RGB uint8 colour map of a depth map (near = warm); ``depth <= 0`` or non-finite -> black."""
    depth = np.asarray(depth, np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if max_depth is None:
        max_depth = float(np.percentile(depth[valid], 95)) if valid.any() else 1.0
    inv = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0.0)
    scaled = np.clip(inv / (1.0 / max(max_depth, 1e-6)) / 10.0, 0, 1)  # 1/depth, 10x range
    scaled = np.clip(np.sqrt(scaled), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~valid] = invalid_color
    return rgb


def bev_image(
    points: np.ndarray | None = None,
    boxes: Sequence[np.ndarray] = (),
    *,
    colors: Sequence = ((0, 255, 0),),
    x_range=(-30.0, 30.0),
    z_range=(0.0, 60.0),
    resolution: float = 0.1,
) -> np.ndarray:
    """Bird's-eye view (x right, z up the image) of camera-frame points and box sets.

    Args:
      points: ``(N, 3)`` camera-frame points drawn grey, or None.
      boxes: a sequence of ``(N_k, 7)`` KITTI box arrays, drawn with ``colors[k]``.
      resolution: metres per pixel.
    """
    w = int(round((x_range[1] - x_range[0]) / resolution))
    h = int(round((z_range[1] - z_range[0]) / resolution))
    out = np.full((h, w, 3), 255, np.uint8)

    def to_px(x, z):
        return np.stack([(x - x_range[0]) / resolution, (z_range[1] - z) / resolution], -1)

    for zm in np.arange(np.ceil(z_range[0] / 10) * 10, z_range[1], 10.0):  # 10 m rings
        y = int(round((z_range[1] - zm) / resolution))
        cv2.line(out, (0, y), (w - 1, y), (225, 225, 225), 1)
    if points is not None and len(points):
        p = np.round(to_px(points[:, 0], points[:, 2])).astype(int)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        out[p[ok, 1], p[ok, 0]] = (120, 120, 120)
    for k, set_k in enumerate(boxes):
        set_k = np.asarray(set_k, np.float64).reshape(-1, 7)
        if len(set_k) == 0:
            continue
        color = _color(colors[k % len(colors)])
        corners = np.asarray(boxes3d.bev_corners(set_k))  # (N, 4, 2) in (x, z)
        for quad in corners:
            poly = np.round(to_px(quad[:, 0], quad[:, 1])).astype(np.int32)
            cv2.polylines(out, [poly], True, color, 2, cv2.LINE_AA)
            cv2.line(out, tuple(poly[0]), tuple(poly[3]), color, 4, cv2.LINE_AA)  # front edge
    return out


def bev_point_clouds(
    clouds: Sequence[np.ndarray],
    *,
    colors: Sequence = ((120, 120, 120),),
    x_range=(-30.0, 30.0),
    z_range=(0.0, 60.0),
    resolution: float = 0.1,
) -> np.ndarray:
    """Bird's-eye view (x right, z up the image) of camera-frame point clouds, drawn in order.

    Args:
      clouds: ``(N_k, 3)`` camera-frame points per cloud (metres).
      colors: per cloud, one RGB colour or ``(N_k, 3)`` per-point colours (uint8).
      x_range, z_range: metres shown; resolution: metres per pixel.

    Returns:
      ``(H, W, 3)`` uint8 RGB on white, with 10 m range lines.
    """
    out = bev_image(None, (), x_range=x_range, z_range=z_range, resolution=resolution)
    h, w = out.shape[:2]
    for k, pts in enumerate(clouds):
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        col = np.asarray(colors[k % len(colors)], np.uint8)
        col = np.broadcast_to(col, (len(pts), 3)) if col.ndim == 1 else col.reshape(-1, 3)
        u = np.floor((pts[:, 0] - x_range[0]) / resolution).astype(np.int64)
        v = np.floor((z_range[1] - pts[:, 2]) / resolution).astype(np.int64)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        out[v[ok], u[ok]] = col[ok]
    return out
