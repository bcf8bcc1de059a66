"""Vectorised ray casting of the synthetic world: images, exact depth, instance masks, labels.

Every pixel's viewing ray is intersected analytically with the ground plane ``y = mount_height``
and with every oriented box (slab method in the box's own frame) that can project into the
image; a z-buffer keeps the nearest hit. For the pinhole the ray of pixel ``(u, v)`` is
``((u - cx) / fx, (v - cy) / fy, 1)``, which separates into a row part and a column part, so the
slab test of a box costs a handful of operations on the pixels of its projected rectangle:

* ground pixel: ``depth = mount_height * fy / (v - cy)`` exactly (up to float32 rounding);
* box pixel: the back-projected point ``depth * ray`` lies on the box's surface.

The camera must be level (its rotation in the world is about the y axis only), which holds for
every pose the generators produce; the ground is then the plane ``y = mount_height`` of every
camera.

Appearance (all view-independent, so that two views of a surface agree photometrically): Lambert
shading with a sun and a sky dome, sun shadows cast by every box onto the ground (boxes receive no
shadows), anti-aliased procedural textures (mip-mapped noise, box-filtered markings and windows),
and distance fog towards the horizon colour.

Implementation: the shading works on the flat lists of sky, ground and box pixels, with planar
``(3, N)`` float32 colours (contiguous per channel); each pattern is evaluated only on the
pixels it can affect (the zones of the road cross-section, dashed lines, facade windows, the
next mip level of a texture), and the hot helpers reuse their temporaries in place. On arrays
of ~10^5 pixels numpy's cost is memory traffic and the page faults of fresh allocations more
than arithmetic.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from jaxvision3d.data.synthetic import scene as sc
from jaxvision3d.data.synthetic.noise import NoiseTexture
from jaxvision3d.data.synthetic.rig import CameraRig
from jaxvision3d.errors import Jaxvision3dError
from jaxvision3d.geometry import host

__all__ = ["View", "render_view", "camera_pose", "box_rectangles"]

_NEAR = 0.05  # metres: nearest ray hit considered
_FAR = 400.0  # metres: primitives farther than this are not drawn
_SHADOW_FAR = 80.0  # metres: shadows of primitives farther than this are not drawn
_BATCH_AREA = 4000  # pixels: objects / structures with smaller windows are cast in one batch
_NO_SHADOW = (sc.MAT_TYRE, sc.MAT_POLE, sc.MAT_SIGN)  # thin or hidden boxes cast no shadow


@dataclasses.dataclass
class View:
    """One rendered camera image with its exact geometry.

    Attributes:
      image: ``(H, W, 3)`` uint8 RGB.
      depth: ``(H, W)`` float32 z-depth in metres in this camera's frame; 0 for sky (and for
        fisheye pixels without a ray or behind the image plane).
      distance: ``(H, W)`` float32 distance from the optical centre along the ray, metres; 0 for
        sky.
      instance: ``(H, W)`` int32 index of the labelled object seen at each pixel, -1 elsewhere.
      surface: ``(H, W)`` uint8: 0 sky / no ray, 1 ground, 2 structure, 3 object.
      reflectance: ``(H, W)`` float32 albedo luminance in [0, 1] (LiDAR intensity).
      amodal_pixels: ``(O,)`` int: pixels each object would cover with nothing in front of it
        (inside the image).
      visible_pixels: ``(O,)`` int: pixels where the object is the nearest surface.
      visible_box: ``(O, 4)`` float64 ``x1, y1, x2, y2``: the rectangle covered by the visible
        pixels (pixel edges, i.e. centres -/+ 0.5), clipped to ``[0, W - 1] x [0, H - 1]`` like
        KITTI's boxes and ``boxes3d.project_box``; NaN where none.
      T_world_cam: ``(4, 4)`` pose of this camera.
      time: seconds.
    """

    image: np.ndarray
    depth: np.ndarray
    distance: np.ndarray
    instance: np.ndarray
    surface: np.ndarray
    reflectance: np.ndarray
    amodal_pixels: np.ndarray
    visible_pixels: np.ndarray
    visible_box: np.ndarray
    T_world_cam: np.ndarray
    time: float


# =====================================================================================
# Per-rig and per-scene caches
# =====================================================================================
@dataclasses.dataclass
class _Rays:
    dx: np.ndarray  # broadcastable to (H, W)
    dy: np.ndarray
    dz: np.ndarray
    valid: np.ndarray  # (H, W)
    norm: np.ndarray  # |d|, broadcastable
    dx1: np.ndarray  # pinhole: (W,) float32 column part of the rays
    dy1: np.ndarray  # pinhole: (H,) float32 row part of the rays
    t_ground: np.ndarray  # ray parameter of the ground hit (inf above the horizon), float32
    focal: float
    pinhole: bool
    # Flat float32 per-pixel tables (row-major over the ray grid), gathered by the shading:
    # the ray (px_dx, px_dy, px_dz) with |d| = px_n computed in float32, and the float32 casts
    # of the float64 norm and z component that turn ray parameters into distance and depth.
    px_dx: np.ndarray
    px_dy: np.ndarray
    px_dz: np.ndarray | np.float32  # the scalar 1 for the pinhole
    px_n: np.ndarray
    px_norm: np.ndarray
    px_dz64: np.ndarray | None  # None for the pinhole (dz = 1)


def _pixel_tables(dx, dy, dz, norm, pinhole: bool) -> dict:
    """The flat ``px_*`` fields of :class:`_Rays` for a ray grid (broadcastable pieces)."""
    f32 = np.float32
    shape = np.broadcast_shapes(dx.shape, dy.shape, dz.shape)
    if pinhole:
        pdx = np.tile(dx[0].astype(f32), shape[0])
        pdy = np.repeat(dy[:, 0].astype(f32), shape[1])
        pdz = f32(1.0)
        n = np.sqrt(pdx * pdx + pdy * pdy + 1.0)
        dz64 = None
    else:
        pdx, pdy, pdz = (np.broadcast_to(a, shape).reshape(-1).astype(f32) for a in (dx, dy, dz))
        n = np.sqrt(pdx * pdx + pdy * pdy + pdz * pdz)
        dz64 = np.broadcast_to(dz, shape).reshape(-1).astype(f32)
    px_norm = np.broadcast_to(norm, shape).reshape(-1).astype(f32)
    return dict(px_dx=pdx, px_dy=pdy, px_dz=pdz, px_n=n, px_norm=px_norm, px_dz64=dz64)


@functools.lru_cache(maxsize=8)
def _rays(rig: CameraRig) -> _Rays:
    dx, dy, dz, valid = rig.rays()
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    with np.errstate(divide="ignore"):
        tg = np.where(dy > 1e-9, rig.mount_height / np.where(dy > 1e-9, dy, 1.0), np.inf)
    if not rig.is_pinhole:
        tg = np.where(valid, tg, np.inf)
    dx1 = dx[0].astype(np.float32) if rig.is_pinhole else None
    dy1 = dy[:, 0].astype(np.float32) if rig.is_pinhole else None
    return _Rays(
        dx,
        dy,
        dz,
        valid,
        norm,
        dx1,
        dy1,
        tg.astype(np.float32),
        float(np.sqrt(rig.fx * rig.fy)),
        rig.is_pinhole,
        **_pixel_tables(dx, dy, dz, norm, rig.is_pinhole),
    )


_SKY_FACTOR = 4  # the sky is shaded on a grid this many times coarser, then upsampled


@functools.lru_cache(maxsize=8)
def _sky_rays(rig: CameraRig) -> _Rays:
    """Pinhole rays of a coarse grid (``_SKY_FACTOR``) over the rows above the horizon.

    Coarse pixel ``(i, j)`` sits at full-resolution coordinates ``f i + (f - 1) / 2``, where
    ``cv2.resize`` by ``f`` puts it. Only rows up to one past the horizon are kept; the sky below
    the horizon is the horizon colour.
    """
    f = _SKY_FACTOR
    H, W = -(-rig.height // f), -(-rig.width // f)
    rows = int(np.clip(np.floor((rig.cy - (f - 1) / 2) / f) + 2, 1, H))
    dx = ((f * np.arange(W) + (f - 1) / 2 - rig.cx) / rig.fx)[None, :]
    dy = ((f * np.arange(rows) + (f - 1) / 2 - rig.cy) / rig.fy)[:, None]
    dz = np.ones((1, 1))
    norm = np.sqrt(dx * dx + dy * dy + 1.0)
    return _Rays(
        dx, dy, dz, np.ones((H, W), bool), norm, dx[0].astype(np.float32),
        dy[:, 0].astype(np.float32), np.zeros((rows, 1), np.float32),
        float(np.sqrt(rig.fx * rig.fy)) / f, True, **_pixel_tables(dx, dy, dz, norm, True),
    )  # fmt: skip


@functools.lru_cache(maxsize=4)
def _textures(seed: int) -> tuple[NoiseTexture, NoiseTexture]:
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x7E57])
    return NoiseTexture(rng, size=256, beta=1.0), NoiseTexture(rng, size=128, beta=0.6)


def camera_pose(T_world_left: np.ndarray, rig: CameraRig, camera: int) -> np.ndarray:
    """``T_world_cam`` of camera ``camera`` (2 = left, 3 = right; 0/1 alias them)."""
    T = np.eye(4)
    T[:3, 3] = rig.camera_offset(camera)
    return T_world_left @ T


# =====================================================================================
# Box rectangles
# =====================================================================================
#: ``(P, 8, 3)`` corners of oriented boxes from centres, half extents and yaws (corners ``i``
#: and ``i + 4`` are joined by an edge, as are 0-1-2-3 and 4-5-6-7).
_corners = host.centred_box_corners


def box_rectangles(corners: np.ndarray, K: np.ndarray, *, near: float = 0.1) -> tuple:
    """Image rectangles of boxes given by their corners, clipped at the plane ``z = near``.

    Args:
      corners: ``(P, 8, 3)`` box corners in the camera frame (order of :func:`_corners`).
      K: ``(3, 3)`` intrinsics (pinhole).
      near: metres.

    Returns:
      ``(rect (P, 4) [u1, v1, u2, v2] float64, valid (P,))``; invalid where the whole box is
      behind the near plane (:func:`jaxvision3d.geometry.host.clipped_box_rectangles`).
    """
    return host.clipped_box_rectangles(corners, near, K=K)


def _windows(rect, valid, H, W):
    """Integer pixel windows ``[v0, v1) x [u0, u1)`` covering float rectangles (+1 px margin)."""
    u0 = _uclip(np.floor(rect[:, 0]) - 1, 0, W).astype(np.int64)
    v0 = _uclip(np.floor(rect[:, 1]) - 1, 0, H).astype(np.int64)
    u1 = _uclip(np.ceil(rect[:, 2]) + 2, 0, W).astype(np.int64)
    v1 = _uclip(np.ceil(rect[:, 3]) + 2, 0, H).astype(np.int64)
    ok = valid & (u1 > u0) & (v1 > v0)
    return np.stack([v0, v1, u0, u1], -1), ok


def _sub(a: np.ndarray, v0, v1, u0, u1) -> np.ndarray:
    """Window of a broadcastable ray component (axes of size 1 stay whole)."""
    rs = slice(v0, v1) if a.shape[0] > 1 else slice(None)
    cs = slice(u0, u1) if a.shape[1] > 1 else slice(None)
    return a[rs, cs]


# =====================================================================================
# Rendering
# =====================================================================================
def render_view(
    scene: sc.Scene,
    rig: CameraRig,
    *,
    T_world_cam: np.ndarray | None = None,
    time: float = 0.0,
    camera: int = 2,
) -> View:
    """Renders one camera of the rig.

    Args:
      scene: the world.
      rig: cameras (intrinsics, baseline); its ``mount_height`` must be the scene's.
      T_world_cam: ``(4, 4)`` pose of the *left* camera (default: the scene's ego pose at
        ``time``); the rotation must be about the y axis only (a level camera) and the camera
        at height 0.
      time: seconds (object positions).
      camera: 2 (left) or 3 (right, ``rig.baseline`` to the right of the left camera); 0 and 1
        alias 2 and 3 (they coincide in this rig).

    Returns:
      The :class:`View`.

    Raises:
      Jaxvision3dError: an unknown camera, a pose that is not level, or a rig mounted at
        another height than the scene was generated for.
    """
    T_world_cam, theta, pos = _camera_in_world(scene, rig, T_world_cam, time, camera)
    H, W = rig.height, rig.width
    rays = _rays(rig)
    n_obj = scene.num_objects
    ct, st = np.cos(theta), np.sin(theta)
    boxes, casters = _boxes_in_view(scene, rig, rays, time, theta, ct, st, pos)
    obj_win, batched = _object_windows(boxes, n_obj, H, W, rays.pinhole)
    zbuf, pid, amodal = _zbuffer(rays, boxes, obj_win, batched, n_obj, H, W)
    px = _classify_pixels(zbuf, pid, boxes.owner, rays)
    image, refl = _shade_view(scene, rig, rays, px, boxes, casters, ct, st, pos)
    visible, vbox = _object_visibility(px, n_obj, H, W)
    return View(
        image=image,
        depth=px.depth.reshape(H, W),
        distance=px.distance.reshape(H, W),
        instance=px.owner_flat.reshape(H, W),
        surface=px.surface.reshape(H, W),
        reflectance=refl.reshape(H, W),
        amodal_pixels=np.maximum(amodal, visible),
        visible_pixels=visible,
        visible_box=vbox,
        T_world_cam=T_world_cam,
        time=float(time),
    )


def _camera_in_world(scene, rig, T_world_cam, time, camera) -> tuple[np.ndarray, float, np.ndarray]:
    """``(T_world_cam, yaw theta, position)`` of the rendered camera, checked level, at height 0
    and on a rig mounted as high as the scene's camera."""
    if camera not in (0, 1, 2, 3):
        raise Jaxvision3dError(f"camera must be 2 (left) or 3 (right), got {camera!r}")
    if T_world_cam is None:
        T_world_cam = scene.ego_pose(time)
    T_world_cam = camera_pose(np.asarray(T_world_cam, np.float64), rig, camera)
    R = T_world_cam[:3, :3]
    if abs(R[1, 1] - 1.0) > 1e-9 or abs(R[0, 1]) > 1e-9 or abs(R[2, 1]) > 1e-9:
        raise Jaxvision3dError(
            "the camera must be level: its rotation must be about the y axis only"
        )
    theta = float(np.arctan2(R[0, 2], R[0, 0]))
    pos = T_world_cam[:3, 3]
    if abs(pos[1]) > 1e-9:
        raise Jaxvision3dError(
            f"the camera must stay at height 0 (ground at y = mount_height), got {pos}"
        )
    if abs(rig.mount_height - scene.mount_height) > 1e-9:
        raise Jaxvision3dError(
            f"rig {rig.name!r} is mounted {rig.mount_height} m high but the scene was generated "
            f"for {scene.mount_height} m; generate the scene with mount_height=rig.mount_height"
        )
    return T_world_cam, theta, pos


@dataclasses.dataclass
class _Boxes:
    """The primitives a view ray-casts (those with a pixel window), in its camera frame."""

    prims: sc.Primitives
    win: np.ndarray  # (B, 4) int64 pixel windows [v0, v1) x [u0, u1)
    owner: np.ndarray  # (B,) labelled object, -1 for structures
    center: np.ndarray  # (B, 3) camera frame
    half: np.ndarray  # (B, 3)
    cos_y: np.ndarray  # (B,) of the yaw in the camera frame
    sin_y: np.ndarray


def _boxes_in_view(scene, rig, rays, time, theta, ct, st, pos) -> tuple[_Boxes, tuple]:
    """The boxes to cast and the shadow casters ``(half, centre, yaw)`` (camera frame)."""
    H, W = rig.height, rig.width
    prims = scene.primitives(time)
    rel = prims.center - pos
    cam_c = np.stack(
        [ct * rel[:, 0] - st * rel[:, 2], rel[:, 1], st * rel[:, 0] + ct * rel[:, 2]], -1
    )
    cam_yaw = prims.yaw - theta
    radius = np.linalg.norm(prims.half, axis=1)
    dist = np.linalg.norm(cam_c, axis=1)
    cast = (dist < _SHADOW_FAR) & ~np.isin(prims.material, _NO_SHADOW)
    casters = (prims.half[cast], cam_c[cast], cam_yaw[cast])
    keep = np.flatnonzero((dist - radius < _FAR) & (cam_c[:, 2] + radius > _NEAR))
    prims = prims.select(keep)
    cam_c, cam_yaw = cam_c[keep], cam_yaw[keep]
    if rays.pinhole:
        rect, rvalid = box_rectangles(_corners(cam_c, prims.half, cam_yaw), rig.K, near=_NEAR)
        win, wok = _windows(rect, rvalid, H, W)
    else:
        win, wok = _fisheye_windows(rig, cam_c, radius[keep])
    todo = np.flatnonzero(wok)
    boxes = _Boxes(
        prims=prims.select(todo),
        win=win[todo],
        owner=prims.owner[todo],
        center=cam_c[todo],
        half=prims.half[todo],
        cos_y=np.cos(cam_yaw[todo]),
        sin_y=np.sin(cam_yaw[todo]),
    )
    return boxes, casters


def _object_windows(boxes: _Boxes, n_obj: int, H: int, W: int, pinhole: bool) -> tuple:
    """Union windows ``(O, 4)`` of each object's parts (its amodal mask lives there) and which
    boxes ``(B,)`` are cast in one batch (those of small objects and small structures)."""
    win, owner = boxes.win, boxes.owner
    obj_win = np.zeros((n_obj, 4), np.int64)
    obj_win[:, 0], obj_win[:, 2] = H, W
    own = owner >= 0
    if own.any():
        o = owner[own]
        np.minimum.at(obj_win[:, 0], o, win[own, 0])
        np.maximum.at(obj_win[:, 1], o, win[own, 1])
        np.minimum.at(obj_win[:, 2], o, win[own, 2])
        np.maximum.at(obj_win[:, 3], o, win[own, 3])
    area = (win[:, 1] - win[:, 0]) * (win[:, 3] - win[:, 2])
    obj_area = np.maximum(obj_win[:, 1] - obj_win[:, 0], 0) * np.maximum(
        obj_win[:, 3] - obj_win[:, 2], 0
    )
    batched = np.where(own, obj_area[np.maximum(owner, 0)] <= _BATCH_AREA, area <= _BATCH_AREA)
    if not pinhole:
        batched[:] = False
    return obj_win, batched


def _zbuffer(rays, boxes: _Boxes, obj_win, batched, n_obj: int, H: int, W: int) -> tuple:
    """z-buffer ``(H, W)`` float32 (ground, then boxes; inf without a hit), nearest box index
    ``(H, W)`` int32 (-1: none) and amodal pixel counts ``(O,)``."""
    win, owner = boxes.win, boxes.owner
    zbuf = np.array(np.broadcast_to(rays.t_ground, (H, W)), dtype=np.float32)
    pid = np.full((H, W), -1, np.int32)
    amodal = np.zeros(n_obj, np.int64)
    amodal_masks: dict[int, np.ndarray] = {}
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        slabs = (
            _ragged_slabs(rays, boxes.center, boxes.half, boxes.cos_y, boxes.sin_y, win)
            if rays.pinhole
            else None
        )
        for j in np.flatnonzero(~batched):
            v0, v1, u0, u1 = (int(x) for x in win[j])
            tn, tf = _box_slab(rays, boxes, slabs, j, v0, v1, u0, u1)
            hit = (tn <= tf) & (tn > _NEAR)
            zw = zbuf[v0:v1, u0:u1]
            closer = hit & (tn < zw)
            np.copyto(zw, tn, where=closer)
            np.copyto(pid[v0:v1, u0:u1], np.int32(j), where=closer)
            o = owner[j]
            if o >= 0:
                ov0, ov1, ou0, ou1 = obj_win[o]
                m = amodal_masks.get(o)
                if m is None:
                    m = amodal_masks[o] = np.zeros((ov1 - ov0, ou1 - ou0), bool)
                m[v0 - ov0 : v1 - ov0, u0 - ou0 : u1 - ou0] |= hit
        if batched.any():
            _batched_pass(np.flatnonzero(batched), win, slabs, owner, obj_win, zbuf, pid, amodal, W)
    for o, m in amodal_masks.items():
        amodal[o] = int(np.count_nonzero(m))
    if not rays.pinhole:
        zbuf[~rays.valid] = np.inf
        pid[~rays.valid] = -1
    return zbuf, pid, amodal


def _box_slab(rays, boxes: _Boxes, slabs, j: int, v0, v1, u0, u1) -> tuple:
    """Slab interval ``(tn, tf)`` of box ``j`` over its window (from the ragged pinhole tables
    when given, else :func:`_slab_2d`)."""
    if slabs is None:
        return _slab_2d(
            rays, boxes.center[j], boxes.half[j], boxes.cos_y[j], boxes.sin_y[j], v0, v1, u0, u1
        )
    colptr, rowptr, tn_xz, tf_xz, tn_y, tf_y = slabs
    c0, r0 = colptr[j], rowptr[j]
    cx_ = slice(c0, c0 + u1 - u0)
    ry_ = slice(r0, r0 + v1 - v0)
    tn = np.maximum(tn_xz[None, cx_], tn_y[ry_, None])
    tf = np.minimum(tf_xz[None, cx_], tf_y[ry_, None])
    return tn, tf


@dataclasses.dataclass
class _Pixels:
    """Flat per-pixel classification and geometry of a view."""

    zflat: np.ndarray  # z-buffer (ray parameters), inf without a hit
    pflat: np.ndarray  # box index, -1 for none
    pid1: np.ndarray  # pflat + 1 (index of the per-box tables with entry 0 for no box)
    finite: np.ndarray  # a ground or box hit
    box_idx: np.ndarray  # flat indices of box pixels
    ground_idx: np.ndarray  # flat indices of ground pixels
    owner_flat: np.ndarray  # int32 labelled object, -1 elsewhere
    surface: np.ndarray  # uint8 0 sky / no ray, 1 ground, 2 structure, 3 object
    distance: np.ndarray  # float32 along the ray, 0 for sky
    depth: np.ndarray  # float32 z-depth, 0 for sky


def _classify_pixels(zbuf, pid, owner, rays) -> _Pixels:
    zflat, pflat = zbuf.reshape(-1), pid.reshape(-1)
    finite = np.isfinite(zflat)  # box pixels are always finite
    is_box = pflat >= 0
    box_idx = np.flatnonzero(is_box)
    ground_idx = np.flatnonzero(finite & ~is_box)
    # Per-primitive tables indexed by pid + 1 (entry 0: no primitive, i.e. ground or sky).
    pid1 = pflat + 1
    owner_flat = np.concatenate([[-1], owner]).astype(np.int32).take(pid1)
    surface = np.concatenate([[1], np.where(owner >= 0, 3, 2)]).astype(np.uint8).take(pid1)
    surface *= finite  # sky (and fisheye pixels without a ray): 0
    t_flat = np.where(finite, zflat, np.float32(0.0))
    distance = t_flat * rays.px_norm
    depth = t_flat.copy() if rays.px_dz64 is None else t_flat * rays.px_dz64
    if not rays.pinhole:
        depth = np.maximum(depth, 0.0)
    return _Pixels(
        zflat, pflat, pid1, finite, box_idx, ground_idx, owner_flat, surface, distance, depth
    )


def _shade_view(scene, rig, rays, px: _Pixels, boxes: _Boxes, casters, ct, st, pos) -> tuple:
    """The ``(H, W, 3)`` uint8 image and the ``(H * W,)`` float32 reflectance of a view.

    Colours are planar, (3, pixels): per-channel rows are contiguous, which is several times
    faster in numpy than the columns of an (pixels, 3) array. Each group of pixels (sky,
    ground, boxes) is quantised on its own (cv2.convertScaleAbs: round(255 exposure colour),
    saturated) and written into the uint8 planes of the image.
    """
    H, W = rig.height, rig.width
    HW = H * W
    lit = scene.lighting
    L = lit.sun
    L_cam = np.array([ct * L[0] - st * L[2], L[1], st * L[0] + ct * L[2]])
    alpha = 255.0 * lit.exposure
    planes = np.zeros((3, HW), np.uint8)

    def put(idx, colour):
        """Quantises planar colours of the pixels ``idx`` (a slice or indices) into the image."""
        quantised = cv2.convertScaleAbs(colour, alpha=alpha)
        for c in range(3):  # row by row: faster than one 2D fancy assignment
            planes[c, idx] = quantised[c]

    refl = np.zeros(HW, np.float32)
    clouds = _textures(scene.seed)[1]
    if rays.pinhole and H >= 4 * _SKY_FACTOR and W >= 4 * _SKY_FACTOR:
        if not px.finite.all():
            # The sky image over the rows where there can be sky; ground and box pixels there
            # are overwritten below.
            sky = _coarse_sky(rig, ct, st, lit, clouds)
            put(slice(0, sky.shape[1]), sky)
    else:
        sky_idx = np.flatnonzero(~px.finite & np.broadcast_to(rays.valid, (H, W)).reshape(-1))
        if sky_idx.size:
            put(sky_idx, _sky_colour(rays, sky_idx, ct, st, lit, clouds))
    ground_idx, box_idx = px.ground_idx, px.box_idx
    if ground_idx.size:
        col, refl[ground_idx] = _shade_ground(
            scene, rig, rays, ground_idx, px.zflat, px.distance, casters, L_cam, ct, st, pos
        )
        put(ground_idx, col)
    if box_idx.size:
        # Sorted by material, so that each material's code works on a contiguous slice.
        mat_px = np.concatenate([[0], boxes.prims.material]).astype(np.uint8).take(px.pid1[box_idx])
        order = np.argsort(mat_px, kind="stable")
        box_idx = box_idx[order]
        col, refl[box_idx] = _shade_boxes(
            scene,
            rays,
            box_idx,
            mat_px[order],
            px.pflat,
            px.zflat,
            px.distance,
            boxes.prims,
            boxes.center,
            boxes.cos_y,
            boxes.sin_y,
            L_cam,
        )
        put(box_idx, col)
    image = cv2.merge([planes[c].reshape(H, W) for c in range(3)])
    if not rays.pinhole:
        image[~rays.valid] = 0
    return image, refl


def _object_visibility(px: _Pixels, n_obj: int, H: int, W: int) -> tuple:
    """Visible pixel counts ``(O,)`` and boxes ``(O, 4)`` (NaN where none) of the objects.

    Both are order-free reductions (counts, minima, maxima) over the box pixels.
    """
    box_idx, owner_flat = px.box_idx, px.owner_flat
    vis_idx = box_idx[owner_flat[box_idx] >= 0]
    o = owner_flat[vis_idx]
    visible = np.bincount(o, minlength=n_obj).astype(np.int64)
    vbox = np.full((n_obj, 4), np.nan)
    if vis_idx.size:
        vv, uu = np.divmod(vis_idx, W)
        lo_u = np.full(n_obj, W, np.int64)
        lo_v = np.full(n_obj, H, np.int64)
        hi_u = np.full(n_obj, -1, np.int64)
        hi_v = np.full(n_obj, -1, np.int64)
        np.minimum.at(lo_u, o, uu)
        np.minimum.at(lo_v, o, vv)
        np.maximum.at(hi_u, o, uu)
        np.maximum.at(hi_v, o, vv)
        seen = visible > 0
        edges = np.stack([lo_u - 0.5, lo_v - 0.5, hi_u + 0.5, hi_v + 0.5], -1)
        edges[:, [0, 2]] = _uclip(edges[:, [0, 2]], 0.0, W - 1.0)
        edges[:, [1, 3]] = _uclip(edges[:, [1, 3]], 0.0, H - 1.0)
        vbox[seen] = edges[seen]
    return visible, vbox


def _shade_ground(scene, rig, rays, idx, zflat, distance, casters, L_cam, ct, st, pos):
    """Colour ``(3, N)`` (fogged) and albedo luminance ``(N,)`` of ground pixels ``idx``."""
    lit = scene.lighting
    f32 = np.float32
    colour = np.empty((3, idx.size), f32)
    for part in _chunks(idx.size):
        colour[:, part] = _ground_albedo(scene, rays, idx[part], zflat, ct, st, pos)
    refl = colour.mean(0)
    sun = f32(max(-L_cam[1], 0.0))
    if lit.shadows and lit.sun[1] < -1e-3 and casters[0].shape[0]:
        shadow = np.zeros((rig.height, rig.width), f32)
        ground = np.zeros(shadow.size, bool)
        ground[idx] = True
        _ground_shadows(shadow, ground, *casters, rays, rig, L_cam, scene.mount_height)
        light = f32(1.0) - shadow.reshape(-1)[idx]
        light *= sun
    else:
        light = np.full(idx.size, sun, f32)
    irr = np.empty_like(light)
    for c in range(3):
        # albedo * (ambient + sun * light), in place
        np.multiply(light, f32(lit.sun_color[c]), out=irr)
        irr += f32(lit.ambient[c])
        colour[c] *= irr
    _fog(colour, distance[idx], lit)
    return colour, refl


_SHADE_CHUNK = 16384  # pixels textured at a time, see _chunks


def _chunks(n: int) -> list[slice]:
    """Slices of at most ``_SHADE_CHUNK`` of ``n`` pixels.

    The per-pixel texturing runs chunk by chunk (each pixel's result is independent of the
    others, so chunking changes nothing): that bounds the working set of its temporaries to a
    few MB, which stays in cache and is reused by the allocator instead of being returned to
    the system and faulted in again, for a little Python overhead per chunk.
    """
    return [slice(i, min(i + _SHADE_CHUNK, n)) for i in range(0, n, _SHADE_CHUNK)]


def _shade_boxes(scene, rays, idx, mat, pflat, zflat, distance, prims, center, cos_y, sin_y, L_cam):
    """Colour ``(3, N)`` (fogged) and albedo luminance ``(N,)`` of box pixels ``idx``.

    ``prims`` (and ``center``, ``cos_y``, ``sin_y``) are the boxes that ``pflat`` indexes;
    ``mat`` are the pixels' materials, sorted.
    """
    f32 = np.float32
    # Per-box and per-face tables, then the pixels chunk by chunk (each chunk stays sorted).
    tables = (
        _face_tables(cos_y, sin_y, prims.half, L_cam, scene.lighting),
        prims.seed.astype(f32),
        prims.colour.T.astype(f32),
    )
    colour = np.empty((3, idx.size), f32)
    refl = np.empty(idx.size, f32)
    for part in _chunks(idx.size):
        colour[:, part], refl[part] = _shade_box_pixels(
            scene, rays, idx[part], mat[part], pflat, zflat, distance, prims, center, cos_y,
            sin_y, *tables,
        )  # fmt: skip
    return colour, refl


def _shade_box_pixels(
    scene, rays, idx, mat, pflat, zflat, distance, prims, center, cos_y, sin_y, ft, box_seed,
    box_colour,
):  # fmt: skip
    """:func:`_shade_boxes` of one chunk of pixels, given the face tables (:func:`_face_tables`)
    and the boxes' float32 seeds and planar colours ``(3, B)``.

    Per-pixel temporaries are released as soon as they are used: large short-lived arrays cost
    page faults as well as memory traffic.
    """
    lit = scene.lighting
    f32 = np.float32
    k = pflat[idx]
    t = zflat[idx]
    dx, dy, dz, n = _ray_at(rays, idx)
    face, a, b = _box_faces(k, t, dx, dy, dz, center, prims.half, cos_y, sin_y)
    # Per-face constants (normal, extents, irradiance), gathered by box and face.
    key = k * 6 + face
    # Footprint of one pixel on the face: distance / focal over sqrt(cos incidence).
    cosi = ft["nxc"].take(key) * dx
    cosi += ft["nly"].take(key) * dy
    cosi += ft["nzc"].take(key) * dz
    np.abs(cosi, out=cosi)
    cosi /= n
    np.maximum(cosi, 0.05, out=cosi)
    fp = t * n
    fp /= f32(rays.focal)
    fp /= np.sqrt(cosi, out=cosi)
    np.maximum(fp, 1e-3, out=fp)
    del t, dx, dy, dz, n, cosi
    seed = box_seed.take(k)
    albedo = np.take(box_colour, k, axis=1)  # planar (3, N)
    # Noise on structures only (materials >= MAT_BUILDING, the tail of the sorted pixels);
    # road users are smooth paint and cloth.
    noise = np.zeros(k.size, f32)
    i0 = int(np.searchsorted(mat, np.uint8(sc.MAT_BUILDING)))
    if i0 < k.size:
        st_ = slice(i0, None)
        noise[st_] = _textures(scene.seed)[0].sample(
            a[st_] * f32(20.0) + seed[st_] + face[st_].astype(f32) * f32(37.0),
            b[st_] * f32(20.0) + f32(0.5) * seed[st_],
            fp[st_] * f32(20.0),
        )
        albedo[:, st_] *= 1.0 + 0.04 * noise[st_]  # elsewhere the factor is 1
    # Face coordinates: (a, b) metres from the face centre, (an, bn) in [0, 1].
    ha, hb = ft["ha"].take(key), ft["hb"].take(key)
    an = _unit(a, ha)
    bn = _unit(b, hb)
    emission = _materials(albedo, mat, k, face, an, bn, a, b, ha, hb, noise, fp, seed, box_seed)
    del face, an, bn, a, b, ha, hb, noise, fp, seed
    refl = albedo.mean(0)
    # Shading (in place: the albedo becomes the colour), emission, then fog towards the
    # horizon colour.
    colour = albedo
    for ch in range(3):
        colour[ch] *= ft["irr"][ch].take(key)
    for sel, mask, value in emission:
        view = colour[:, sel]
        view[:, mask] += value
    _fog(colour, distance[idx], lit)
    return colour, refl


def _ray_at(rays: _Rays, idx: np.ndarray):
    """float32 ray components and norms ``(N,)`` of flat pixel indices (``dz``: the scalar 1
    for the pinhole)."""
    dz = rays.px_dz if rays.pinhole else rays.px_dz[idx]
    return rays.px_dx[idx], rays.px_dy[idx], dz, rays.px_n[idx]


def _ragged_slabs(rays, center, half, cos_y, sin_y, win):
    """Pinhole slab intervals of boxes over their windows, separated into columns and rows.

    The ray of column ``u`` and row ``v`` is ``(dx[u], dy[v], 1)``; in a box's frame (a yaw
    about y) its x and z components depend on ``u`` only and its y component on ``v`` only, so the
    entry/exit parameters of the x and z slabs are per column and those of the y slab per row.
    Box ``j``'s columns ``u0..u1`` are entries ``colptr[j] ..`` of the column tables, its rows
    entries ``rowptr[j] ..`` of the row tables.

    Returns:
      ``(colptr, rowptr, tn_xz, tf_xz, tn_y, tf_y)``; the tables are float32.
    """
    f32 = np.float32
    widths = win[:, 3] - win[:, 2]
    heights = win[:, 1] - win[:, 0]
    colptr = np.concatenate([[0], np.cumsum(widths)])
    rowptr = np.concatenate([[0], np.cumsum(heights)])
    B = win.shape[0]
    pc = np.repeat(np.arange(B), widths)
    u = np.arange(colptr[-1]) - colptr[pc] + win[pc, 2]
    DX = rays.dx[0, u]
    c, s = cos_y[pc], sin_y[pc]
    cx, cz = center[pc, 0], center[pc, 2]
    hx, hz = half[pc, 0], half[pc, 2]
    olx = -(c * cx - s * cz)
    olz = -(s * cx + c * cz)
    ix = 1.0 / (c * DX - s)
    iz = 1.0 / (s * DX + c)
    ax, bx = (-hx - olx) * ix, (hx - olx) * ix
    az, bz = (-hz - olz) * iz, (hz - olz) * iz
    tn_xz = np.maximum(np.minimum(ax, bx), np.minimum(az, bz)).astype(f32)
    tf_xz = np.minimum(np.maximum(ax, bx), np.maximum(az, bz)).astype(f32)
    pr = np.repeat(np.arange(B), heights)
    v = np.arange(rowptr[-1]) - rowptr[pr] + win[pr, 0]
    iy = 1.0 / rays.dy[v, 0]
    cy, hy = center[pr, 1], half[pr, 1]
    ay, by = (cy - hy) * iy, (cy + hy) * iy
    return (
        colptr,
        rowptr,
        tn_xz,
        tf_xz,
        np.minimum(ay, by).astype(f32),
        np.maximum(ay, by).astype(f32),
    )


def _batched_pass(sel, win, slabs, owner, obj_win, zbuf, pid, amodal, W):
    """Ray-casts many small boxes at once over (pixel, box) pairs (pinhole only).

    Depth resolution with ``np.minimum.at`` gives the same z-buffer as drawing the boxes one by
    one; amodal pixel counts are per object over the union of its parts (``obj_win``: the
    objects' windows, each of at most ``_BATCH_AREA`` pixels for the objects batched here).
    """
    colptr, rowptr, tn_xz, tf_xz, tn_y, tf_y = slabs
    r, c, box = _window_pairs(win, sel)
    ci = colptr[box] + c
    ri = rowptr[box] + r
    tn = np.maximum(tn_xz[ci], tn_y[ri])
    tf = np.minimum(tf_xz[ci], tf_y[ri])
    hit = (tn <= tf) & (tn > _NEAR)
    box, tn = box[hit], tn[hit]
    v, u = win[box, 0] + r[hit], win[box, 2] + c[hit]
    px = v * W + u
    zflat, pflat = zbuf.reshape(-1), pid.reshape(-1)
    np.minimum.at(zflat, px, tn)
    won = tn == zflat[px]
    pflat[px[won]] = box[won]
    o = owner[box]
    mine = o >= 0
    if mine.any():
        # Distinct pixels per object: mark them in the concatenated windows of the objects
        # present, then count the marks of each window.
        o, v, u = o[mine], v[mine], u[mine]
        ov0, ov1, ou0, ou1 = obj_win.T
        width = np.maximum(ou1 - ou0, 0)
        present = np.zeros(amodal.size, bool)
        present[o] = True
        area = np.maximum(ov1 - ov0, 0) * width * present
        start = np.concatenate([[0], np.cumsum(area)])
        mark = np.zeros(int(start[-1]), bool)
        mark[start[o] + (v - ov0[o]) * width[o] + (u - ou0[o])] = True
        marked = np.concatenate([[0], np.cumsum(mark)])
        amodal += marked[start[1:]] - marked[start[:-1]]


def _slab_2d(rays, center, half, c, s, v0, v1, u0, u1):
    """Slab intervals ``(tn, tf)`` of one box over a pixel window, for any ray field."""
    cx, cy, cz = center
    hx, hy, hz = half
    olx, oly, olz = -(c * cx - s * cz), -cy, -(s * cx + c * cz)
    DX = _sub(rays.dx, v0, v1, u0, u1)
    DY = _sub(rays.dy, v0, v1, u0, u1)
    DZ = _sub(rays.dz, v0, v1, u0, u1)
    ix, iy, iz = 1.0 / (c * DX - s * DZ), 1.0 / DY, 1.0 / (s * DX + c * DZ)
    ax, bx = (-hx - olx) * ix, (hx - olx) * ix
    ay, by = (-hy - oly) * iy, (hy - oly) * iy
    az, bz = (-hz - olz) * iz, (hz - olz) * iz
    tn = np.maximum(np.maximum(np.minimum(ax, bx), np.minimum(az, bz)), np.minimum(ay, by))
    tf = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(az, bz)), np.maximum(ay, by))
    return tn.astype(np.float32), tf.astype(np.float32)


def _fisheye_windows(rig, center, radius):
    """Conservative pixel windows of boxes for a general ray field (fisheye).

    Pixels are grouped in 16 x 16 tiles with a bounding cone of their unit rays; a box (its
    bounding sphere) can only be hit from tiles whose cone meets the sphere's cone. The window
    is the rectangle of those tiles.
    """
    H, W = rig.height, rig.width
    axes, cos_r, tv, tu, ts = _tile_cones(rig)
    d = np.linalg.norm(center, axis=1)
    inside = d <= radius + _NEAR
    cdir = center / np.maximum(d, 1e-9)[:, None]
    ang_s = np.arcsin(np.clip(radius / np.maximum(d, 1e-9), 0.0, 1.0))
    # Angle between a tile's axis and the box direction vs the sum of the two half-angles.
    ang = np.arccos(np.clip(cdir @ axes.T, -1.0, 1.0))  # (P, T)
    ang_t = np.arccos(np.clip(cos_r, -1.0, 1.0))[None, :]
    meet = (ang <= ang_t + ang_s[:, None] + 1e-6) | inside[:, None]
    big = 1 << 30
    win = np.zeros((center.shape[0], 4), np.int64)
    win[:, 0] = np.where(meet, tv[None, :], big).min(1)
    win[:, 1] = np.minimum(np.where(meet, tv[None, :] + ts, -1).max(1), H)
    win[:, 2] = np.where(meet, tu[None, :], big).min(1)
    win[:, 3] = np.minimum(np.where(meet, tu[None, :] + ts, -1).max(1), W)
    ok = meet.any(1)
    win[~ok] = 0
    return win, ok


@functools.lru_cache(maxsize=4)
def _tile_cones(rig: CameraRig, ts: int = 16):
    """Per 16 x 16 tile with valid rays: unit axis, cosine of its half-angle, top-left pixel."""
    rays = _rays(rig)
    H, W = rig.height, rig.width
    d = np.stack(np.broadcast_arrays(rays.dx, rays.dy, rays.dz), -1).reshape(H, W, 3)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    valid = np.broadcast_to(rays.valid, (H, W))
    axes, cos_r, tv, tu = [], [], [], []
    for v0 in range(0, H, ts):
        for u0 in range(0, W, ts):
            ok = valid[v0 : v0 + ts, u0 : u0 + ts].reshape(-1)
            if not ok.any():
                continue
            blk = d[v0 : v0 + ts, u0 : u0 + ts].reshape(-1, 3)[ok]
            a = blk.mean(0)
            a /= np.linalg.norm(a)
            axes.append(a)
            cos_r.append(float(np.clip((blk @ a).min(), -1.0, 1.0)))
            tv.append(v0)
            tu.append(u0)
    return np.array(axes), np.array(cos_r), np.array(tv), np.array(tu), ts


# =====================================================================================
# Texturing helpers
# =====================================================================================
def _uclip(x, lo, hi):
    """``np.clip`` without its Python-level dispatch (these helpers are hot)."""
    return np.minimum(np.maximum(x, lo), hi)


def _clip_(x, lo, hi):
    """In-place :func:`_uclip` of a fresh temporary; returns it."""
    np.maximum(x, lo, out=x)
    return np.minimum(x, hi, out=x)


# The texture helpers below work in place on their own temporaries: on arrays of tens of
# thousands of pixels, fresh allocations cost page faults as well as memory traffic.
def _band(x, lo, hi, fp):
    """Box-filtered indicator of ``lo <= x < hi`` with filter width ``fp``."""
    h = 0.5 * fp
    top = x + h
    np.minimum(top, hi, out=top)
    np.subtract(x, h, out=h)
    np.maximum(h, lo, out=h)
    top -= h
    top /= fp
    return _clip_(top, 0.0, 1.0)


def _step(x, edge, fp):
    """Box-filtered indicator of ``x >= edge``."""
    out = x - edge
    out /= fp
    out += 0.5
    return _clip_(out, 0.0, 1.0)


def _pulse(x, period, lo, hi, fp):
    """Box-filtered indicator of ``lo <= (x mod period) < hi`` (filter width ``fp``).

    Exact box filtering through the integral of the periodic indicator: far away (``fp`` over
    the period) it tends to the duty cycle ``(hi - lo) / period`` instead of aliasing.
    """
    f32 = np.float32
    width, inv = f32(hi - lo), f32(1.0 / period)

    def integral(y):
        """``floor(y / period) width + clip(y mod period - lo, 0, width)``; overwrites y."""
        n = y * inv
        np.floor(n, out=n)
        r = n * f32(period)
        np.subtract(y, r, out=y)
        y -= f32(lo)
        _clip_(y, f32(0.0), width)
        n *= width
        n += y
        return n

    h = f32(0.5) * fp
    out = integral(x + h)
    out -= integral(np.subtract(x, h, out=h))
    out /= fp
    return np.minimum(out, f32(1.0), out=out)


def _lerp(a, b, w):
    """``a + (b - a) w``: planar colours ``(3, N)`` or ``(3,)``, weights ``(N,)``; ``(3, N)``."""
    a = a if a.ndim == 2 else a[:, None]
    b = b if b.ndim == 2 else b[:, None]
    return a + (b - a) * w


def _coarse_sky(rig, ct, st, lit, tex):
    """The sky of the top rows of the image, planar ``(3, rows * W)``: shaded on a coarse grid,
    upsampled bilinearly.

    The sky is smooth, so ``_SKY_FACTOR`` times coarser loses nothing. The coarse grid holds the
    rows down to one past the horizon and one row of horizon colour under them; the upsampled
    rows returned are those that interpolate within it (``cv2.resize`` gives them the values
    of a full-height resize), which include every row where sky can be seen (the pinhole's
    rows below the horizon all see the ground).
    """
    H, W = rig.height, rig.width
    f = _SKY_FACTOR
    coarse = _sky_rays(rig)
    Hc, Wc = coarse.valid.shape
    rows = coarse.dy.shape[0]
    small = _sky_colour(coarse, np.arange(rows * Wc), ct, st, lit, tex).reshape(3, rows, Wc)
    Hs = min(rows + 1, Hc)
    top = H if Hs == Hc else min(H, f * Hs - 2)  # rows not touching the crop's lower border
    out = np.empty((3, top * W), np.float32)
    plane = np.empty((Hs, Wc), np.float32)
    for c in range(3):
        plane[:rows] = small[c]
        plane[rows:] = np.float32(lit.sky_horizon[c])
        full = cv2.resize(plane, (Wc * f, Hs * f), interpolation=cv2.INTER_LINEAR)
        out[c] = full[:top, :W].reshape(-1)
    return out


def _sky_colour(rays, idx, ct, st, lit, tex):
    """Planar sky colour ``(3, N)`` of the rays ``idx``."""
    dx, dy, dz, n = _ray_at(rays, idx)
    elev = _uclip(-dy / n, 0.0, 1.0)
    col = _lerp(
        lit.sky_horizon.astype(np.float32), lit.sky_zenith.astype(np.float32), np.sqrt(elev)
    )
    # Clouds on a plane 1 km up, in world directions (fixed as the camera translates).
    wx = ct * dx + st * dz
    wz = -st * dx + ct * dz
    k = 1000.0 / np.maximum(-dy, 0.02 * n)
    fp = k * n / 40.0 / rays.focal / np.sqrt(np.maximum(elev, 0.02))
    cloud = tex.sample(wx * k / 40.0, wz * k / 40.0, fp)
    cloud = _uclip(cloud * 0.5 + 0.1, 0.0, 1.0) * _uclip(elev * 4.0, 0.0, 1.0)
    return _lerp(col, np.full(3, 0.95, np.float32), 0.6 * cloud).astype(np.float32)


def _where_positive(w):
    """Pixels where the weight ``w`` is positive: ``slice(None)`` when that is all of them
    (a view instead of a gather), else their indices."""
    pos = w > 0
    return slice(None) if pos.all() else np.flatnonzero(pos)


def _ground_albedo(scene, rays, idx, zflat, ct, st, pos):
    """Planar albedo ``(3, N)`` float32 of ground pixels ``idx``: road, markings, kerbs, sidewalk,
    verge.

    The cross-section is split in three zones by ``|d|`` (carriageway, kerb + sidewalk, verge);
    each pixel evaluates the patterns of the zones its footprint touches, and zone boundaries are
    box-filtered, so the result equals evaluating every layer everywhere.
    """
    road = scene.road
    f32 = np.float32
    tex_fine, tex_coarse = _textures(scene.seed)
    dx, dy, dz, n = _ray_at(rays, idx)
    t = zflat[idx]
    # World position of the hit in float32 (the road lookup and the textures use float32).
    xc, zc = t * dx, t * dz
    X = f32(ct) * xc
    X += f32(st) * zc
    X += f32(pos[0])
    Z = f32(-st) * xc
    Z += f32(ct) * zc
    Z += f32(pos[2])
    del xc, zc
    # Footprint of one pixel on the ground (geometric mean of the two axes), metres.
    fp = t * n
    fp /= f32(rays.focal)
    q = dy / n
    np.maximum(q, f32(0.02), out=q)
    fp /= np.sqrt(q, out=q)
    np.maximum(fp, f32(1e-3), out=fp)
    del dx, dy, dz, n, t, q
    s, d = road.sd(X, Z)
    # Road coordinates in float32 like the rest (the lookup interpolates in float64).
    s = s.astype(f32, copy=False)
    ad = np.abs(d).astype(f32, copy=False)
    left = d < 0
    del d
    fine = tex_fine.sample(X * f32(25.0), Z * f32(25.0), fp * f32(25.0))
    # Large patches (5-20 m): a second, coarser noise tile.
    coarse = tex_coarse.sample(X * f32(1.25) + f32(31.0), Z * f32(1.25) + f32(17.0), fp * f32(1.25))
    del X, Z

    def side(f, sel=slice(None)):
        a, b = f32(f(0)), f32(f(1))
        return a if a == b else np.where(left[sel], b, a)

    kerb0 = side(road.kerb_start)
    verge0 = side(road.verge_start)
    half = f32(road.half_width)
    col = np.zeros((3, s.size), f32)

    def add(zone, weight, brightness, tint):
        """Adds ``weight * brightness * tint`` to the zone's planar colour ``(3, n)``."""
        g = (weight * brightness).astype(f32)
        for c in range(3):
            zone[c] += g * f32(tint[c])

    def commit(sel, zone, first=False):
        """Adds a zone's colour to its pixels (the first zone: assigns, as col is 0 there)."""
        if isinstance(sel, slice):
            if first:
                col[:, sel] = zone
            else:
                col[:, sel] += zone
        else:
            for c in range(3):
                if first:
                    col[c, sel] = zone[c]
                else:
                    col[c, sel] += zone[c]

    # --- carriageway: asphalt, bike lanes, markings (weight: 1 - kerb coverage).
    w_road = f32(1.0) - _step(ad, kerb0, fp)
    sel = _where_positive(w_road)
    a_, s_, f_, fn, co = ad[sel], s[sel], fp[sel], fine[sel], coarse[sel]
    if a_.size:
        w = w_road[sel]
        layers = [(None, f32(scene.asphalt_tone) * (1.0 + 0.12 * fn + 0.10 * co), (1.0, 1.0, 1.03))]
        bike_w = side(lambda i: road.sides[i].bike, sel)
        if road.sides[0].bike > 0 or road.sides[1].bike > 0:
            layers.append(
                (
                    _band(a_, half, half + bike_w, f_) * (bike_w > 0),
                    1.0 + 0.08 * fn,
                    (0.45, 0.22, 0.2),
                )
            )
        # Dashed lines (the centre line of a one-lane road, else the lane lines), 3 m in 9 m:
        # max_k(band_k * dash) = max_k(band_k) * dash (dash >= 0, rounding is monotonic), so the
        # dash pattern is only evaluated where some dashed band is non-zero.
        dashed = _band(a_, 0.0, 0.07, f_) if road.lanes == 1 else np.zeros_like(a_)
        for k in range(1, road.lanes):
            lane = f32(k * road.lane_width)
            np.maximum(dashed, _band(a_, lane - 0.07, lane + 0.07, f_), out=dashed)
        on = np.flatnonzero(dashed > 0)
        dashed[on] *= _pulse(s_[on], 9.0, 0.0, 3.0, f_[on])
        mark = dashed if road.lanes == 1 else np.maximum(_band(a_, 0.05, 0.17, f_), dashed)
        mark = np.maximum(mark, _band(a_, half - 0.22, half - 0.07, f_))
        if road.sides[0].bike > 0 or road.sides[1].bike > 0:
            mark = np.maximum(
                mark, _band(a_, half + bike_w - 0.12, half + bike_w, f_) * (bike_w > 0)
            )
        layers.append((f32(0.9) * mark, 1.0 + 0.05 * fn, (0.85, 0.85, 0.82)))
        zone = np.zeros((3, a_.size), f32)
        remaining = w
        for alpha, brightness, tint in reversed(layers):
            if alpha is None:
                add(zone, remaining, brightness, tint)
            else:
                add(zone, remaining * alpha, brightness, tint)
                remaining = remaining * (f32(1.0) - alpha)
        commit(sel, zone, first=True)
    # --- kerb and sidewalk (weight: kerb coverage - verge coverage).
    w_verge = _step(ad, verge0, fp)
    w_side = _step(ad, kerb0, fp) - w_verge
    sel = _where_positive(w_side)
    a_, s_, f_, fn, co = ad[sel], s[sel], fp[sel], fine[sel], coarse[sel]
    if a_.size:
        walk0 = side(road.sidewalk_start, sel)
        a_walk = _step(a_, walk0, f_)
        kerb = 0.55 * (1.0 - 0.25 * _pulse(s_, 1.0, 0.0, 0.04, f_)) * (1.0 + 0.06 * fn)
        grout = np.maximum(_pulse(s_, 0.5, 0.0, 0.03, f_), _pulse(a_ - walk0, 0.5, 0.0, 0.03, f_))
        pave = 0.52 * (1.0 + 0.08 * fn + 0.06 * co) * (1.0 - 0.3 * grout)
        w = w_side[sel]
        zone = np.zeros((3, a_.size), f32)
        add(zone, w * (f32(1.0) - a_walk), kerb, (1.0, 1.0, 0.97))
        add(zone, w * a_walk, pave, (1.0, 0.96, 0.9))
        commit(sel, zone)
    # --- verge: grass with dirt patches.
    sel = _where_positive(w_verge)
    co = coarse[sel]
    if co.size:
        dirt = _uclip(co * f32(0.6) + f32(0.4), f32(0.0), f32(1.0))
        bright = w_verge[sel] * (1.0 + 0.25 * fine[sel])
        zone = np.zeros((3, co.size), f32)
        add(zone, bright, f32(1.0) - dirt, (0.20, 0.30, 0.11))
        add(zone, bright, dirt, (0.36, 0.31, 0.24))
        commit(sel, zone)
    np.maximum(col, f32(0.0), out=col)
    np.minimum(col, f32(1.0), out=col)
    return col


def _ground_shadows(shadow, ground, half, center, yaw, rays, rig, L, mh):
    """Accumulates sun-shadow coverage (0..1) of the ground from boxes (camera frame).

    A ground point is shadowed by a box when its ray towards the sun crosses the box (see
    :func:`_shadow_coverage`). The pixels tested for a box are the window of its shadow: the
    rectangle of its 8 corners moved along the sun direction onto ``y = mh`` (for the many
    small windows, only their ground pixels: ``ground`` is the flat mask of those). Values are
    only meaningful on ground pixels.
    """
    corners = _corners(center, half, yaw)  # (S, 8, 3)
    lam = (mh - corners[..., 1]) / (-L[1])
    sx = corners[..., 0] - lam * L[0]
    sz = corners[..., 2] - lam * L[2]
    H, W = shadow.shape
    if rays.pinhole:
        near = 0.2
        i, j = np.triu_indices(8, 1)
        za, zb = sz[:, i], sz[:, j]
        cross = (za >= near) != (zb >= near)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
        xc = sx[:, i] + tt * (sx[:, j] - sx[:, i])
        px = np.concatenate([sx, xc], 1)
        pz = np.concatenate([sz, np.full_like(xc, near)], 1)
        ok = np.concatenate([sz >= near, cross], 1)
        zsafe = np.where(ok, pz, 1.0)
        u = rig.fx * px / zsafe + rig.cx
        v = rig.fy * mh / zsafe + rig.cy
        big = 1e30
        rect = np.stack(
            [
                np.where(ok, u, big).min(1),
                np.where(ok, v, big).min(1),
                np.where(ok, u, -big).max(1),
                np.where(ok, v, -big).max(1),
            ],
            -1,
        )
        win, wok = _windows(_uclip(rect, -1e6, 1e6), ok.any(1), H, W)
    else:
        win = np.tile(np.array([0, H, 0, W]), (sx.shape[0], 1))
        wok = np.ones(sx.shape[0], bool)
    # In the box frame the shadow ray of ground point g is o + lam * (R^T L) with
    # o = R^T (g - c); its chord through the box (clipped at lam >= 0) gives a soft coverage.
    c, s = np.cos(yaw), np.sin(yaw)
    dlx = c * L[0] - s * L[2]
    dlz = s * L[0] + c * L[2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # |1 / dl| beyond 1e30 acts as infinity here; capped so that float32 keeps it finite.
        ix = np.clip(1.0 / dlx, -1e30, 1e30)
        iz = np.clip(1.0 / dlz, -1e30, 1e30)
        iy = 1.0 / L[1]
        oly = mh - center[:, 1]
        y1, y2 = (-half[:, 1] - oly) * iy, (half[:, 1] - oly) * iy
        tny, tfy = np.minimum(y1, y2), np.maximum(y1, y2)
        # Per-box parameters of _shadow_coverage, float32 (as the ground points are).
        params = np.stack(
            [center[:, 0], center[:, 2], half[:, 0], half[:, 2], c, s, ix, iz, tny, tfy]
        ).astype(np.float32)
        area = (win[:, 1] - win[:, 0]) * (win[:, 3] - win[:, 2])
        small = wok & (area <= _BATCH_AREA)
        dx2 = rays.px_dx.reshape(H, W)
        for k in np.flatnonzero(wok & ~small):
            v0, v1, u0, u1 = (int(x) for x in win[k])
            if rays.pinhole:
                T = rays.t_ground[v0:v1, :]
                X, Z = T * rays.dx1[u0:u1], T
            else:
                T = rays.t_ground[v0:v1, u0:u1]
                X = T * dx2[v0:v1, u0:u1]
                Z = T * rays.px_dz.reshape(H, W)[v0:v1, u0:u1]
            cov = _shadow_coverage(X, Z, *params[:, k])
            sw = shadow[v0:v1, u0:u1]
            np.maximum(sw, cov, out=sw)
        sel = np.flatnonzero(small)
        if sel.size:
            r, cidx, box = _window_pairs(win, sel)
            v, u = win[box, 0] + r, win[box, 2] + cidx
            px = v * W + u
            on = ground[px]
            v, u, px, box = v[on], u[on], px[on], box[on]
            if rays.pinhole:
                T = rays.t_ground[v, 0]
                X, Z = T * rays.dx1[u], T
            else:
                T = rays.t_ground[v, u]
                X, Z = T * rays.px_dx[px], T * rays.px_dz[px]
            cov = _shadow_coverage(X, Z, *np.take(params, box, axis=1))
            np.maximum.at(shadow.reshape(-1), px, cov)


def _shadow_coverage(X, Z, cx, cz, hx, hz, c, s, ix, iz, tny, tfy):
    """Soft shadow coverage in [0, 1] of ground points (camera-frame ``X, Z``) by one box.

    The coverage is the chord of the point's shadow ray through the box (metres along the ray,
    clipped to the part towards the sun) divided by a 0.12 m penumbra, at most 1. Broadcasts:
    box parameters may be scalars (one box) or arrays matching ``X`` (point-box pairs); all
    float32.
    """
    rx, rz = X - cx, Z - cz
    olx = c * rx - s * rz
    olz = s * rx + c * rz
    x1, x2 = (-hx - olx) * ix, (hx - olx) * ix
    z1, z2 = (-hz - olz) * iz, (hz - olz) * iz
    tn = np.maximum(np.maximum(np.minimum(x1, x2), np.minimum(z1, z2)), np.maximum(tny, 0.0))
    tf = np.minimum(np.minimum(np.maximum(x1, x2), np.maximum(z1, z2)), tfy)
    tf -= tn
    tf *= np.float32(1.0 / 0.12)
    return _clip_(tf, 0.0, 1.0)


def _window_pairs(win, sel):
    """(row, column, box) of every pixel of the windows ``win[sel]`` (relative coordinates),
    window by window in row-major order; built from runs (``np.repeat``), without divisions."""
    heights = win[sel, 1] - win[sel, 0]
    widths = win[sel, 3] - win[sel, 2]
    row_box = np.repeat(np.arange(sel.size), heights)  # window of each row of pixels
    row_start = np.cumsum(heights) - heights
    row_width = widths[row_box]
    first = np.cumsum(row_width) - row_width  # first pixel of each row
    r = np.repeat(np.arange(row_box.size) - row_start[row_box], row_width)
    c = np.arange(int(row_width.sum())) - np.repeat(first, row_width)
    return r, c, np.repeat(sel, heights * widths)


def _face_tables(cos_y, sin_y, half, L_cam, lit):
    """Per-face constants of boxes, float32 ``(B * 6,)`` each, entry ``6 j + face``.

    Face ``2 axis + (coordinate < 0)`` of box ``j`` has the camera-frame normal
    ``R_y(yaw) e_axis sign``, the face half extents ``ha`` (along ``a``) and ``hb`` (along
    ``b``) and, since the lighting is directional, one irradiance per channel (sun and sky
    dome).
    """
    f32 = np.float32
    c = cos_y.astype(f32)[:, None]
    s = sin_y.astype(f32)[:, None]
    h = half.astype(f32)
    axis = np.arange(6) // 2
    sign = np.where(np.arange(6) % 2 == 0, f32(1.0), f32(-1.0))
    nlx = np.where(axis == 0, sign, f32(0.0))[None, :]
    nly = np.where(axis == 1, sign, f32(0.0))[None, :]
    nlz = np.where(axis == 2, sign, f32(0.0))[None, :]
    nxc = c * nlx + s * nlz
    nzc = -s * nlx + c * nlz
    nly = np.broadcast_to(nly, nxc.shape)
    ha = np.where(axis == 0, h[:, 2:3], h[:, 0:1])
    hb = np.where(axis == 1, h[:, 2:3], h[:, 1:2])
    ndl = np.maximum(nxc * f32(L_cam[0]) + nly * f32(L_cam[1]) + nzc * f32(L_cam[2]), 0.0)
    sky_w = f32(0.75) - f32(0.25) * nly
    irr = [f32(lit.ambient[ch]) * sky_w + f32(lit.sun_color[ch]) * ndl for ch in range(3)]
    flat = lambda a: np.ascontiguousarray(a, f32).reshape(-1)  # noqa: E731
    return {
        "nxc": flat(nxc), "nly": flat(nly), "nzc": flat(nzc), "ha": flat(ha), "hb": flat(hb),
        "irr": [flat(x) for x in irr],
    }  # fmt: skip


def _box_faces(k, t, dx, dy, dz, center, half, cos_y, sin_y):
    """Face hit and face coordinates of box pixels.

    The hit ``t d`` in box ``k``'s frame is ``(lx, ry, lz)``; the face is on the axis of
    largest ``|coordinate| / half extent`` (x, then y, then z on ties), numbered
    ``2 axis + (coordinate < 0)``.

    Returns:
      ``(face (N,) int8, a, b)``: ``a`` and ``b`` (float32 metres from the face centre) are
      ``(lz, ry)`` on x faces, ``(lx, lz)`` on y faces and ``(lx, ry)`` on z faces.
    """
    f32 = np.float32

    def per_box(values):
        return values.astype(f32).take(k)

    c, s = per_box(cos_y), per_box(sin_y)
    rx = t * dx
    rx -= per_box(center[:, 0])
    rz = t * dz
    rz -= per_box(center[:, 2])
    lx = c * rx
    lx -= s * rz
    lz = s * rx
    lz += c * rz
    del c, s, rx, rz
    ry = t * dy
    ry -= per_box(center[:, 1])
    ax_ = np.abs(lx)
    ax_ /= per_box(half[:, 0])
    ay_ = np.abs(ry)
    ay_ /= per_box(half[:, 1])
    az_ = np.abs(lz)
    az_ /= per_box(half[:, 2])
    on_x = (ax_ >= ay_) & (ax_ >= az_)
    y_not_z = ay_ >= az_
    del ax_, ay_, az_
    i8 = np.int8
    face = np.where(
        on_x,
        ~(lx >= 0),
        np.where(y_not_z, (~(ry >= 0)).view(i8) + i8(2), (~(lz >= 0)).view(i8) + i8(4)),
    ).astype(i8)
    a = np.where(on_x, lz, lx)
    y_not_z &= ~on_x  # on a y face
    b = np.where(y_not_z, lz, ry)
    return face, a, b


def _unit(a, h):
    """``clip((a + h) / (2 h), 0, 1)``: a face coordinate mapped to [0, 1]."""
    out = a + h
    out /= 2 * h
    np.maximum(out, 0.0, out=out)
    return np.minimum(out, 1.0, out=out)


def _fog(colour, distance, lit):
    """In place: ``(colour - horizon) * exp(-distance / fog_distance) + horizon``, planar."""
    f32 = np.float32
    fog = np.exp(-distance * f32(1.0 / lit.fog_distance))
    for c in range(3):
        h = f32(lit.sky_horizon[c])
        o = colour[c]
        o -= h
        o *= fog
        o += h


def _rect(an, bn, a0, a1, b0, b1):
    return (an >= a0) & (an < a1) & (bn >= b0) & (bn < b1)


_GLASS = np.array([0.10, 0.12, 0.16], np.float32)


def _materials(albedo, mat, k, face, an, bn, a, b, ha, hb, noise, fp, seed, box_seed):
    """Per-material appearance: front/back cues (lights, windscreens, faces) and facades.

    The pixels are sorted by material (``mat`` ascending); each material paints its own
    contiguous slice of the planar albedo ``(3, N)``, in place; the albedo ends clipped to
    [0, 1].

    Returns:
      ``emission``: a list of ``(slice, mask, value)``, light added to the shaded colour of the
      masked pixels of the slice (``value`` ``(3, 1)`` or ``(3, M)``).
    """
    emission = []
    bounds = np.searchsorted(mat, np.arange(sc.NUM_MATERIALS + 1, dtype=mat.dtype))
    for m in range(sc.NUM_MATERIALS):
        i0, i1 = int(bounds[m]), int(bounds[m + 1])
        if i1 == i0 or m not in _MATERIAL_FNS:
            continue
        sel = slice(i0, i1)
        g = _Group(
            sel,
            k[sel],
            face[sel],
            an[sel],
            bn[sel],
            a[sel],
            b[sel],
            ha[sel],
            hb[sel],
            fp[sel],
            seed[sel],
            noise[sel],
            box_seed,
        )
        emit = _MATERIAL_FNS[m](g, albedo)
        if emit is not None and emit[0].any():
            emission.append((sel, *emit))
    np.maximum(albedo, 0.0, out=albedo)
    np.minimum(albedo, 1.0, out=albedo)
    return emission


@dataclasses.dataclass
class _Group:
    """Face data of the pixels of one material (``sel`` slices the full arrays; ``k`` are the
    pixels' boxes, ``box_seed`` the seeds of all boxes)."""

    sel: slice
    k: np.ndarray
    face: np.ndarray
    an: np.ndarray
    bn: np.ndarray
    a: np.ndarray
    b: np.ndarray
    ha: np.ndarray
    hb: np.ndarray
    fp: np.ndarray
    seed: np.ndarray
    noise: np.ndarray
    box_seed: np.ndarray

    @property
    def front(self):
        return self.face == 0

    @property
    def back(self):
        return self.face == 1

    @property
    def top(self):
        return self.face == 3

    @property
    def side(self):
        return self.face >= 4

    def rect(self, a0, a1, b0, b1):
        return _rect(self.an, self.bn, a0, a1, b0, b1)


def _put(albedo, g, mask, colour):
    """Sets the albedo of the masked pixels of group ``g``: one colour ``(3,)`` or per-pixel
    colours ``(3, n)`` of the whole group."""
    if mask.any():
        view = albedo[:, g.sel]
        if np.ndim(colour) == 1:
            view[:, mask] = np.asarray(colour)[:, None]
        else:
            view[:, mask] = colour[:, mask]


def _scale(albedo, g, mask, factor):
    if mask.any():
        view = albedo[:, g.sel]
        view[:, mask] *= factor


def _m_paint(g, albedo):
    front, back = g.front, g.back
    _scale(albedo, g, back, 0.7)
    _scale(albedo, g, g.side & (g.bn > 0.85), 0.45)
    _put(albedo, g, front & g.rect(0.33, 0.67, 0.15, 0.5), np.array([0.06, 0.06, 0.07]))
    _put(albedo, g, (front | back) & (g.bn > 0.82), np.array([0.12, 0.12, 0.13]))
    _put(albedo, g, (front | back) & g.rect(0.4, 0.6, 0.55, 0.8), np.array([0.85, 0.85, 0.8]))
    head = front & (g.rect(0.05, 0.27, 0.1, 0.4) | g.rect(0.73, 0.95, 0.1, 0.4))
    tail = back & (g.rect(0.03, 0.22, 0.08, 0.42) | g.rect(0.78, 0.97, 0.08, 0.42))
    _put(albedo, g, head, np.array([0.95, 0.95, 0.88]))
    _put(albedo, g, tail, np.array([0.7, 0.05, 0.04]))
    _put(albedo, g, g.face == 2, np.array([0.05, 0.05, 0.05]))
    lit_ = head | tail
    emit = np.where(
        head[lit_][None, :],
        np.array([[0.12], [0.12], [0.1]], np.float32),
        np.array([[0.1], [0.0], [0.0]], np.float32),
    )
    return lit_, emit


def _glass(g):
    return _GLASS[:, None] * (1.0 + 1.2 * (1.0 - g.bn))[None, :]


def _m_cabin(g, albedo):
    glass = _glass(g)
    _put(albedo, g, g.front & g.rect(0.06, 0.94, 0.08, 0.97), glass)
    _put(albedo, g, g.back & g.rect(0.12, 0.88, 0.15, 0.85), 0.6 * glass)
    _put(
        albedo, g, g.side & (g.rect(0.05, 0.47, 0.12, 0.92) | g.rect(0.53, 0.93, 0.12, 0.92)), glass
    )


def _m_van_upper(g, albedo):
    glass = _glass(g)
    _put(albedo, g, g.front & g.rect(0.05, 0.95, 0.05, 0.8), glass)
    _put(albedo, g, g.side & g.rect(0.78, 0.97, 0.1, 0.55), glass)
    rear_win = g.back & (g.rect(0.08, 0.47, 0.08, 0.4) | g.rect(0.53, 0.92, 0.08, 0.4))
    _put(albedo, g, rear_win, 0.6 * glass)
    _scale(albedo, g, g.back & (np.abs(g.an - 0.5) < 0.012), 0.3)
    _scale(albedo, g, g.back & ~g.rect(0.0, 1.0, 0.0, 0.4), 0.75)


def _m_tyre(g, albedo):
    _put(
        albedo,
        g,
        g.side & ((g.an - 0.5) ** 2 + (g.bn - 0.5) ** 2 < 0.09),
        np.array([0.45, 0.45, 0.47]),
    )


def _m_bike_wheel(g, albedo):
    rr = (g.an - 0.5) ** 2 + (g.bn - 0.5) ** 2
    _put(albedo, g, g.side & (rr > 0.13) & (rr < 0.2), np.array([0.45, 0.45, 0.47]))


def _m_bike(g, albedo):
    _put(albedo, g, g.front, np.array([0.95, 0.95, 0.9]))
    _put(albedo, g, g.back, np.array([0.8, 0.05, 0.05]))
    lamp = g.front
    return lamp, np.array([[0.15], [0.15], [0.12]], np.float32)


def _m_torso(g, albedo):
    _scale(albedo, g, g.front, 1.25)
    pack = g.back & g.rect(0.15, 0.85, 0.08, 0.75) & (np.mod(g.seed, 2.0) < 1.0)
    _put(albedo, g, pack, np.array([0.08, 0.08, 0.1]))
    _put(albedo, g, g.side & (g.bn > 0.55), np.array([0.8, 0.62, 0.5]))  # hands / forearms


def _m_legs(g, albedo):
    _put(albedo, g, g.bn > 0.9, np.array([0.05, 0.05, 0.05]))


def _m_head(g, albedo):
    skin = np.array([0.85, 0.64, 0.52])
    _put(albedo, g, g.front & (g.bn > 0.28), skin)
    eyes = g.front & (g.rect(0.2, 0.4, 0.4, 0.5) | g.rect(0.6, 0.8, 0.4, 0.5))
    _put(albedo, g, eyes, np.array([0.1, 0.08, 0.08]))
    _put(albedo, g, g.side & (g.bn > 0.35) & (g.an > 0.55), skin)


def _m_building(g, albedo):
    # Windows on the facades (metres on the face; 3 m floors, 2.6 m bays), box-filtered:
    # coverage pulse(am) * pulse(bm) on walls above 2.5 m. Only pixels with some window change
    # (elsewhere the blend albedo * 1 + wcol * 0 is the albedo), so each factor is evaluated
    # only where the previous ones are non-zero.
    am = g.a + g.ha
    bm = g.hb - g.b  # height above the face's bottom edge
    nz = np.flatnonzero((bm > 2.5) & ~g.top)
    win = _pulse(am[nz], 2.6, 0.7, 1.9, g.fp[nz])
    keep = win > 0
    nz, win = nz[keep], win[keep]
    win *= _pulse(bm[nz], 3.0, 1.0, 2.3, g.fp[nz])
    keep = win > 0
    nz, win = nz[keep], win[keep]
    if nz.size:
        shade = (1.2 + 0.6 * np.cos(g.box_seed * 1.7)).take(g.k[nz])  # per box
        wcol = _GLASS[:, None] * shade[None, :]
        view = albedo[:, g.sel]
        view[:, nz] = view[:, nz] * (1.0 - win)[None, :] + wcol * win[None, :]
    _put(albedo, g, g.top, np.array([0.3, 0.3, 0.32]))


def _m_wall(g, albedo):
    albedo[:, g.sel] *= (1.0 + 0.12 * g.noise)[None, :]


def _m_foliage(g, albedo):
    albedo[:, g.sel] *= _uclip(1.0 + 0.45 * g.noise, 0.3, 2.0)[None, :]


def _m_sign(g, albedo):
    _put(albedo, g, ~(g.front | g.back), np.array([0.4, 0.4, 0.42]))


_MATERIAL_FNS = {
    sc.MAT_PAINT: _m_paint,
    sc.MAT_CABIN: _m_cabin,
    sc.MAT_TYRE: _m_tyre,
    sc.MAT_VAN_UPPER: _m_van_upper,
    sc.MAT_LEGS: _m_legs,
    sc.MAT_TORSO: _m_torso,
    sc.MAT_HEAD: _m_head,
    sc.MAT_BIKE: _m_bike,
    sc.MAT_BIKE_WHEEL: _m_bike_wheel,
    sc.MAT_BUILDING: _m_building,
    sc.MAT_WALL: _m_wall,
    sc.MAT_FOLIAGE: _m_foliage,
    sc.MAT_SIGN: _m_sign,
}
