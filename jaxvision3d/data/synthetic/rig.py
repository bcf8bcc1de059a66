"""Camera rigs of the synthetic world: presets, scaling, KITTI projection matrices, viewing rays.

A :class:`CameraRig` is a rectified stereo pair (left = KITTI camera 2, right = camera 3) mounted
``mount_height`` metres above a flat ground, looking along the ground (no pitch, no roll). The
left camera is the rig's reference frame, so in the files written by this package

* ``P0 = P2 = K [I | 0]`` (camera 0 and camera 2 coincide; label coordinates are camera-2
  coordinates, as KITTI's rectified camera-0 frame differs from camera 2 only by 6 cm);
* ``P1 = P3 = K [I | (-baseline, 0, 0)]``: the right camera sits ``baseline`` metres to the right
  (``P3[0, 3] = -fx * baseline``, KITTI's sign);
* the ground is the plane ``y = +mount_height`` of the camera frame (x right, y down, z forward).

Pixel centres are at integers. Scaling a preset to another resolution follows
:meth:`jaxvision3d.geometry.cameras.Pinhole.scaled`: ``fx' = fx sx``, ``cx' = (cx + 0.5) sx - 0.5``
(the convention of ``cv2.resize``) with ``sx = W' / W`` and ``sy = H' / H``.

Presets (native size, then what they mimic):

* ``kitti``: 375 x 1242, f 721.5377, (cx, cy) = (609.5593, 172.854), 1.65 m, baseline 0.54 m
  (KITTI's P2 and its colour stereo pair).
* ``nuscenes_front``: 900 x 1600, f 1266.417, (816.267, 491.507), 1.51 m (a nuScenes CAM_FRONT;
  nuScenes has no stereo camera, the right camera is synthetic, baseline 0.54 m).
* ``wide``: 720 x 1280, f 560 (about 97 degrees horizontal field of view), (639.5, 330.0), 1.5 m,
  baseline 0.54 m: a short-focal camera mounted lower, for multi-camera studies.
* ``kitti360_fisheye``: 1400 x 1400 Mei unified fisheye (KITTI-360 ``image_02.yaml``: xi 2.2134,
  k1 0.01657, k2 1.6797, gamma 1336.0 / 1335.8, (716.0, 705.7)), 1.55 m, baseline 0.54 m. Its rays
  come from :meth:`jaxvision3d.geometry.cameras.MeiUnified.unproject`; pixels outside the model's
  valid region are black with depth 0.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxvision3d.errors import CameraParameterError

__all__ = ["CameraRig", "PRESETS", "camera_preset"]


@dataclasses.dataclass(frozen=True)
class CameraRig:
    """A rectified stereo rig over a flat ground.

    Attributes:
      name: preset name (informational).
      height, width: image size in pixels.
      fx, fy, cx, cy: intrinsics of the linear part, pixels (both cameras share them).
      baseline: metres from the left to the right camera (along +x), > 0.
      mount_height: metres from the cameras down to the ground plane, > 0.
      model: ``"pinhole"`` or ``"mei"`` (fisheye; then ``xi, k1, k2, p1, p2`` are used).
      xi, k1, k2, p1, p2: Mei unified model parameters (ignored for the pinhole).
    """

    name: str
    height: int
    width: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float = 0.54
    mount_height: float = 1.65
    model: str = "pinhole"
    xi: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self):
        for key in ("height", "width"):
            value = getattr(self, key)
            if int(value) != value or value < 2:
                raise CameraParameterError(f"CameraRig.{key} must be an integer >= 2, got {value}")
        for key in ("fx", "fy", "baseline", "mount_height"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise CameraParameterError(f"CameraRig.{key} must be finite and > 0, got {value}")
        for key in ("cx", "cy", "xi", "k1", "k2", "p1", "p2"):
            if not math.isfinite(getattr(self, key)):
                raise CameraParameterError(
                    f"CameraRig.{key} must be finite, got {getattr(self, key)}"
                )
        if self.model not in ("pinhole", "mei"):
            raise CameraParameterError(
                f"CameraRig.model must be 'pinhole' or 'mei', got {self.model!r}"
            )

    # --- matrices -----------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix (linear part for the fisheye)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_pinhole(self) -> bool:
        return self.model == "pinhole"

    def P(self, camera: int) -> np.ndarray:
        """(3, 4) float64 KITTI projection matrix of camera 0..3 (see the module docstring)."""
        if camera not in (0, 1, 2, 3):
            raise CameraParameterError(f"camera must be 0, 1, 2 or 3, got {camera!r}")
        P = np.zeros((3, 4))
        P[:, :3] = self.K
        if camera in (1, 3):
            P[0, 3] = -self.fx * self.baseline
        return P

    def camera_offset(self, camera: int) -> np.ndarray:
        """(3,) position of camera ``camera`` in the left (reference) camera frame, metres."""
        return np.array([self.baseline if camera in (1, 3) else 0.0, 0.0, 0.0])

    def scaled(self, *, height: int | None = None, width: int | None = None) -> CameraRig:
        """The rig at another resolution (``Pinhole.scaled`` semantics).

        Args:
          height, width: new size in pixels. With only one given, the other keeps the aspect
            ratio (rounded).

        Returns:
          A new rig with scaled intrinsics.
        """
        if height is None and width is None:
            return self
        if height is not None and (int(height) != height or height < 2):
            raise CameraParameterError(f"height must be an integer >= 2, got {height}")
        if width is not None and (int(width) != width or width < 2):
            raise CameraParameterError(f"width must be an integer >= 2, got {width}")
        if height is None:
            height = max(2, round(self.height * width / self.width))
        if width is None:
            width = max(2, round(self.width * height / self.height))
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self,
            height=int(height),
            width=int(width),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def camera(self):
        """The left camera as a :mod:`jaxvision3d.geometry.cameras` model (imports JAX)."""
        from jaxvision3d.geometry import cameras

        if self.is_pinhole:
            return cameras.Pinhole(self.fx, self.fy, self.cx, self.cy)
        return cameras.MeiUnified(
            self.fx, self.fy, self.cx, self.cy, self.xi, self.k1, self.k2, self.p1, self.p2
        )

    # --- rays ---------------------------------------------------------------------------
    def rays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Viewing rays of every pixel in the camera frame, in broadcastable pieces.

        For the pinhole the ray of pixel ``(u, v)`` is ``((u - cx) / fx, (v - cy) / fy, 1)``
        (not unit length: the ray parameter of a hit is its z-depth); it separates into
        ``dx (1, W)``, ``dy (H, 1)`` and ``dz (1, 1)``. For the fisheye the rays are unit
        vectors ``(H, W)`` each (ray parameter = distance) from ``MeiUnified.unproject``.

        Returns:
          ``(dx, dy, dz, valid)`` float64 arrays broadcasting to ``(H, W)`` and a ``(H, W)``
          bool mask of pixels with a ray.
        """
        H, W = self.height, self.width
        if self.is_pinhole:
            dx = ((np.arange(W, dtype=np.float64) - self.cx) / self.fx)[None, :]
            dy = ((np.arange(H, dtype=np.float64) - self.cy) / self.fy)[:, None]
            return dx, dy, np.ones((1, 1)), np.ones((H, W), dtype=bool)
        import jax
        import jax.numpy as jnp

        from jaxvision3d.geometry import cameras

        with jax.enable_x64(True):
            cam = cameras.MeiUnified(
                self.fx, self.fy, self.cx, self.cy, self.xi, self.k1, self.k2, self.p1, self.p2
            )
            grid = cameras.pixel_grid(H, W, dtype=jnp.float64)
            rays, valid = cam.unproject(grid)
            rays = np.asarray(rays, dtype=np.float64)
            valid = np.asarray(valid) & np.all(np.isfinite(rays), axis=-1)
        rays = np.where(valid[..., None], rays, np.array([0.0, 0.0, 1.0]))
        return rays[..., 0], rays[..., 1], rays[..., 2], valid


#: Native presets; scale them with :func:`camera_preset` / :meth:`CameraRig.scaled`.
PRESETS: dict[str, CameraRig] = {
    "kitti": CameraRig("kitti", 375, 1242, 721.5377, 721.5377, 609.5593, 172.854, 0.54, 1.65),
    "nuscenes_front": CameraRig(
        "nuscenes_front", 900, 1600, 1266.417, 1266.417, 816.267, 491.507, 0.54, 1.51
    ),
    "wide": CameraRig("wide", 720, 1280, 560.0, 560.0, 639.5, 330.0, 0.54, 1.5),
    "kitti360_fisheye": CameraRig(
        "kitti360_fisheye",
        1400,
        1400,
        1336.0,
        1335.8,
        716.0,
        705.7,
        0.54,
        1.55,
        model="mei",
        xi=2.2134,
        k1=0.01657,
        k2=1.6797,
    ),
}


def camera_preset(name: str, *, height: int | None = None, width: int | None = None) -> CameraRig:
    """A preset rig, optionally scaled to ``height x width`` pixels.

    Args:
      name: one of :data:`PRESETS` (``kitti``, ``nuscenes_front``, ``wide``,
        ``kitti360_fisheye``).
      height, width: output size; see :meth:`CameraRig.scaled`.

    Raises:
      CameraParameterError: unknown preset or a bad size.
    """
    if name not in PRESETS:
        raise CameraParameterError(
            f"unknown camera preset {name!r}; choose one of {sorted(PRESETS)}"
        )
    return PRESETS[name].scaled(height=height, width=width)
