"""The procedural driving world: road users, roadside structures, lighting and ego motion.

Every entity is placed in road coordinates ``(s, d)`` (see :mod:`.road`) and converted to the
world frame (KITTI camera axes: x right, y down, z forward, metres; ground plane
``y = mount_height``). The world frame is the left camera at time 0, so object frames are rendered
from the identity pose and the poses of a sequence start at the identity.

Objects (the labelled classes ``Car``, ``Van``, ``Pedestrian``, ``Cyclist``) are compounds of
axis-aligned boxes in their object frame (KITTI's: x' along the length, pointing to the front,
y' down with the ground at ``y' = 0``, z' along the width); their label box
``[x, y, z, h, w, l, ry]`` is the tight bounding box of the parts. Sizes are drawn around KITTI's
class statistics. They move along the road with constant speed (per lane, so they never collide)
or stand still (parked cars, cars in parking lots with any yaw, standing pedestrians). With
``crossing=True`` some of them also move across the road (:class:`LateralMotion`): cars change
lanes (a smooth sideways displacement of one lane width over 3-6 s, the heading following the
motion) and extra pedestrians and cyclists cross the road from kerb to kerb at 1-2.5 m/s, so that
their motion is not parallel to the ego's (their optical flow leaves the epipolar lines).

Structures (buildings, walls, poles with signs, trees, far skyline) are static oriented boxes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxvision3d.data.synthetic.road import Road, generate_road
from jaxvision3d.errors import Jaxvision3dError

__all__ = [
    "CLASSES",
    "CLASS_DIMS",
    "EgoPath",
    "LateralMotion",
    "Lighting",
    "Primitives",
    "Scene",
    "generate_scene",
    "object_parts",
    "rot_y",
    "sample_lighting",
]

CLASSES = ("Car", "Van", "Pedestrian", "Cyclist")

#: Per class ``(mean, std, min, max)`` of ``(h, w, l)`` in metres (KITTI training statistics).
CLASS_DIMS = {
    "Car": ((1.53, 1.63, 3.88), (0.14, 0.10, 0.43), (1.3, 1.4, 3.2), (1.9, 1.95, 5.0)),
    "Van": ((2.2, 1.9, 5.1), (0.30, 0.15, 0.60), (1.8, 1.7, 4.2), (2.7, 2.2, 6.3)),
    "Pedestrian": ((1.76, 0.66, 0.84), (0.11, 0.14, 0.23), (1.45, 0.45, 0.45), (2.0, 0.9, 1.2)),
    "Cyclist": ((1.74, 0.6, 1.76), (0.09, 0.12, 0.18), (1.5, 0.5, 1.45), (1.95, 0.85, 2.0)),
}

# Materials (see render.py for their appearance).
MAT_PAINT, MAT_CABIN, MAT_TYRE, MAT_VAN_UPPER = 0, 1, 2, 3
MAT_LEGS, MAT_TORSO, MAT_HEAD, MAT_BIKE, MAT_BIKE_WHEEL = 4, 5, 6, 7, 8
MAT_BUILDING, MAT_WALL, MAT_POLE, MAT_SIGN, MAT_TRUNK, MAT_FOLIAGE = 9, 10, 11, 12, 13, 14
NUM_MATERIALS = 15

_PAINTS = np.array(
    [
        [0.92, 0.92, 0.92],
        [0.70, 0.71, 0.73],
        [0.08, 0.08, 0.09],
        [0.30, 0.31, 0.33],
        [0.62, 0.06, 0.05],
        [0.10, 0.18, 0.45],
        [0.05, 0.09, 0.22],
        [0.12, 0.32, 0.16],
        [0.80, 0.65, 0.15],
        [0.45, 0.30, 0.20],
        [0.85, 0.85, 0.80],
    ]
)
_CLOTHES = np.array(
    [
        [0.10, 0.10, 0.12],
        [0.15, 0.17, 0.35],
        [0.55, 0.10, 0.10],
        [0.75, 0.75, 0.72],
        [0.25, 0.35, 0.20],
        [0.40, 0.32, 0.25],
        [0.60, 0.55, 0.20],
        [0.20, 0.40, 0.60],
    ]
)
_WALLS = np.array(
    [
        [0.75, 0.70, 0.62],
        [0.60, 0.55, 0.50],
        [0.80, 0.78, 0.75],
        [0.55, 0.35, 0.28],
        [0.45, 0.45, 0.47],
        [0.85, 0.80, 0.65],
        [0.65, 0.60, 0.70],
    ]
)


def rot_y(angle) -> np.ndarray:
    """``R_y(angle)`` ``(..., 3, 3)``: ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]`` (KITTI's yaw)."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


# =====================================================================================
# Lighting
# =====================================================================================
@dataclasses.dataclass(frozen=True)
class Lighting:
    """Sun, sky and atmosphere of a frame or sequence (world frame, linear RGB in [0, 1]).

    Attributes:
      sun: ``(3,)`` unit vector towards the sun (``sun[1] < 0``: above the horizon).
      sun_color, ambient: ``(3,)`` irradiance of the sun and of the sky dome.
      sky_zenith, sky_horizon: ``(3,)`` sky colours; the horizon colour is also the fog colour.
      fog_distance: metres over which the fog reaches ``1 - 1/e``.
      exposure: scale applied before quantisation.
      shadows: whether objects and structures cast sun shadows on the ground.
    """

    sun: np.ndarray
    sun_color: np.ndarray
    ambient: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    fog_distance: float
    exposure: float
    shadows: bool = True


def sample_lighting(rng: np.random.Generator, *, shadows: bool = True) -> Lighting:
    """Random daylight: sun elevation 15-70 degrees, any azimuth, clear to overcast."""
    elev = np.deg2rad(rng.uniform(15.0, 70.0))
    azim = rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(elev) * np.sin(azim), -np.sin(elev), np.cos(elev) * np.cos(azim)])
    overcast = rng.uniform(0.0, 1.0) ** 2
    warm = rng.uniform(-0.05, 0.08)
    sun_color = (1.0 - 0.75 * overcast) * np.array([1.0 + warm, 0.97, 0.92 - warm]) * 0.85
    ambient = (0.35 + 0.3 * overcast) * np.array([0.85, 0.92, 1.05]) * rng.uniform(0.85, 1.1)
    sky_zenith = (1 - overcast) * np.array([0.30, 0.50, 0.85]) + overcast * np.array(
        [0.7, 0.72, 0.75]
    )
    sky_horizon = (1 - overcast) * np.array([0.75, 0.82, 0.92]) + overcast * np.array(
        [0.82, 0.83, 0.84]
    )
    return Lighting(
        sun=sun,
        sun_color=sun_color,
        ambient=ambient,
        sky_zenith=sky_zenith,
        sky_horizon=sky_horizon,
        fog_distance=float(rng.uniform(400.0, 1500.0)),
        exposure=float(rng.uniform(0.85, 1.15)),
        shadows=shadows,
    )


# =====================================================================================
# Objects
# =====================================================================================
def sample_dims(rng: np.random.Generator, cls: str) -> np.ndarray:
    """``(h, w, l)`` in metres: Gaussian around the class mean, clipped to the class range."""
    mean, std, lo, hi = _DIMS_ARRAYS[cls]
    return np.clip(mean + std * np.clip(rng.standard_normal(3), -2.5, 2.5), lo, hi)


_DIMS_ARRAYS = {k: tuple(np.asarray(a, np.float64) for a in v) for k, v in CLASS_DIMS.items()}


def _box(x0, x1, y0, y1, z0, z1):
    """Centre and half extents of the box ``[x0, x1] x [y0, y1] x [z0, z1]``."""
    return (
        np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2]),
        np.array([(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2]),
    )


def object_parts(cls: str, dims, rng: np.random.Generator) -> list[tuple]:
    """The boxes an object is built of, in its object frame.

    Args:
      cls: one of :data:`CLASSES`.
      dims: ``(h, w, l)`` metres.
      rng: for colours.

    Returns:
      A list of ``(centre (3,), half_extents (3,), material, colour (3,))``; their union's
      bounding box is exactly ``x' in [-l/2, l/2]``, ``y' in [-h, 0]``, ``z' in [-w/2, w/2]``.
    """
    h, w, l = (float(v) for v in dims)
    parts = []

    def add(box, material, colour):
        parts.append((box[0], box[1], material, np.asarray(colour, np.float64)))

    if cls in ("Car", "Van"):
        paint = np.clip(_PAINTS[rng.integers(len(_PAINTS))] * rng.uniform(0.9, 1.08), 0, 1)
        van = cls == "Van"
        r = 0.34 * h / 2.2 if van else 0.2 * h
        axle = l / 2 - (0.18 if van else 0.21) * l
        zw = w / 2 - 0.02
        for sx in (-1.0, 1.0):  # one box per axle: both wheels (seen below the body)
            add(
                _box(sx * axle - 0.95 * r, sx * axle + 0.95 * r, -2 * r, 0.0, -zw, zw),
                MAT_TYRE,
                [0.05, 0.05, 0.05],
            )
        clearance = min(0.3, 0.8 * 2 * r)
        if van:
            split = 0.45 * h
            add(_box(-l / 2, l / 2, -split, -clearance, -w / 2, w / 2), MAT_PAINT, paint)
            add(
                _box(-l / 2, l / 2 - 0.12 * l, -h, -split, -w / 2 + 0.03, w / 2 - 0.03),
                MAT_VAN_UPPER,
                paint,
            )
        else:
            split = 0.58 * h
            rear = -rng.uniform(0.33, 0.44) * l
            front = rng.uniform(0.12, 0.2) * l
            add(_box(-l / 2, l / 2, -split, -clearance, -w / 2, w / 2), MAT_PAINT, paint)
            add(_box(rear, front, -h, -split, -w / 2 + 0.07, w / 2 - 0.07), MAT_CABIN, paint)
    elif cls == "Pedestrian":
        trousers = _CLOTHES[rng.integers(len(_CLOTHES))]
        shirt = _CLOTHES[rng.integers(len(_CLOTHES))] * rng.uniform(0.8, 1.2)
        hair = np.array([0.08, 0.06, 0.05]) * rng.uniform(0.6, 3.0)
        add(_box(-l / 2, l / 2, -0.48 * h, 0.0, -0.3 * w, 0.3 * w), MAT_LEGS, trousers)
        t = min(0.15, l / 2)
        add(_box(-t, t, -0.86 * h, -0.48 * h, -w / 2, w / 2), MAT_TORSO, np.clip(shirt, 0, 1))
        add(_box(-0.1, 0.1, -h, -h + 0.22, -0.09, 0.09), MAT_HEAD, np.clip(hair, 0, 1))
    elif cls == "Cyclist":
        bike = _PAINTS[rng.integers(len(_PAINTS))]
        shirt = _CLOTHES[rng.integers(len(_CLOTHES))]
        trousers = _CLOTHES[rng.integers(len(_CLOTHES))]
        hair = np.array([0.08, 0.06, 0.05]) * rng.uniform(0.6, 3.0)
        r = 0.33
        s = h / 1.74
        for sx in (-1.0, 1.0):
            xc = sx * (l / 2 - r)
            add(_box(xc - r, xc + r, -2 * r, 0.0, -0.03, 0.03), MAT_BIKE_WHEEL, [0.04, 0.04, 0.04])
        xa = l / 2 - r
        add(_box(-xa, xa, -0.95 * s, -0.4 * s, -0.04, 0.04), MAT_BIKE, bike)
        add(_box(-0.25, 0.15, -0.95 * s, -0.35 * s, -0.15, 0.15), MAT_LEGS, trousers)
        add(_box(-0.3, 0.08, -0.86 * h, -0.55 * h, -w / 2, w / 2), MAT_TORSO, shirt)
        add(_box(-0.06, 0.16, -h, -h + 0.21, -0.09, 0.09), MAT_HEAD, np.clip(hair, 0, 1))
    else:
        raise Jaxvision3dError(f"unknown class {cls!r}; expected one of {CLASSES}")
    return parts


# =====================================================================================
# Ego motion
# =====================================================================================
@dataclasses.dataclass(frozen=True)
class EgoPath:
    """The ego car's motion along its lane (road coordinates), smooth in position and heading.

    ``s(t) = s0 + v0 t - a T / (2 pi) (cos(2 pi t / T) - 1)`` (speed ``v0 + a sin(2 pi t / T)``),
    ``d(s) = d0 + A sin(2 pi s / L + phase)`` (a gentle weave inside the lane); the heading is the
    road's plus ``atan(dd/ds)``.
    """

    s0: float
    d0: float
    v0: float
    accel_amp: float
    accel_period: float
    weave_amp: float
    weave_length: float
    weave_phase: float

    @property
    def v_min(self) -> float:
        return self.v0 - self.accel_amp

    @property
    def v_max(self) -> float:
        return self.v0 + self.accel_amp

    def s(self, t) -> np.ndarray:
        t = np.asarray(t, np.float64)
        w = 2 * np.pi / self.accel_period
        return self.s0 + self.v0 * t - self.accel_amp / w * (np.cos(w * t) - 1.0)

    def pose(self, road: Road, t) -> np.ndarray:
        """``(..., 4, 4)`` ``T_world_cam`` of the left camera at times ``t`` (seconds)."""
        s = self.s(t)
        k = 2 * np.pi / self.weave_length
        d = self.d0 + self.weave_amp * np.sin(k * s + self.weave_phase)
        slope = self.weave_amp * k * np.cos(k * s + self.weave_phase)
        x, z = road.point(s, d)
        yaw = road.heading(s) + np.arctan(slope)
        T = np.zeros(np.shape(s) + (4, 4))
        T[..., :3, :3] = rot_y(yaw)
        T[..., 0, 3] = x
        T[..., 2, 3] = z
        T[..., 3, 3] = 1.0
        return T


# =====================================================================================
# Motion across the road
# =====================================================================================
@dataclasses.dataclass(frozen=True)
class LateralMotion:
    """Smooth sideways displacements of the objects in road coordinates (lane changes, crossings).

    Object ``o`` is displaced across the road by ``offset[o] * f(x)``, ``x = (t - start[o]) /
    length[o]`` clipped to ``[0, 1]``, where ``f`` rises from 0 to 1 with the lateral speed
    ``offset / ((1 - ease) length)`` times a smooth trapezoid: a half cosine from 0 to 1 over the
    first ``ease`` fraction of ``length``, constant, and a half cosine back to 0 over the last
    (``ease = 0.5``: a single cosine bell, a lane change). Position and speed are continuous.

    Attributes:
      start: ``(O,)`` seconds when the sideways motion starts.
      length: ``(O,)`` seconds it lasts (> 0).
      ease: ``(O,)`` fraction of ``length`` spent accelerating (and decelerating), in (0, 0.5].
      offset: ``(O,)`` total displacement along ``d``, metres (0: the object does not move
        sideways).
      steer: ``(O,)`` bool: the yaw follows the direction of motion (cars changing lanes; the
        heading is that of the world velocity ``v (1 - kappa d) t + d' n``); otherwise the yaw
        stays ``obj_yaw`` relative to the road (pedestrians facing across it).
    """

    start: np.ndarray
    length: np.ndarray
    ease: np.ndarray
    offset: np.ndarray
    steer: np.ndarray

    @staticmethod
    def none(n: int) -> LateralMotion:
        """No sideways motion for ``n`` objects."""
        return LateralMotion(
            np.zeros(n), np.ones(n), np.full(n, 0.5), np.zeros(n), np.zeros(n, bool)
        )

    def select(self, idx) -> LateralMotion:
        return LateralMotion(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))

    @staticmethod
    def concatenate(items: list[LateralMotion]) -> LateralMotion:
        return LateralMotion(
            *(
                np.concatenate([getattr(m, f.name) for m in items])
                for f in dataclasses.fields(LateralMotion)
            )
        )

    def _profile(self, t):
        """``(f, df/dt)`` at times ``t`` (broadcast against the objects)."""
        t = np.asarray(t, np.float64)
        e = self.ease
        x = np.clip((t - self.start) / self.length, 0.0, 1.0)
        y = np.minimum(x, 1.0 - x)  # distance to the nearer end, in units of length
        rise = y < e
        yr = np.where(rise, y, 0.0) / e
        # Integral of the speed profile from the nearer end, and the profile itself.
        part = np.where(rise, y / 2 - e / (2 * np.pi) * np.sin(np.pi * yr), y - e / 2)
        speed = np.where(rise, 0.5 * (1.0 - np.cos(np.pi * yr)), 1.0)
        speed = np.where((x <= 0.0) | (x >= 1.0), 0.0, speed)
        total = 1.0 - e
        f = np.where(x <= 0.5, part, total - part) / total
        return f, speed / (total * self.length)

    def displacement(self, t) -> np.ndarray:
        """``(O,)`` sideways displacement (metres along ``d``) at time ``t``."""
        return self.offset * self._profile(t)[0]

    def velocity(self, t) -> np.ndarray:
        """``(O,)`` sideways speed ``d'`` (m/s) at time ``t``."""
        return self.offset * self._profile(t)[1]


# =====================================================================================
# Scene
# =====================================================================================
@dataclasses.dataclass
class Primitives:
    """Oriented boxes in some frame (world or camera).

    Attributes:
      center: ``(P, 3)`` box centres, metres. half: ``(P, 3)`` half extents along the box's own
      axes. yaw: ``(P,)`` rotation about y (``R_y(yaw)`` maps box axes to the frame).
      material: ``(P,)`` int. colour: ``(P, 3)`` base albedo. seed: ``(P,)`` texture offsets.
      owner: ``(P,)`` index of the labelled object a part belongs to, ``-1`` for structures.
    """

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    material: np.ndarray
    colour: np.ndarray
    seed: np.ndarray
    owner: np.ndarray

    def __len__(self) -> int:
        return int(self.owner.shape[0])

    def select(self, idx) -> Primitives:
        return Primitives(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})

    @staticmethod
    def concatenate(items: list[Primitives]) -> Primitives:
        return Primitives(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in items])
                for f in dataclasses.fields(Primitives)
            }
        )


@dataclasses.dataclass
class Scene:
    """A generated world.

    Attributes:
      road: the road (world frame = left camera at time 0).
      mount_height: camera height above the ground, metres (the ground is ``y = mount_height``).
      lighting: sun and sky.
      obj_class: ``(O,)`` int index into :data:`CLASSES`.
      obj_dims: ``(O, 3)`` ``(h, w, l)`` metres.
      obj_s, obj_d, obj_v, obj_yaw: ``(O,)`` road position at time 0, speed along +s (m/s, 0 for
        parked objects) and yaw relative to the road direction (0: heading along +s).
      parts: object parts in object frames (``owner`` indexes the objects).
      structures: static structures in the world frame.
      ego: the ego path (None for single frames: the camera stays at the identity).
      seed: seed of the texture tiles (one per data set, shared by its scenes).
      asphalt_tone: grey level of the road surface.
      lateral: sideways motion of the objects (lane changes, crossings), None for none.
    """

    road: Road
    mount_height: float
    lighting: Lighting
    obj_class: np.ndarray
    obj_dims: np.ndarray
    obj_s: np.ndarray
    obj_d: np.ndarray
    obj_v: np.ndarray
    obj_yaw: np.ndarray
    parts: Primitives
    structures: Primitives
    ego: EgoPath | None = None
    seed: int = 0
    asphalt_tone: float = 0.25
    lateral: LateralMotion | None = None

    @property
    def num_objects(self) -> int:
        return int(self.obj_class.shape[0])

    def class_names(self) -> np.ndarray:
        return np.asarray(CLASSES)[self.obj_class] if self.num_objects else np.zeros(0, str)

    @property
    def is_moving(self) -> np.ndarray:
        """``(O,)`` bool: the object moves at some time (along or across the road)."""
        moving = self.obj_v != 0
        if self.lateral is not None:
            moving = moving | (self.lateral.offset != 0)
        return moving

    def object_sd(self, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates ``(s, d)`` ``(O,)`` of the objects' bottom centres at time ``t``."""
        s = self.obj_s + self.obj_v * t
        if self.lateral is None:
            return s, self.obj_d
        return s, self.obj_d + self.lateral.displacement(t)

    def object_poses(self, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Bottom centres ``(O, 3)`` (world, metres) and yaws ``ry`` ``(O,)`` at time ``t``."""
        if self.lateral is not None:
            return self._lateral_poses(t)
        s = self.obj_s + self.obj_v * t
        x, z = self.road.point(s, self.obj_d)
        y = np.full_like(x, self.mount_height)
        ry = self.road.ry(s) + self.obj_yaw
        return np.stack([x, y, z], -1), ry

    def _lateral_poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        lat = self.lateral
        s, d = self.object_sd(t)
        x, z = self.road.point(s, d)
        y = np.full_like(x, self.mount_height)
        # Heading of the world velocity v (1 - kappa d) t + d' n relative to the road tangent t.
        along = self.obj_v * (1.0 - road_curvature(self.road, s) * d)
        across = lat.velocity(t)
        steer = lat.steer & (along != 0)
        delta = np.arctan(np.divide(across, along, out=np.zeros_like(across), where=steer))
        ry = self.road.ry(s) + self.obj_yaw + delta
        return np.stack([x, y, z], -1), ry

    def object_boxes(self, t: float = 0.0) -> np.ndarray:
        """``(O, 7)`` KITTI boxes ``[x, y, z, h, w, l, ry]`` in the world frame at time ``t``."""
        loc, ry = self.object_poses(t)
        return np.concatenate([loc, self.obj_dims, ry[:, None]], axis=1)

    def ego_pose(self, t: float = 0.0) -> np.ndarray:
        """``(4, 4)`` ``T_world_cam`` of the left camera (identity without an ego path)."""
        if self.ego is None:
            return np.eye(4)
        return self.ego.pose(self.road, t)

    def primitives(self, t: float = 0.0) -> Primitives:
        """All boxes of the world at time ``t``, in the world frame."""
        loc, ry = self.object_poses(t)
        p = self.parts
        if len(p):
            owner_ry = ry[p.owner]
            R = rot_y(owner_ry)
            center = loc[p.owner] + np.einsum("pij,pj->pi", R, p.center)
            moved = Primitives(center, p.half, owner_ry, p.material, p.colour, p.seed, p.owner)
        else:
            moved = p
        return Primitives.concatenate([moved, self.structures])


class _Builder:
    """Collects objects and structures in road coordinates while a scene is generated."""

    def __init__(self, rng: np.random.Generator, road: Road):
        self.rng = rng
        self.road = road
        self.objects: list[tuple] = []  # (cls, dims, s, d, v, yaw)
        self.parts: list[tuple] = []  # (owner, centre, half, material, colour)
        self.structs: list[tuple] = []  # (s, d, y_centre, half, yaw_offset, material, colour)

    def add_object(self, cls: str, dims, s: float, d: float, v: float, yaw: float) -> None:
        owner = len(self.objects)
        self.objects.append((CLASSES.index(cls), np.asarray(dims), s, d, v, yaw))
        for centre, half, material, colour in object_parts(cls, dims, self.rng):
            self.parts.append((owner, centre, half, material, colour))

    def add_structure(self, s, d, bottom, top, length, depth, material, colour, yaw=0.0) -> None:
        """A box standing on the ground (``bottom``/``top`` heights above it), centre at (s, d)."""
        half = np.array([length / 2, (top - bottom) / 2, depth / 2])
        self.structs.append((s, d, -(bottom + top) / 2, half, yaw, material, np.asarray(colour)))


def road_curvature(road: Road, s) -> np.ndarray:
    """Curvature ``dpsi/ds`` (1/m) of the road at ``s`` (that of its piecewise-linear heading)."""
    s = np.asarray(s, np.float64)
    slopes = np.diff(road.psi) / np.diff(road.s)
    i = np.clip(np.searchsorted(road.s, s, side="right") - 1, 0, slopes.size - 1)
    inside = (s >= road.s[0]) & (s <= road.s[-1])
    return np.where(inside, slopes[i], 0.0)


def _sagitta(road: Road, s0: float, s1: float) -> float:
    """Deviation (m) of a chord over ``[s0, s1]`` from the road: ``L^2 kappa / 8``."""
    ss = np.linspace(s0, s1, 9)
    psi = road.heading(ss)
    kappa = np.max(np.abs(np.diff(psi))) / max(ss[1] - ss[0], 1e-6)
    return (s1 - s0) ** 2 * kappa / 8.0


def _sat_overlap(a, b, margin: float) -> bool:
    """Whether two rectangles ``(cs, cd, half_len, half_wid, angle)`` overlap (separating axes)."""
    reach = np.hypot(a[2], a[3]) + np.hypot(b[2], b[3]) + margin
    if (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 > reach * reach:
        return False
    axes = []
    for _, _, _, _, ang in (a, b):
        axes += [np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])]
    ca, cb = np.array(a[:2]), np.array(b[:2])
    for ax in axes:
        ra = sum(abs(h * np.dot(ax, u)) for h, u in _rect_axes(a))
        rb = sum(abs(h * np.dot(ax, u)) for h, u in _rect_axes(b))
        if abs(np.dot(cb - ca, ax)) > ra + rb + margin:
            return False
    return True


def _rect_axes(r):
    _, _, hl, hw, ang = r
    return [(hl, np.array([np.cos(ang), np.sin(ang)])), (hw, np.array([-np.sin(ang), np.cos(ang)]))]


def generate_scene(
    rng: np.random.Generator,
    *,
    mount_height: float = 1.65,
    s_range: tuple[float, float] = (-80.0, 260.0),
    ego_speed: tuple[float, float] | None = None,
    duration: float = 0.0,
    traffic_density: float = 1.0,
    parked_density: float = 1.0,
    pedestrian_density: float = 1.0,
    cyclist_density: float = 1.0,
    shadows: bool = True,
    seed: int = 0,
    crossing: bool = False,
) -> Scene:
    """Generates a world around the ego car.

    Args:
      rng: numpy Generator; the scene is a deterministic function of its state.
      mount_height: camera height above the ground, metres.
      s_range: road range around the ego at time 0 (``s = 0``), metres. For sequences it is
        extended by the distance the ego covers in ``duration``.
      ego_speed: ``(v_min, v_max)`` m/s of a moving ego (a sequence), or None for a single frame
        (the camera stands at the identity pose).
      duration: seconds the scene must stay populated for (a sequence's length).
      traffic_density, parked_density, pedestrian_density, cyclist_density: multipliers of the
        default numbers of moving cars per lane, parked cars, pedestrians and cyclists.
      shadows: whether objects cast sun shadows on the ground.
      seed: seed of the texture tiles (give all scenes of a data set the same one; the tiles
        are cached per seed).
      crossing: also move road users across the road (:class:`LateralMotion`): on roads with
        several lanes per direction 40 % of the moving cars that pass 5-80 m ahead of the ego try
        to change lanes there (into a gap that stays free of other road users and of the ego
        until ``duration``), and
        up to ``round((1.5 + duration / 6 s) * pedestrian_density)`` extra pedestrians (a
        quarter of them cyclists when ``cyclist_density > 0``) cross from kerb to kerb at
        1-1.8 m/s (cyclists 1.8-2.6 m/s), 8-40 m ahead of the ego at some time of the sequence,
        where they meet neither the ego nor standing objects or structures; moving road users
        that would run into them (at most 8 per crossing) are left out. The scene without
        ``crossing`` is drawn first from ``rng``: its objects keep their order and values (but
        for those left out), the crossing users are appended.

    Returns:
      The scene; its world frame is the ego's left camera at time 0.
    """
    _check_densities(
        traffic_density=traffic_density,
        parked_density=parked_density,
        pedestrian_density=pedestrian_density,
        cyclist_density=cyclist_density,
        duration=duration,
    )
    ego_v, ego_v0, ego_amp = _sample_ego_speed(rng, ego_speed)
    travel = ego_v[1] * duration
    v_traffic = 15.0
    s_lo = s_range[0] - v_traffic * duration
    s_hi = s_range[1] + travel + v_traffic * duration
    road = generate_road(rng, s_min=s_lo - 60.0, s_max=s_hi + 60.0)
    b = _Builder(rng, road)
    ego_lane, ego, ego_yaw_noise = _sample_ego_path(rng, road, ego_speed, ego_v0, ego_amp)
    _add_traffic(b, ego_lane, ego_v, ego_speed is not None, s_lo, s_hi, traffic_density)
    for side, sign in ((0, 1.0), (1, -1.0)):
        _populate_side(
            b, side, sign, s_lo, s_hi, parked_density, pedestrian_density, cyclist_density
        )
    _add_skyline(b, s_lo, s_hi)
    scene = _assemble_scene(
        b,
        ego,
        ego_yaw_noise,
        moving_ego=ego_speed is not None,
        mount_height=mount_height,
        shadows=shadows,
        seed=seed,
    )
    if crossing:
        scene = _add_crossing(
            scene, rng, ego, b.structs, duration, pedestrian_density, cyclist_density
        )
    return scene


def _check_densities(**values: float) -> None:
    for name, value in values.items():
        if not (np.isfinite(value) and value >= 0):
            raise Jaxvision3dError(f"{name} must be finite and >= 0, got {value}")


def _sample_ego_speed(rng: np.random.Generator, ego_speed) -> tuple[tuple, float, float]:
    """``((v_min, v_max), v0, amplitude)`` of the ego's speed (all 0 for a single frame)."""
    if ego_speed is None:
        return (0.0, 0.0), 0.0, 0.0
    lo, hi = ego_speed
    if not (0 <= lo <= hi):
        raise Jaxvision3dError(
            f"ego_speed must be (v_min, v_max) with 0 <= v_min <= v_max, got {ego_speed}"
        )
    ego_v0 = rng.uniform(lo, hi)
    ego_amp = min(ego_v0 - lo, hi - ego_v0, 2.0) * rng.uniform(0.0, 1.0)
    return (ego_v0 - ego_amp, ego_v0 + ego_amp), ego_v0, ego_amp


def _sample_ego_path(
    rng: np.random.Generator, road: Road, ego_speed, ego_v0: float, ego_amp: float
) -> tuple[int, EgoPath, float]:
    """The ego's lane, its path and the yaw noise of a single frame's camera."""
    ego_lane = int(rng.integers(road.lanes))
    ego_d0 = (ego_lane + 0.5) * road.lane_width + rng.uniform(-0.25, 0.25)
    if ego_speed is None:
        ego = EgoPath(0.0, ego_d0, 0.0, 0.0, 10.0, 0.0, 80.0, 0.0)
    else:
        ego = EgoPath(
            0.0,
            ego_d0,
            ego_v0,
            ego_amp,
            float(rng.uniform(8.0, 20.0)),
            float(rng.uniform(0.0, 0.25)),
            float(rng.uniform(60.0, 120.0)),
            float(rng.uniform(0, 2 * np.pi)),
        )
    ego_yaw_noise = 0.0 if ego_speed is not None else float(rng.normal(0.0, 0.03))
    return ego_lane, ego, ego_yaw_noise


def _car_class(rng: np.random.Generator) -> str:
    return "Van" if rng.random() < 0.15 else "Car"


def _add_traffic(
    b: _Builder,
    ego_lane: int,
    ego_v: tuple,
    moving_ego: bool,
    s_lo: float,
    s_hi: float,
    traffic_density: float,
) -> None:
    """Moving traffic on every lane, one speed per lane (no collisions)."""
    rng, road = b.rng, b.road
    for side, sign in ((0, 1.0), (1, -1.0)):
        for lane in range(road.lanes):
            d = sign * (lane + 0.5) * road.lane_width
            speed = rng.uniform(6.0, 14.0)
            spacing = 28.0 / max(traffic_density, 1e-6)
            if traffic_density <= 0:
                continue
            is_ego_lane = side == 0 and lane == ego_lane
            if is_ego_lane:
                ahead_v = ego_v[1] + rng.uniform(0.5, 3.0)
                behind_v = max(0.0, ego_v[0] - rng.uniform(0.5, 3.0))
                if not moving_ego:
                    ahead_v = behind_v = 0.0
            pos = s_lo + rng.uniform(0, spacing)
            while pos < s_hi:
                cls = _car_class(rng)
                dims = sample_dims(rng, cls)
                v = sign * speed
                if is_ego_lane:
                    front, back = pos + dims[2] / 2, pos - dims[2] / 2
                    if back < 6.0 and front > -8.0:  # the ego car and its safety gap
                        pos += dims[2] + rng.uniform(2.0, 10.0)
                        continue
                    v = ahead_v if pos > 0 else behind_v
                yaw = 0.0 if sign > 0 else np.pi
                b.add_object(cls, dims, pos, d + rng.normal(0, 0.12), v, yaw + rng.normal(0, 0.02))
                pos += dims[2] + 3.0 + rng.exponential(spacing)


def _populate_side(
    b: _Builder,
    side: int,
    sign: float,
    s_lo: float,
    s_hi: float,
    parked_density: float,
    pedestrian_density: float,
    cyclist_density: float,
) -> None:
    """One side of the road: bike lane, parking, sidewalk, verge and kerb poles."""
    rs = b.road.sides[side]
    if rs.bike > 0 and cyclist_density > 0:
        _add_bike_lane_cyclists(b, side, sign, s_lo, s_hi, cyclist_density)
    if rs.parking > 0 and parked_density > 0:
        _add_parked_cars(b, side, sign, s_lo, s_hi, parked_density)
    if pedestrian_density > 0:
        _add_sidewalk_users(b, side, sign, s_lo, s_hi, pedestrian_density, cyclist_density)
    _populate_verge(b, side, sign, s_lo, s_hi, parked_density)
    _add_kerb_poles(b, side, sign, s_lo, s_hi)


def _add_bike_lane_cyclists(b: _Builder, side, sign, s_lo, s_hi, cyclist_density) -> None:
    rng, road = b.rng, b.road
    speed = rng.uniform(3.0, 6.5)
    pos = s_lo + rng.uniform(0, 40)
    while pos < s_hi:
        dims = sample_dims(rng, "Cyclist")
        v = speed * (1 if sign > 0 else -1)
        b.add_object(
            "Cyclist",
            dims,
            pos,
            sign * road.bike_centre(side),
            v,
            (0.0 if sign > 0 else np.pi) + rng.normal(0, 0.03),
        )
        pos += dims[2] + 4.0 + rng.exponential(70.0 / cyclist_density)


def _add_parked_cars(b: _Builder, side, sign, s_lo, s_hi, parked_density) -> None:
    rng, road = b.rng, b.road
    pos = s_lo + rng.uniform(0, 10)
    while pos < s_hi:
        if rng.random() < 0.25:  # an empty stretch
            pos += rng.uniform(5.0, 40.0)
            continue
        cls = _car_class(rng)
        dims = sample_dims(rng, cls)
        flip = rng.random() < 0.15
        yaw = (0.0 if sign > 0 else np.pi) + (np.pi if flip else 0.0) + rng.normal(0, 0.04)
        b.add_object(
            cls,
            dims,
            pos + dims[2] / 2,
            sign * (road.parking_centre(side) + rng.normal(0, 0.08)),
            0.0,
            yaw,
        )
        pos += dims[2] + rng.uniform(0.6, 3.0) + rng.exponential(4.0 / parked_density)


def _add_sidewalk_users(
    b: _Builder, side, sign, s_lo, s_hi, pedestrian_density, cyclist_density
) -> None:
    """Pedestrians (and cyclists where there is no bike lane) in two strips of the sidewalk."""
    rng, road = b.rng, b.road
    rs = road.sides[side]
    start, width = road.sidewalk_start(side), rs.sidewalk
    for frac in (max(0.5, 0.3 * width) / width, 0.72):
        d = sign * (start + frac * width)
        v = rng.uniform(0.6, 1.6) * rng.choice([-1.0, 1.0])
        if rng.random() < 0.25:
            v = 0.0
        riders = rs.bike == 0 and rng.random() < 0.3 * cyclist_density
        if riders:
            v = np.sign(v or 1.0) * rng.uniform(2.5, 4.5)
        pos = s_lo + rng.uniform(0, 10)
        while pos < s_hi:
            cls = "Cyclist" if riders else "Pedestrian"
            dims = sample_dims(rng, cls)
            if v == 0:
                yaw = rng.uniform(-np.pi, np.pi)
            else:
                yaw = (0.0 if v > 0 else np.pi) + rng.normal(0, 0.08)
            b.add_object(cls, dims, pos, d + rng.normal(0, 0.05), v, yaw)
            gap = (120.0 if riders else 55.0) / pedestrian_density
            pos += max(dims[2], 0.8) + 0.8 + rng.exponential(gap)


def _add_kerb_poles(b: _Builder, side, sign, s_lo, s_hi) -> None:
    """Poles with signs on the kerb."""
    rng, road = b.rng, b.road
    pos = s_lo + rng.uniform(0, 30)
    while pos < s_hi:
        height = rng.uniform(3.5, 8.0)
        d = sign * (road.kerb_start(side) + 0.125)
        b.add_structure(pos, d, 0.0, height, 0.15, 0.15, MAT_POLE, [0.45, 0.46, 0.48])
        if rng.random() < 0.6:
            top = max(height - rng.uniform(0.2, 1.0), 3.4)
            col = [[0.8, 0.1, 0.1], [0.1, 0.25, 0.7], [0.9, 0.9, 0.9], [0.9, 0.75, 0.1]][
                rng.integers(4)
            ]
            b.add_structure(pos + 0.1, d - sign * 0.12, top - 0.6, top, 0.05, 0.6, MAT_SIGN, col)
        pos += rng.uniform(18.0, 45.0)


def _add_skyline(b: _Builder, s_lo: float, s_hi: float) -> None:
    """Far buildings on both sides, beyond the verges."""
    rng = b.rng
    for sign in (1.0, -1.0):
        pos = s_lo + rng.uniform(0, 60)
        while pos < s_hi + 150:
            length = rng.uniform(20, 60)
            depth = rng.uniform(15, 40)
            d = sign * (rng.uniform(60.0, 130.0) + depth / 2)
            col = _WALLS[rng.integers(len(_WALLS))] * rng.uniform(0.7, 1.0)
            b.add_structure(pos, d, 0.0, rng.uniform(10, 45), length, depth, MAT_BUILDING, col)
            pos += length + rng.uniform(10.0, 80.0)


def _part_primitives(rows: list[tuple], rng: np.random.Generator) -> Primitives:
    """Object parts ``(owner, centre, half, material, colour)`` as primitives in object frames
    (texture seeds drawn from ``rng``)."""
    q = len(rows)
    return Primitives(
        center=np.array([r[1] for r in rows], np.float64).reshape(q, 3),
        half=np.array([r[2] for r in rows], np.float64).reshape(q, 3),
        yaw=np.zeros(q),
        material=np.array([r[3] for r in rows], np.int64).reshape(q),
        colour=np.array([r[4] for r in rows], np.float64).reshape(q, 3),
        seed=rng.uniform(0, 1000, q),
        owner=np.array([r[0] for r in rows], np.int64).reshape(q),
    )


def _structure_primitives(
    structs: list[tuple], world_road: Road, mount_height: float, rng: np.random.Generator
) -> Primitives:
    """Structures ``(s, d, y_centre, half, yaw_offset, material, colour)`` in the world frame."""
    m = len(structs)
    st_s = np.array([st[0] for st in structs], np.float64).reshape(m)
    st_d = np.array([st[1] for st in structs], np.float64).reshape(m)
    sx, sz = world_road.point(st_s, st_d)
    st_y = mount_height + np.array([st[2] for st in structs], np.float64).reshape(m)
    return Primitives(
        center=np.stack([sx, st_y, sz], -1),
        half=np.array([st[3] for st in structs], np.float64).reshape(m, 3),
        yaw=world_road.ry(st_s) + np.array([st[4] for st in structs], np.float64).reshape(m),
        material=np.array([st[5] for st in structs], np.int64).reshape(m),
        colour=np.array([st[6] for st in structs], np.float64).reshape(m, 3),
        seed=rng.uniform(0, 1000, m),
        owner=np.full(m, -1, np.int64),
    )


def _assemble_scene(
    b: _Builder,
    ego: EgoPath,
    ego_yaw_noise: float,
    *,
    moving_ego: bool,
    mount_height: float,
    shadows: bool,
    seed: int,
) -> Scene:
    """The builder's objects and structures as arrays, in the ego frame at t = 0; then the
    lighting and the asphalt tone (drawn last)."""
    rng, road = b.rng, b.road
    pose0 = ego.pose(road, 0.0)
    yaw0 = float(np.arctan2(pose0[0, 2], pose0[0, 0])) + ego_yaw_noise
    world_road = road.transformed(yaw0, float(pose0[0, 3]), float(pose0[2, 3]))
    objs = b.objects
    n = len(objs)
    parts = _part_primitives(b.parts, rng)
    structures = _structure_primitives(b.structs, world_road, mount_height, rng)
    lighting = sample_lighting(rng, shadows=shadows)
    asphalt_tone = float(rng.uniform(0.2, 0.3))
    return Scene(
        road=world_road,
        mount_height=float(mount_height),
        lighting=lighting,
        obj_class=np.array([o[0] for o in objs], np.int64).reshape(n),
        obj_dims=np.array([o[1] for o in objs], np.float64).reshape(n, 3),
        obj_s=np.array([o[2] for o in objs], np.float64).reshape(n),
        obj_d=np.array([o[3] for o in objs], np.float64).reshape(n),
        obj_v=np.array([o[4] for o in objs], np.float64).reshape(n),
        obj_yaw=np.array([o[5] for o in objs], np.float64).reshape(n),
        parts=parts,
        structures=structures,
        ego=ego if moving_ego else None,
        seed=int(seed),
        asphalt_tone=asphalt_tone,
    )


# =====================================================================================
# Motion across the road
# =====================================================================================
_LANE_CHANGE_PROB = 0.4
_MAX_REMOVED = 8  # moving road users a crossing may take out of the scene (see _add_crossing)
_EGO_BODY = (-1.0, 2.4, 0.95)  # centre behind the camera along s, half length, half width (m)


class _Traffic:
    """The road users as road-aligned rectangles ``(s, d, half_s, half_d)`` over a time grid.

    Conflicts are tested on these (in road coordinates, where lanes are straight): two users
    conflict at a time when their rectangles, grown by total gaps ``margin_s`` along and
    ``margin_d`` across the road, overlap. Crossing users are appended to the objects; removed
    ones are ignored.
    """

    def __init__(self, scene: Scene, ego: EgoPath, times: np.ndarray, structs: list):
        self.times = times
        self.n_base = scene.num_objects
        self.cls = scene.obj_class.copy()
        self.dims = scene.obj_dims.copy()
        self.s = scene.obj_s.copy()
        self.d = scene.obj_d.copy()
        self.v = scene.obj_v.copy()
        self.yaw = scene.obj_yaw.copy()
        self.lateral = LateralMotion.none(self.n_base)
        self.removed = np.zeros(self.n_base, bool)
        s_e = ego.s(times)
        self.ego_s = s_e
        k = 2 * np.pi / ego.weave_length
        d_e = ego.d0 + ego.weave_amp * np.sin(k * s_e + ego.weave_phase)
        cs, hs, hd = _EGO_BODY
        self.ego = (s_e + cs, d_e, np.full_like(s_e, hs), np.full_like(s_e, hd))
        # Static structures near the road (poles and signs on the kerbs), constant over time.
        road = scene.road
        limit = max(road.sidewalk_start(0), road.sidewalk_start(1)) + 1.0
        near = [st for st in structs if abs(st[1]) < limit]
        self.static = tuple(
            np.array([f(st) for st in near], np.float64).reshape(-1, 1)
            for f in (lambda st: st[0], lambda st: st[1], lambda st: st[3][0], lambda st: st[3][2])
        )

    @property
    def count(self) -> int:
        return int(self.cls.shape[0])

    def movable(self) -> np.ndarray:
        """``(O,)`` bool: users a crossing may remove (the generated ones that move)."""
        base = np.arange(self.count) < self.n_base
        return base & ((self.v != 0) | (self.lateral.offset != 0))

    def add(self, cls: str, dims, s: float, d: float, yaw: float, motion: LateralMotion) -> None:
        self.cls = np.append(self.cls, CLASSES.index(cls))
        self.dims = np.concatenate([self.dims, np.asarray(dims, np.float64)[None]])
        self.s, self.d = np.append(self.s, s), np.append(self.d, d)
        self.v, self.yaw = np.append(self.v, 0.0), np.append(self.yaw, yaw)
        self.lateral = LateralMotion.concatenate([self.lateral, motion])
        self.removed = np.append(self.removed, False)

    def set_motion(self, o: int, motion: LateralMotion) -> None:
        for f in dataclasses.fields(LateralMotion):
            getattr(self.lateral, f.name)[o] = getattr(motion, f.name)[0]

    def footprints(self, idx, motion: LateralMotion | None = None) -> tuple:
        """``(s, d, half_s, half_d)``, each ``(len(idx), T)``, of objects ``idx`` (with
        ``motion``, one row per object, instead of their own sideways motion)."""
        idx = np.asarray(idx, np.int64)
        lat = self.lateral.select(idx) if motion is None else motion
        lat = LateralMotion(*(getattr(lat, f.name)[:, None] for f in dataclasses.fields(lat)))
        t = self.times[None, :]
        v = self.v[idx][:, None]
        s = self.s[idx][:, None] + v * t
        d = self.d[idx][:, None] + lat.displacement(t)
        vd = lat.velocity(t)
        delta = np.arctan(np.divide(vd, v, out=np.zeros_like(vd), where=lat.steer & (v != 0)))
        a = self.yaw[idx][:, None] + delta
        w, l = self.dims[idx][:, 1:2], self.dims[idx][:, 2:3]
        c, sn = np.abs(np.cos(a)), np.abs(np.sin(a))
        return s, d, c * l / 2 + sn * w / 2, sn * l / 2 + c * w / 2

    def near(self, rect: tuple, exclude: int = -1, reach: float = 8.0) -> np.ndarray:
        """Objects (not removed) whose paths come within ``reach`` of ``rect``'s bounds."""
        t0, t1 = self.times[0], self.times[-1]
        a, b = self.s + self.v * t0, self.s + self.v * t1
        off = self.lateral.offset
        ok = (np.maximum(a, b) + reach > rect[0].min()) & (np.minimum(a, b) - reach < rect[0].max())
        ok &= (self.d + np.maximum(off, 0.0) + reach > rect[1].min()) & (
            self.d + np.minimum(off, 0.0) - reach < rect[1].max()
        )
        ok &= ~self.removed
        if exclude >= 0:
            ok[exclude] = False
        return np.flatnonzero(ok)

    def hits(self, rect: tuple, idx: np.ndarray, margin_s: float, margin_d: float):
        """Conflicts of the rectangles ``rect`` (each ``(K, T)``) over time: ``(K, T)`` with the
        ego, ``(K, T)`` with the structures and ``(K, M, T)`` with the objects ``idx``."""

        def hit(r, o):
            return (np.abs(r[0] - o[0]) < r[2] + o[2] + margin_s / 2) & (
                np.abs(r[1] - o[1]) < r[3] + o[3] + margin_d / 2
            )

        ego = hit(rect, self.ego)
        st = self.static
        r3 = tuple(x[:, None] for x in rect)
        static = hit(r3, st).any(1) if st[0].size else np.zeros_like(ego)
        objs = (
            hit(r3, self.footprints(idx))
            if idx.size
            else np.zeros(ego.shape[:1] + (0,) + ego.shape[1:], bool)
        )
        return ego, static, objs


def _add_crossing(
    scene: Scene,
    rng: np.random.Generator,
    ego: EgoPath,
    structs: list,
    duration: float,
    pedestrian_density: float,
    cyclist_density: float,
) -> Scene:
    """The scene with lane changes and kerb-to-kerb crossings (see :func:`generate_scene`)."""
    road = scene.road
    lw = road.lane_width
    times = np.linspace(0.0, duration, max(2, int(np.ceil(duration / 0.05)) + 1))
    tr = _Traffic(scene, ego, times, structs)
    n = scene.num_objects

    # --- lane changes into gaps that stay free ------------------------------------------------
    is_car = np.isin(scene.obj_class, [CLASSES.index("Car"), CLASSES.index("Van")])
    if road.lanes > 1:
        for o in range(n):
            v, d = float(scene.obj_v[o]), float(scene.obj_d[o])
            if not (is_car[o] and abs(v) >= 2.0 and abs(d) < road.half_width):
                continue
            # Only cars the camera sees: half way through the change 5-80 m ahead of the ego.
            ahead = scene.obj_s[o] + v * times - tr.ego_s
            seen = np.flatnonzero((ahead > 5.0) & (ahead < 80.0))
            if not seen.size or rng.random() >= _LANE_CHANGE_PROB:
                continue
            T = float(rng.uniform(3.0, 6.0))
            t_start = float(times[seen[rng.integers(seen.size)]] - 0.5 * T)
            lane = int(min(abs(d) // lw, road.lanes - 1))
            targets = [k for k in (lane - 1, lane + 1) if 0 <= k < road.lanes]
            for i in rng.permutation(len(targets)):
                shift = float(np.sign(d) * (targets[i] - lane) * lw)
                one = LateralMotion(
                    np.array([t_start]),
                    np.array([T]),
                    np.array([0.5]),
                    np.array([shift]),
                    np.ones(1, bool),
                )
                old = tr.footprints([o])
                new = tr.footprints([o], one)
                others = tr.near(new, exclude=o)
                # Only the conflicts the lane change creates (not those of the lane it leaves).
                e1, s1, o1 = tr.hits(new, others, 4.0, 0.3)
                e0, s0, o0 = tr.hits(old, others, 4.0, 0.3)
                if not (np.any(e1 & ~e0) or np.any(s1 & ~s0) or np.any(o1 & ~o0)):
                    tr.set_motion(o, one)
                    break

    # --- pedestrians and cyclists crossing from kerb to kerb ------------------------------------
    want = max(1, round((1.5 + duration / 6.0) * pedestrian_density))
    want = want if pedestrian_density > 0 else 0
    tau = 0.6  # seconds to speed up (and to slow down)
    fractions = np.linspace(0.1, 0.9, 9)  # of the crossing done at t_mid, tried at once
    for _ in range(want):
        cls = "Cyclist" if cyclist_density > 0 and rng.random() < 0.25 else "Pedestrian"
        dims = sample_dims(rng, cls)
        speed = rng.uniform(1.8, 2.6) if cls == "Cyclist" else rng.uniform(1.0, 1.8)
        for _try in range(8):
            side = int(rng.integers(2))
            sign = 1.0 if side == 0 else -1.0
            # From the kerb stones of one side to those of the other, waiting there before and
            # after (facing across the road).
            d0 = sign * (road.kerb_start(side) + 0.5 * road.sides[side].kerb)
            d1 = -sign * (road.kerb_start(1 - side) + 0.5 * road.sides[1 - side].kerb)
            T = abs(d1 - d0) / speed + tau
            t_mid = rng.uniform(0.0, duration) if duration > 0 else 0.0
            s_c = float(ego.s(t_mid)) + rng.uniform(8.0, 40.0)
            yaw = -sign * 0.5 * np.pi + rng.normal(0.0, 0.05)
            k = fractions.size
            motion = LateralMotion(
                t_mid - fractions * T,
                np.full(k, T),
                np.full(k, tau / T),
                np.full(k, d1 - d0),
                np.zeros(k, bool),
            )
            f = motion.displacement(times[:, None]).T  # (K, T)
            rect = (
                np.full_like(f, s_c),
                d0 + f,
                np.full_like(f, dims[1] / 2),
                np.full_like(f, dims[2] / 2),
            )
            others = tr.near(rect)
            e, st, ob = tr.hits(rect, others, 1.5, 0.6)
            conflict = ob.any(-1)  # (K, M)
            fixed = ~tr.movable()[others]
            bad = e.any(-1) | st.any(-1) | conflict[:, fixed].any(-1)
            cost = np.where(bad, np.inf, conflict.sum(-1))
            best = int(np.argmin(cost))
            if cost[best] <= _MAX_REMOVED:
                tr.removed[others[conflict[best]]] = True
                tr.add(cls, dims, s_c, d0, yaw, motion.select(slice(best, best + 1)))
                break

    # --- the scene: crossing users appended, removed users dropped ------------------------
    m = tr.count - n
    parts = [scene.parts]
    if m:
        rows = []
        for k in range(m):
            for centre, half, material, colour in object_parts(
                CLASSES[tr.cls[n + k]], tr.dims[n + k], rng
            ):
                rows.append((n + k, centre, half, material, colour))
        parts.append(_part_primitives(rows, rng))
    parts = Primitives.concatenate(parts)
    keep = ~tr.removed
    new_index = np.cumsum(keep) - 1
    parts = parts.select(keep[parts.owner])
    parts.owner = new_index[parts.owner]
    return dataclasses.replace(
        scene,
        obj_class=tr.cls[keep],
        obj_dims=tr.dims[keep],
        obj_s=tr.s[keep],
        obj_d=tr.d[keep],
        obj_v=tr.v[keep],
        obj_yaw=tr.yaw[keep],
        parts=parts,
        lateral=tr.lateral.select(keep),
    )


def _populate_verge(b: _Builder, side: int, sign: float, s_lo: float, s_hi: float, density: float):
    """Buildings, parking lots, walls and trees along one side of the road."""
    rng, road = b.rng, b.road
    edge = road.verge_start(side)
    pos = s_lo + rng.uniform(0, 10)
    while pos < s_hi:
        kind = rng.choice(
            ["building", "lot", "wall", "trees", "empty"], p=[0.45, 0.15, 0.15, 0.15, 0.1]
        )
        if kind == "building":
            length = rng.uniform(8.0, 35.0)
            depth = rng.uniform(8.0, 16.0)
            setback = rng.uniform(0.5, 4.0) + _sagitta(road, pos, pos + length) + 0.3
            col = _WALLS[rng.integers(len(_WALLS))] * rng.uniform(0.8, 1.1)
            b.add_structure(
                pos + length / 2,
                sign * (edge + setback + depth / 2),
                0.0,
                rng.uniform(4.0, 22.0),
                length,
                depth,
                MAT_BUILDING,
                np.clip(col, 0, 1),
            )
            if rng.random() < 0.4:  # a second row behind
                d2 = edge + setback + depth + rng.uniform(5, 20)
                b.add_structure(
                    pos + length / 2 + rng.uniform(-5, 5),
                    sign * (d2 + 6.0),
                    0.0,
                    rng.uniform(8.0, 30.0),
                    length,
                    12.0,
                    MAT_BUILDING,
                    _WALLS[rng.integers(len(_WALLS))],
                )
        elif kind == "lot":
            length = rng.uniform(15.0, 45.0)
            depth = rng.uniform(10.0, 25.0)
            placed: list[tuple] = []
            want = int(rng.poisson(length * depth / 60.0 * density))
            for _ in range(want * 4):
                if len(placed) >= want:
                    break
                cls = "Van" if rng.random() < 0.12 else "Car"
                dims = sample_dims(rng, cls)
                s_c = pos + rng.uniform(dims[2] / 2, length - dims[2] / 2)
                d_c = (
                    edge
                    + 1.0
                    + rng.uniform(dims[2] / 2, max(depth - dims[2] / 2, dims[2] / 2 + 0.1))
                )
                yaw = rng.uniform(-np.pi, np.pi)
                # Footprint in (s, |d|): the heading (cos yaw, sin yaw) in (s, d) is mirrored on
                # the left side.
                rect = (s_c, d_c, dims[2] / 2, dims[1] / 2, yaw if sign > 0 else -yaw)
                if any(_sat_overlap(rect, r, 0.4) for r in placed):
                    continue
                placed.append(rect)
                b.add_object(cls, dims, s_c, sign * d_c, 0.0, yaw)
        elif kind == "wall":
            length = rng.uniform(5.0, 30.0)
            d = edge + rng.uniform(0.3, 1.0) + _sagitta(road, pos, pos + length)
            b.add_structure(
                pos + length / 2,
                sign * d,
                0.0,
                rng.uniform(1.0, 2.8),
                length,
                rng.uniform(0.2, 0.4),
                MAT_WALL,
                [0.62, 0.61, 0.58],
            )
        elif kind == "trees":
            length = rng.uniform(15.0, 50.0)
            t = pos
            while t < pos + length:
                d = sign * (edge + rng.uniform(1.5, 4.0))
                trunk = rng.uniform(2.2, 3.5)
                crown = rng.uniform(2.0, 4.5)
                b.add_structure(t, d, 0.0, trunk + 0.3, 0.3, 0.3, MAT_TRUNK, [0.30, 0.22, 0.15])
                green = np.array([0.18, 0.32, 0.12]) * rng.uniform(0.7, 1.3)
                b.add_structure(t, d, trunk, trunk + crown, crown, crown, MAT_FOLIAGE, green)
                t += rng.uniform(crown + 1.0, crown + 8.0)
        else:
            length = rng.uniform(5.0, 30.0)
        pos += length + rng.uniform(0.0, 6.0)
