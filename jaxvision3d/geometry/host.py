"""NumPy twins of the JAX geometry for data pipelines, tested against the JAX versions.

Data loading, augmentation and the synthetic renderer run on the host in float64 NumPy (no
device, no tracing, in worker processes); these are their one implementation of the pieces of
geometry they share with :mod:`jaxvision3d.geometry` (``tests/geometry/test_host.py`` checks them
against :mod:`.boxes3d` and :mod:`.poses` to 1e-9 in float64):

* :func:`box_corners`: the 8 corners of KITTI boxes ``[x, y, z, h, w, l, ry]``, in the order of
  :func:`.boxes3d.box_corners`; :func:`centred_box_corners`: the same corners of boxes given by
  centre, half extents and yaw (the renderer's primitives);
* :func:`clip_box_edges` / :func:`clipped_box_rectangles`: the 12 box edges clipped at a near
  plane and the rectangle of the kept points, the rule of :func:`.boxes3d.project_box`;
* :func:`iou_2d_pairs`: IoU of axis-aligned 2D boxes, broadcasting (all pairs of ``(N, 4)`` and
  ``(M, 4)`` boxes as ``iou_2d_pairs(a[:, None], b[None])``), as :func:`.iou.iou_2d_pairs`;
* :func:`rigid_inverse`: ``(R^T, -R^T t)`` of rigid transforms, as :func:`.poses.inverse`;
* :func:`rotation_error` / :func:`is_rotation`: the orthonormality check of rotation blocks
  read from files.

Arrays are float64 (:func:`iou_2d_pairs` keeps float32 inputs float32); nothing here imports
JAX.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BOX_EDGES",
    "box_corners",
    "centred_box_corners",
    "clip_box_edges",
    "clipped_box_rectangles",
    "iou_2d_pairs",
    "is_rotation",
    "rigid_inverse",
    "rotation_error",
]

#: The 12 edges of a box as corner index pairs (bottom face, top face, verticals), the same as
#: :data:`.boxes3d.BOX_EDGES`, for the corners of :func:`box_corners` and
#: :func:`centred_box_corners`.
BOX_EDGES = np.array([[0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3], [1, 2, 3, 0, 5, 6, 7, 4, 4, 5, 6, 7]]).T

_SIGN_L = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0])
_SIGN_W = np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
_TOP = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
# Signs (x', y', z') of the corners of a centred box, in the same order (y' down: -1 on top).
_CENTRED_SIGNS = np.array(
    [
        [1, 1, 1],
        [-1, 1, 1],
        [-1, 1, -1],
        [1, 1, -1],
        [1, -1, 1],
        [-1, -1, 1],
        [-1, -1, -1],
        [1, -1, -1],
    ],
    dtype=np.float64,
)


def box_corners(boxes) -> np.ndarray:
    """``(..., 8, 3)`` corners of KITTI boxes ``(..., 7)`` ``[x, y, z, h, w, l, ry]``.

    The order of :func:`.boxes3d.box_corners`: corners 0-3 on the bottom face (at the box's
    ``y``) with object-frame ``(x', z') = (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2), (+l/2,
    -w/2)``, corners 4-7 above them (``y' = -h``).
    """
    boxes = np.asarray(boxes, np.float64)
    x, y, z, h, w, l, ry = (boxes[..., i : i + 1] for i in range(7))
    ox, oz, oy = 0.5 * l * _SIGN_L, 0.5 * w * _SIGN_W, -h * _TOP
    c, s = np.cos(ry), np.sin(ry)
    return np.stack([x + c * ox + s * oz, y + oy, z - s * ox + c * oz], axis=-1)


def centred_box_corners(center, half, yaw) -> np.ndarray:
    """``(P, 8, 3)`` corners of oriented boxes given by centres ``(P, 3)``, half extents
    ``(P, 3)`` along their own axes and yaws ``(P,)`` about y (``R_y(yaw)`` maps box axes to
    the frame).

    The box with half extents ``(hx, hy, hz)`` is the KITTI box ``[cx, cy + hy, cz, 2 hy, 2 hz,
    2 hx, yaw]``; the corners come in the order of :func:`box_corners` (equal up to rounding:
    the sums are associated differently).
    """
    center, half, yaw = (np.asarray(a, np.float64) for a in (center, half, yaw))
    local = _CENTRED_SIGNS[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] + s * local[..., 2]
    z = -s * local[..., 0] + c * local[..., 2]
    return np.stack([x, local[..., 1], z], -1) + center[:, None, :]


def clip_box_edges(points, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 12 edges of boxes clipped at the plane ``depth >= near``.

    Args:
      points: ``(N, 8, 3)`` box corners in the order of :func:`box_corners` whose last
        coordinate is the depth: camera-frame points, or homogeneous image points ``(u w, v w,
        w)`` (projection is linear, so clipping there clips the 3D segment).
      near: depth of the plane, > 0.

    Returns:
      ``(pts (N, 24, 3), keep (N, 24) bool, depth (N, 24))``: both end points of every edge,
      an end point behind the plane moved to the edge's crossing; ``keep`` False for the end
      points of edges wholly behind the plane; ``depth`` the points' depth, at least
      ``near / 2`` (1 where not kept), safe to divide by.
    """
    a = points[:, BOX_EDGES[:, 0]]
    b = points[:, BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    in_a, in_b = za >= near, zb >= near
    cross = in_a != in_b
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    hit = a + t[..., None] * (b - a)
    pa = np.where(in_a[..., None], a, hit)
    pb = np.where(in_b[..., None], b, hit)
    pts = np.concatenate([pa, pb], axis=1)
    keep = np.concatenate([in_a | in_b, in_a | in_b], axis=1)
    depth = np.where(keep, np.maximum(pts[..., 2], 0.5 * near), 1.0)
    return pts, keep, depth


def clipped_box_rectangles(points, near: float = 0.1, *, K=None) -> tuple[np.ndarray, np.ndarray]:
    """Image rectangles of boxes clipped at a near plane (:func:`.boxes3d.project_box`'s rule).

    Args:
      points: ``(N, 8, 3)`` corners (order of :func:`box_corners`): with ``K`` None, homogeneous
        image points ``(u w, v w, w)`` (corners mapped by ``P``, clipped at ``w >= near``);
        with ``K``, camera-frame points (clipped at ``z >= near``).
      near: depth of the near plane, > 0.
      K: optional ``(3, 3)`` pinhole intrinsics: the clipped points are then projected as
        ``u = K00 x / z + K01 y / z + K02``, ``v = K11 y / z + K12`` (the synthetic renderer's
        rounding; it agrees with the homogeneous form ``(K p)_uv / z`` up to rounding).

    Returns:
      ``(rect (N, 4) float64 [x1, y1, x2, y2], valid (N,) bool)``; rows of boxes wholly behind
      the plane are invalid and zeros.
    """
    pts, keep, w = clip_box_edges(points, near)
    if K is None:
        u = pts[..., 0] / w
        v = pts[..., 1] / w
    else:
        u = K[0, 0] * pts[..., 0] / w + K[0, 1] * pts[..., 1] / w + K[0, 2]
        v = K[1, 1] * pts[..., 1] / w + K[1, 2]
    rect = np.stack(
        [
            np.where(keep, u, np.inf).min(-1),
            np.where(keep, v, np.inf).min(-1),
            np.where(keep, u, -np.inf).max(-1),
            np.where(keep, v, -np.inf).max(-1),
        ],
        -1,
    )
    valid = keep.any(-1)
    return np.where(valid[:, None], rect, 0.0), valid


def iou_2d_pairs(a, b) -> np.ndarray:
    """IoU of corresponding boxes ``[x1, y1, x2, y2]`` (KITTI: no ``+1``); broadcasts.

    Args:
      a: ``(..., 4)`` boxes, pixels; float arrays keep their dtype (others become float64).
      b: ``(..., 4)`` boxes, leading axes broadcastable with ``a``'s.

    Returns:
      ``(...)`` IoU, ``inter / max(union, 1e-8)``: degenerate (inverted or empty) boxes have
      area 0 and IoU 0. Equals :func:`.iou.iou_2d_pairs` up to rounding, except for unions
      below ``1e-8`` px^2.
    """
    a, b = _as_float(a), _as_float(b)
    iw = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    ih = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    inter = np.maximum(iw, 0.0) * np.maximum(ih, 0.0)
    area_a = np.maximum(a[..., 2] - a[..., 0], 0) * np.maximum(a[..., 3] - a[..., 1], 0)
    area_b = np.maximum(b[..., 2] - b[..., 0], 0) * np.maximum(b[..., 3] - b[..., 1], 0)
    return inter / np.maximum(area_a + area_b - inter, 1e-8)


def _as_float(x) -> np.ndarray:
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def rigid_inverse(T) -> np.ndarray:
    """``(..., 4, 4)`` inverses ``[R^T, -R^T t]`` of rigid transforms ``(..., 4, 4)`` or
    ``(..., 3, 4)`` (the formula of :func:`.poses.inverse`).

    It equals ``np.linalg.inv`` only as far as ``R`` is orthonormal: where a file's rounded
    rotations must be inverted exactly (KITTI odometry poses, ``data.sequence.inverse``),
    use ``np.linalg.inv``.
    """
    T = np.asarray(T, np.float64)
    if T.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"rigid transforms must be (..., 4, 4) or (..., 3, 4), got {T.shape}")
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros(T.shape[:-2] + (4, 4))
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.sum(Rt * t[..., None, :], axis=-1)
    out[..., 3, 3] = 1.0
    return out


def rotation_error(R) -> tuple[np.ndarray, np.ndarray]:
    """``(max |R^T R - I|, det R)`` of rotation blocks ``(..., 3, 3)`` (each ``(...)``).

    A block with a NaN gives NaN for both, silently (no ``RuntimeWarning``).
    """
    R = np.asarray(R, np.float64)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    with np.errstate(invalid="ignore"):
        det = np.linalg.det(R)
    return ortho, det


def is_rotation(R, tol: float = 1e-3) -> np.ndarray:
    """``(...)`` bool: ``R`` is orthonormal with determinant 1 to ``tol`` (NaN: False)."""
    ortho, det = rotation_error(R)
    return (ortho <= tol) & (np.abs(det - 1.0) <= tol)
