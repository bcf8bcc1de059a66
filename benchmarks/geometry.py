"""Geometry speed: camera models against OpenCV, and one photometric warp with its gradient.

Run: ``python -m benchmarks.geometry [--points 1000000]`` (writes benchmarks/results/geometry.json).

* Projection and unprojection of N points per model, jitted, float32, against
  ``cv2.fisheye.projectPoints`` (Kannala-Brandt) and ``cv2.projectPoints`` (pinhole) on the same
  points in the same run. OpenCV has no batched Mei projection in the headless wheel.
* One full photometric warp (reproject + bilinear sample + SSIM/L1 loss) with its gradient with
  respect to depth at 192x640, jitted.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import time_fn, write_result  # noqa: E402
from jaxvision3d.geometry import cameras as C  # noqa: E402

KB = dict(fx=350.0, fy=352.0, cx=640.0, cy=480.0, k1=0.1, k2=0.01, k3=-0.005, k4=0.001)
MEI = dict(
    fx=1336.322,
    fy=1335.788,
    cx=716.943,
    cy=705.765,
    xi=2.2134,
    k1=0.0168,
    k2=1.6549,
    p1=4.2e-4,
    p2=4.2e-4,
)
PINHOLE = dict(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854)


def _points(n: int, rng) -> np.ndarray:
    pts = rng.normal(size=(n, 3)) * np.array([4.0, 1.5, 6.0]) + np.array([0.0, 0.5, 15.0])
    pts[:, 2] = np.abs(pts[:, 2]) + 0.5
    return pts


def bench_cameras(n: int) -> dict:
    rng = np.random.default_rng(0)
    pts64 = _points(n, rng)
    pts32 = jnp.asarray(pts64, jnp.float32)
    out: dict = {"points": n}
    cams = {
        "pinhole": C.Pinhole(**PINHOLE),
        "kannala_brandt": C.KannalaBrandt(**KB),
        "mei": C.MeiUnified(**MEI),
    }
    project = jax.jit(C.project)
    unproject = jax.jit(C.unproject)
    for name, cam in cams.items():
        pixels, _ = project(cam, pts32)
        t_proj = time_fn(lambda cam=cam: jax.block_until_ready(project(cam, pts32)))
        t_unproj = time_fn(lambda cam=cam, px=pixels: jax.block_until_ready(unproject(cam, px)))
        out[f"{name}_project_ms"] = 1e3 * t_proj["median_s"]
        out[f"{name}_unproject_ms"] = 1e3 * t_unproj["median_s"]

    K_kb = np.array([[KB["fx"], 0, KB["cx"]], [0, KB["fy"], KB["cy"]], [0, 0, 1]])
    D_kb = np.array([KB["k1"], KB["k2"], KB["k3"], KB["k4"]])
    rvec = tvec = np.zeros(3)
    pts_cv = pts64.reshape(-1, 1, 3)
    t_cv_kb = time_fn(lambda: cv2.fisheye.projectPoints(pts_cv, rvec, tvec, K_kb, D_kb), repeats=5)
    K_pin = np.array(
        [[PINHOLE["fx"], 0, PINHOLE["cx"]], [0, PINHOLE["fy"], PINHOLE["cy"]], [0, 0, 1]]
    )
    t_cv_pin = time_fn(lambda: cv2.projectPoints(pts_cv, rvec, tvec, K_pin, None), repeats=5)
    t_cv_undist = time_fn(
        lambda: cv2.fisheye.undistortPoints(
            np.asarray(project(cams["kannala_brandt"], pts32)[0], np.float64).reshape(-1, 1, 2),
            K_kb,
            D_kb,
        ),
        repeats=3,
    )
    out["cv2_fisheye_projectPoints_ms"] = 1e3 * t_cv_kb["median_s"]
    out["cv2_projectPoints_ms"] = 1e3 * t_cv_pin["median_s"]
    out["cv2_fisheye_undistortPoints_ms"] = 1e3 * t_cv_undist["median_s"]
    out["kb_project_speedup_vs_cv2"] = (
        out["cv2_fisheye_projectPoints_ms"] / out["kannala_brandt_project_ms"]
    )
    out["pinhole_project_speedup_vs_cv2"] = out["cv2_projectPoints_ms"] / out["pinhole_project_ms"]
    out["kb_unproject_speedup_vs_cv2"] = (
        out["cv2_fisheye_undistortPoints_ms"] / out["kannala_brandt_unproject_ms"]
    )
    return out


def bench_warp(height: int = 192, width: int = 640) -> dict:
    from jaxvision3d.geometry import warp

    rng = np.random.default_rng(1)
    cam = C.Pinhole(**PINHOLE).scaled(width / 1242, height / 375)
    image_src = jnp.asarray(rng.uniform(size=(height, width, 3)), jnp.float32)
    image_tgt = jnp.asarray(rng.uniform(size=(height, width, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(5, 50, size=(height, width)), jnp.float32)
    # The source camera 0.9 m behind the target (a forward-driving sequence).
    T_src_tgt = jnp.asarray(
        np.array([[1, 0, 0, 0.0], [0, 1, 0, 0], [0, 0, 1, 0.9], [0, 0, 0, 1]]), jnp.float32
    )

    def loss(d):
        warped, valid = warp.warp_image(image_src, cam, cam, d, T_src_tgt)
        err = warp.photometric_error(warped, image_tgt)
        return jnp.sum(jnp.where(valid, err, 0.0)) / jnp.maximum(jnp.sum(valid), 1)

    step = jax.jit(jax.value_and_grad(loss))
    t = time_fn(lambda: jax.block_until_ready(step(depth)), repeats=7)
    return {"warp_shape": [height, width], "warp_ssim_loss_and_grad_ms": 1e3 * t["median_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=1_000_000)
    args = parser.parse_args()
    result = bench_cameras(args.points)
    result.update(bench_warp())
    path = write_result("geometry", result)
    for k, v in result.items():
        print(f"{k:40s} {v:.3f}" if isinstance(v, float) else f"{k:40s} {v}")
    print("wrote", path)


if __name__ == "__main__":
    main()
