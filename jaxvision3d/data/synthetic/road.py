"""A smoothly curving road: centreline, cross-section and the road coordinates of ground points.

World frame: KITTI camera axes (x right, y down, z forward), metres; the ground is the plane
``y = mount_height``, so the road lives in the ``(x, z)`` plane. The centreline is sampled every
``step`` metres of arc length ``s``; its heading ``psi`` is the angle of the tangent
``(sin psi, cos psi)`` in ``(x, z)`` (``psi = 0``: along +z). The lateral coordinate ``d`` is
positive to the right of the direction of travel: ``point(s, d) = c(s) + d (cos psi, -sin psi)``.

Traffic drives on the right: lanes ``0 .. lanes - 1`` with centres ``d = (i + 0.5) lane_width``
carry traffic along +s, the mirrored lanes at ``d < 0`` along -s. Outwards from the driving lanes
each side has an optional bike lane, an optional parking strip, a kerb and a sidewalk; beyond is
the verge where buildings, walls, trees and parking lots stand.

:meth:`Road.sd` maps world points to ``(s, d)`` through a 2 m lookup grid (nearest centreline
sample by ``cv2.distanceTransformWithLabels``, then Newton steps on the curve, then bilinear
interpolation): exact for straight roads and within millimetres on the curves used here (radius
>= 60 m) for ``|d|`` up to tens of metres.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = ["Road", "RoadSide", "generate_road"]


@dataclasses.dataclass(frozen=True)
class RoadSide:
    """Cross-section of one side of the road (distances from the centreline, metres).

    Attributes:
      bike: width of the bike lane (0 = none).
      parking: width of the parking strip (0 = none).
      sidewalk: sidewalk width.
      kerb: kerb width (painted kerb stones; the ground stays flat).
    """

    bike: float
    parking: float
    sidewalk: float
    kerb: float = 0.25


class Road:
    """A road centreline with its lanes and a lookup from world points to road coordinates.

    Args:
      s: ``(N,)`` arc length of the samples, increasing, metres.
      x, z: ``(N,)`` sample positions in the world, metres.
      psi: ``(N,)`` headings (unwrapped), radians.
      lanes: driving lanes per direction.
      lane_width: metres.
      sides: cross-sections of the right (``d > 0``) and left (``d < 0``) sides.
      grid_resolution: metres per cell of the ``(s, d)`` lookup grid.
      grid_margin: metres of grid beyond the centreline's bounding box.
    """

    def __init__(
        self,
        s: np.ndarray,
        x: np.ndarray,
        z: np.ndarray,
        psi: np.ndarray,
        *,
        lanes: int,
        lane_width: float,
        sides: tuple[RoadSide, RoadSide],
        grid_resolution: float = 2.0,
        grid_margin: float = 70.0,
    ):
        self.s = np.asarray(s, np.float64)
        self.x = np.asarray(x, np.float64)
        self.z = np.asarray(z, np.float64)
        self.psi = np.asarray(psi, np.float64)
        self.lanes = int(lanes)
        self.lane_width = float(lane_width)
        self.sides = sides
        self.grid_resolution = float(grid_resolution)
        self.grid_margin = float(grid_margin)
        self._grid = None  # built on the first call of `sd`

    # --- cross-section ------------------------------------------------------------------
    @property
    def half_width(self) -> float:
        """|d| of the outer edge of the driving lanes."""
        return self.lanes * self.lane_width

    def bike_centre(self, side: int) -> float:
        """|d| of the bike-lane centre on side 0 (right) or 1 (left)."""
        return self.half_width + 0.5 * self.sides[side].bike

    def parking_centre(self, side: int) -> float:
        return self.half_width + self.sides[side].bike + 0.5 * self.sides[side].parking

    def kerb_start(self, side: int) -> float:
        """|d| where the kerb starts (the end of the carriageway)."""
        sd = self.sides[side]
        return self.half_width + sd.bike + sd.parking

    def sidewalk_start(self, side: int) -> float:
        return self.kerb_start(side) + self.sides[side].kerb

    def verge_start(self, side: int) -> float:
        """|d| where the sidewalk ends and the verge begins."""
        return self.sidewalk_start(side) + self.sides[side].sidewalk

    # --- geometry -----------------------------------------------------------------------
    def heading(self, s: np.ndarray) -> np.ndarray:
        """Heading ``psi(s)`` (radians), linearly interpolated; beyond the ends it is clamped."""
        return np.interp(s, self.s, self.psi)

    def point(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``(x, z)`` of road coordinates ``(s, d)`` (broadcasting), metres.

        Beyond the sampled range the road continues straight along its end tangent.
        """
        s = np.asarray(s, np.float64)
        d = np.asarray(d, np.float64)
        sc = np.clip(s, self.s[0], self.s[-1])
        psi = np.interp(sc, self.s, self.psi)
        extra = s - sc
        x = np.interp(sc, self.s, self.x) + extra * np.sin(psi) + d * np.cos(psi)
        z = np.interp(sc, self.s, self.z) + extra * np.cos(psi) - d * np.sin(psi)
        return x, z

    def ry(self, s: np.ndarray) -> np.ndarray:
        """KITTI yaw ``ry`` of an object heading along +s: ``psi - pi / 2``."""
        return self.heading(s) - 0.5 * np.pi

    def transformed(self, yaw: float, tx: float, tz: float) -> Road:
        """The road in a frame whose origin sits at ``(tx, tz)`` with heading ``yaw`` here.

        Points map as ``p' = R_y(yaw)^T (p - t)``: pass an ego pose to express the road in the
        ego's frame.
        """
        c, s_ = np.cos(yaw), np.sin(yaw)
        dx, dz = self.x - tx, self.z - tz
        # R_y(yaw)^T = [[c, -s], [s, c]] acting on (x, z).
        x = c * dx - s_ * dz
        z = s_ * dx + c * dz
        return Road(
            self.s,
            x,
            z,
            self.psi - yaw,
            lanes=self.lanes,
            lane_width=self.lane_width,
            sides=self.sides,
            grid_resolution=self.grid_resolution,
            grid_margin=self.grid_margin,
        )

    # --- lookup grid --------------------------------------------------------------------
    def _build_grid(self) -> None:
        res, margin = self.grid_resolution, self.grid_margin
        x0 = self.x.min() - margin
        z0 = self.z.min() - margin
        nx = int(np.ceil((self.x.max() + margin - x0) / res)) + 2
        nz = int(np.ceil((self.z.max() + margin - z0) / res)) + 2
        ix = np.clip(np.round((self.x - x0) / res).astype(np.int64), 0, nx - 1)
        iz = np.clip(np.round((self.z - z0) / res).astype(np.int64), 0, nz - 1)
        src = np.ones((nz, nx), np.uint8)
        src[iz, ix] = 0
        _, labels = cv2.distanceTransformWithLabels(
            src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        label_to_sample = np.zeros(int(labels.max()) + 1, np.int64)
        label_to_sample[labels[iz, ix]] = np.arange(self.s.size)
        idx = label_to_sample[labels]
        gx = x0 + res * np.arange(nx)[None, :]
        gz = z0 + res * np.arange(nz)[:, None]
        # Foot point on the nearest sample, then Newton steps on the curve: the foot point s of
        # p satisfies (p - c(s)) . t(s) = 0, whose derivative is -(1 - kappa d).
        kappa = np.gradient(self.psi, self.s)
        s_ = self.s[idx].astype(np.float64)
        for _ in range(3):
            sc = np.clip(s_, self.s[0], self.s[-1])
            psi = np.interp(sc, self.s, self.psi)
            ex = gx - np.interp(sc, self.s, self.x)
            ez = gz - np.interp(sc, self.s, self.z)
            sp, cp = np.sin(psi), np.cos(psi)
            d_ = ex * cp - ez * sp
            slope = np.maximum(1.0 - np.interp(sc, self.s, kappa) * d_, 0.2)
            s_ = sc + (ex * sp + ez * cp) / slope
        s_ = np.clip(s_, self.s[0], self.s[-1]) + 0.0 * d_
        self._grid = (s_.astype(np.float32).ravel(), d_.astype(np.float32).ravel(), x0, z0, nx, nz)

    def sd(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates ``(s, d)`` of world points (any shape), float32 metres.

        Bilinear interpolation (in float32, no fixed-point coordinates) of a grid of exact road
        coordinates; outside the grid the values of its border are repeated (far from the road,
        where only the verge texture uses them).
        """
        if self._grid is None:
            self._build_grid()
        grid_s, grid_d, x0, z0, nx, nz = self._grid
        shape = np.shape(x)
        res = np.float32(1.0 / self.grid_resolution)
        gx = (np.asarray(x, np.float32).ravel() - np.float32(x0)) * res
        gz = (np.asarray(z, np.float32).ravel() - np.float32(z0)) * res
        np.clip(gx, 0, nx - 1.001, out=gx)
        np.clip(gz, 0, nz - 1.001, out=gz)
        i = gx.astype(np.intp)  # floor (non-negative)
        j = gz.astype(np.intp)
        fx = gx - i
        fz = gz - j
        k = j * nx + i
        out = []
        for g in (grid_s, grid_d):
            a, b = g.take(k), g.take(k + 1)
            c, d = g.take(k + nx), g.take(k + nx + 1)
            top = a + (b - a) * fx
            out.append((top + (c + (d - c) * fx - top) * fz).reshape(shape))
        return out[0], out[1]


def generate_road(
    rng: np.random.Generator,
    *,
    s_min: float,
    s_max: float,
    step: float = 0.5,
    straight_prob: float = 0.5,
    min_radius: float = 60.0,
    max_radius: float = 400.0,
) -> Road:
    """Samples a road with piecewise-constant, smoothed curvature, anchored at ``s = 0``.

    The centreline passes through the world origin at ``s = 0`` with heading 0 (along +z).

    Args:
      rng: numpy Generator.
      s_min, s_max: arc-length range, metres (``s_min < 0 < s_max``).
      step: sample spacing, metres.
      straight_prob: probability that a piece (40-150 m) is straight.
      min_radius, max_radius: range of the radius of curved pieces, metres.

    Returns:
      The road, with a random number of lanes, lane width and cross-sections.
    """
    s = np.arange(np.floor(s_min / step) * step, s_max + step, step)
    kappa = np.zeros_like(s)
    pos = s[0]
    while pos < s[-1]:
        length = rng.uniform(40.0, 150.0)
        if rng.random() >= straight_prob:
            k = rng.choice([-1.0, 1.0]) / rng.uniform(min_radius, max_radius)
            kappa[(s >= pos) & (s < pos + length)] = k
        pos += length
    win = max(1, int(round(25.0 / step)))
    kernel = np.ones(win) / win
    kappa = np.convolve(np.pad(kappa, (win, win), mode="edge"), kernel, mode="same")[win:-win]
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    x = np.concatenate([[0.0], np.cumsum(np.diff(s) * np.sin(0.5 * (psi[1:] + psi[:-1])))])
    z = np.concatenate([[0.0], np.cumsum(np.diff(s) * np.cos(0.5 * (psi[1:] + psi[:-1])))])
    i0 = int(np.argmin(np.abs(s)))
    x0, z0, p0 = x[i0], z[i0], psi[i0]
    lanes = int(rng.choice([1, 2, 2, 3], p=[0.35, 0.35, 0.2, 0.1]))
    lane_width = float(rng.uniform(3.1, 3.7))
    sides = []
    for _ in range(2):
        sides.append(
            RoadSide(
                bike=float(rng.choice([0.0, 1.5], p=[0.6, 0.4])),
                parking=float(rng.choice([0.0, 2.3], p=[0.35, 0.65])),
                sidewalk=float(rng.uniform(2.0, 4.5)),
            )
        )
    road = Road(s, x, z, psi, lanes=lanes, lane_width=lane_width, sides=tuple(sides))
    return road.transformed(p0, x0, z0) if (x0 or z0 or p0) else road
