"""Quality and speed of the OpenCV disparity targets (YOLOStereo3D's auxiliary supervision).

Run: ``python -m benchmarks.stereo_targets`` (writes benchmarks/results/stereo_targets.json).

* Middlebury pairs in ``../shared/data/stereo_gt`` (PROVENANCE.md section c): motorcycle 2014
  (741 x 500, GT npz in px, ``inf`` invalid) and aloe 2006 (1282 x 1110, uint8 GT, 0 unknown),
  for ``StereoBM(192, 25)`` (the reference) and ``StereoSGBM(192, 5, 3-way)``: mean end-point
  error and bad-3px fraction over pixels where GT and estimate are both valid, plus the density
  (scored / valid GT pixels) and the wall time.
* A KITTI object stereo pair (``kitti_stereo_pair``) preprocessed as YOLOStereo3D (CropTop 100,
  Resize 288 x 1280): BM/SGBM against the sparse LiDAR disparity ``u(P2) - u(P3)`` at full and
  at 1/4 resolution (4 x 4 max-reduce, full-resolution pixel units), and the per-pair time of a
  target as the loader pays it.
"""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

from benchmarks.common import time_fn, write_result  # noqa: E402
from jaxvision3d.data import kitti  # noqa: E402
from jaxvision3d.data import stereo_targets as S  # noqa: E402
from jaxvision3d.data import transforms as T  # noqa: E402
from jaxvision3d.data.loader import read_image  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"
MATCHERS = {
    "bm": dict(method="bm", num_disparities=192, block_size=25),
    "sgbm": dict(method="sgbm", num_disparities=192, block_size=5, sgbm_mode="3way"),
}


def middlebury_pairs() -> dict:
    d = DATA / "stereo_gt"
    return {
        "motorcycle": (
            d / "middlebury2014_motorcycle" / "motorcycle_left.png",
            d / "middlebury2014_motorcycle" / "motorcycle_right.png",
            d / "middlebury2014_motorcycle" / "motorcycle_disp.npz",
        ),
        "aloe": (
            d / "middlebury2006_aloe" / "aloeL.jpg",
            d / "middlebury2006_aloe" / "aloeR.jpg",
            d / "middlebury2006_aloe" / "aloeGT.png",
        ),
    }


def kitti_lidar_pair(height: int = 288, width: int = 1280) -> tuple:
    """The preprocessed KITTI pair and its sparse LiDAR disparity (preprocessed pixels)."""
    d = DATA / "kitti_stereo_pair"
    calib = kitti.read_calib_file(d / "calib.txt")
    sample = {
        "image": read_image(d / "left.png"),
        "image_right": read_image(d / "right.png"),
        "P2": calib.P2,
        "P3": calib.P3,
    }
    out = T.Compose([T.CropTop(top=100), T.Resize(height=height, width=width)])(sample)
    pts = kitti.read_velodyne(d / "lidar.bin")[:, :3]
    rect = (calib.T_rect_velo @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    rect = rect[rect[:, 2] > 1.0]
    h2 = rect @ out["P2"][:, :3].T + out["P2"][:, 3]
    h3 = rect @ out["P3"][:, :3].T + out["P3"][:, 3]
    u2, v2 = h2[:, 0] / h2[:, 2], h2[:, 1] / h2[:, 2]
    disp = u2 - h3[:, 0] / h3[:, 2]
    ui, vi = np.rint(u2).astype(int), np.rint(v2).astype(int)
    ok = (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height)
    gt = np.full((height, width), np.inf, np.float32)
    order = np.argsort(-rect[ok, 2])  # nearest point wins
    gt[vi[ok][order], ui[ok][order]] = disp[ok][order]
    return out["image"], out["image_right"], gt


def bench_middlebury() -> dict:
    out = {}
    for name, (lp, rp, gp) in middlebury_pairs().items():
        left, right = read_image(lp), read_image(rp)
        gt, valid = S.read_gt_disparity(gp)
        res = {"shape": list(left.shape[:2]), "gt_valid_fraction": float(valid.mean())}
        for mname, params in MATCHERS.items():
            est = S.compute_disparity(left, right, **params)
            m = S.disparity_metrics(est, gt, gt_valid=valid, bad_threshold=3.0)
            t = time_fn(
                lambda p=params, a=left, b=right: S.compute_disparity(a, b, **p),
                repeats=3,
                warmup=1,
            )
            res[mname] = {
                "epe_px": m["epe"],
                "bad3": m["bad"],
                "density": m["density"],
                "time_ms": 1e3 * t["median_s"],
            }
        out[name] = res
    return out


def bench_kitti() -> dict:
    left, right, gt = kitti_lidar_pair()
    valid = np.isfinite(gt)
    res = {"shape": list(left.shape[:2]), "lidar_pixels": int(valid.sum())}
    for mname, params in MATCHERS.items():
        est = S.compute_disparity(left, right, **params)
        full = S.disparity_metrics(est, np.where(valid, gt, 0), gt_valid=valid)
        # 1/4 resolution: the max-reduced target against the max-reduced LiDAR disparity.
        gt4 = S.max_reduce(np.where(valid, gt, 0), 4)
        quarter = S.disparity_metrics(S.max_reduce(est, 4), gt4, gt_valid=gt4 > 0)
        t = time_fn(lambda p=params: S.disparity_target(left, right, reduce=4, **p), repeats=5)
        res[mname] = {
            "full_res": {"epe_px": full["epe"], "bad3": full["bad"], "density": full["density"]},
            "quarter_res": {
                "epe_px": quarter["epe"],
                "bad3": quarter["bad"],
                "density": quarter["density"],
            },
            "target_time_ms": 1e3 * t["median_s"],
        }
    return res


def main() -> None:
    result = {
        "matchers": MATCHERS,
        "middlebury": bench_middlebury(),
        "kitti_lidar_288x1280": bench_kitti(),
    }
    path = write_result("stereo_targets", result)
    import json

    print(json.dumps({k: result[k] for k in ("middlebury", "kitti_lidar_288x1280")}, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    main()
