"""Geometry demo: the differentiable geometry core on real KITTI and KITTI-360 frames.

Thesis chapters 2 and 5 build on this geometry (3D boxes and ground priors for GAC; fisheye cameras,
reprojection and photometric warping for FSNet). The demo runs each piece on real sensor data from
the project's shared folder and writes figures and a ``metrics.json``:

* KITTI object frames: LiDAR projected with the pinhole camera of ``P2`` and the labelled 3D boxes
  drawn; the 2D rectangle of each projected 3D box against its labelled 2D box (mean IoU).
* KITTI-360 fisheye: a grid of rays projected with the Mei model; its LiDAR depth (radial distance)
  unprojected to 3D and reprojected (round-trip error).
* KITTI odometry 02: frame t+1 warped into frame t with stereo depth (OpenCV SGBM) and the
  ground-truth pose; the photometric error against a zero-motion pose.

Command::

    python -m experiments.geometry_demo --config=experiments/geometry_demo.py:demo \\
        --workdir=runs/geometry_demo

Expected (about 20 s on 2 CPU cores): box-projection mean IoU 0.965 over the 4 labelled frames, Mei
round-trip error below 1e-6 px, photometric error with the true pose about half of the error with
a zero pose (0.10 vs 0.19 at half resolution).
"""

from __future__ import annotations

import json
import pathlib
import time

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from experiments import common
from jaxvision3d import io, viz
from jaxvision3d.data import kitti, kitti_odometry
from jaxvision3d.geometry import boxes3d, cameras, iou, warp

DEFAULT_DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """Presets: ``smoke`` (one frame, quarter resolution warp), ``demo`` (everything)."""
    preset = arg or "demo"
    if preset not in ("smoke", "demo"):
        raise ValueError(f"unknown preset {preset!r}; expected 'smoke' or 'demo'")
    c = ml_collections.ConfigDict()
    c.preset = preset
    c.data_dir = str(DEFAULT_DATA)
    c.kitti_frames = ["000000"] if preset == "smoke" else ["000000", "000001", "000002", "000008"]
    c.warp_downscale = 4 if preset == "smoke" else 2
    c.odometry_frame = 1
    return c


def kitti_boxes(data: pathlib.Path, frames, figures: pathlib.Path) -> dict:
    """Project LiDAR and labelled boxes; IoU of projected 3D boxes with the labelled 2D boxes."""
    root = data / "kitti_object" / "training"
    ious = []
    for frame in frames:
        calib = kitti.read_calib_file(root / "calib" / f"{frame}.txt")
        labels = kitti.read_label_file(root / "label_2" / f"{frame}.txt")
        image = io.read_image(root / "image_2" / f"{frame}.png")
        h, w = image.shape[:2]
        keep = labels.name != "DontCare"
        boxes = np.concatenate([labels.location, labels.dimensions, labels.rotation_y[:, None]], 1)[
            keep
        ]
        if len(boxes):
            proj, valid = boxes3d.project_box(calib.P2, boxes, image_size=(h, w))
            pair = np.asarray(iou.iou_2d_pairs(np.asarray(proj), labels.bbox[keep]))
            ious.extend(pair[np.asarray(valid)].tolist())
        velo_path = root / "velodyne" / f"{frame}.bin"
        if velo_path.exists():
            velo = kitti.read_velodyne(velo_path)[:, :3]
            pts = (calib.T_rect_velo @ np.c_[velo, np.ones(len(velo))].T).T[:, :3]
            cam = cameras.Pinhole.from_P(calib.P2)
            pix, ok = cam.project(pts + np.asarray(cameras.translation_from_P(calib.P2)))
            ok = np.asarray(ok & cameras.in_image(pix, h, w))
            colors = viz.colorize_depth(pts[ok, 2][None], max_depth=60.0)[0]
            for (u, v), c in zip(np.round(np.asarray(pix)[ok]).astype(int), colors, strict=True):
                cv2.circle(image, (int(u), int(v)), 1, tuple(int(x) for x in c), -1)
            io.write_image(figures / f"kitti_{frame}_bev.png", viz.bev_image(pts[ok], [boxes]))
        drawn = viz.draw_boxes3d(image, calib.P2, boxes, labels=list(labels.name[keep]))
        io.write_image(figures / f"kitti_{frame}_boxes.png", drawn)
    return {"kitti/box_projection_mean_iou": float(np.mean(ious)), "kitti/num_boxes": len(ious)}


def fisheye(data: pathlib.Path, figures: pathlib.Path) -> dict:
    """Mei model on the KITTI-360 frame: ray grid figure and LiDAR round trip."""
    folder = data / "kitti360_fisheye"
    p = json.loads((folder / "kitti360_sample.json").read_text())["cam_params"]
    image = io.read_image(folder / "kitti360_rgb.png")
    lines = []
    for lon in np.radians(np.arange(-180, 180, 15)):
        th = np.radians(np.linspace(0, 120, 300))
        lines.append(np.stack([np.sin(th) * np.cos(lon), np.sin(th) * np.sin(lon), np.cos(th)], 1))
    for lat in np.radians(np.arange(15, 121, 15)):
        ph = np.linspace(-np.pi, np.pi, 300)
        lines.append(
            np.stack(
                [np.sin(lat) * np.cos(ph), np.sin(lat) * np.sin(ph), np.full(300, np.cos(lat))], 1
            )
        )
    depth = io.read_depth_png(folder / "kitti360_depth.png")
    v, u = np.nonzero(depth > 0)
    with jax.enable_x64(True):
        cam = cameras.MeiUnified(
            p["fx"], p["fy"], p["cx"], p["cy"], p["xi"], p["k1"], p["k2"], p["p1"], p["p2"]
        )
        projected = [cam.project(line) for line in lines]
        pix = np.stack([u, v], 1).astype(np.float64)
        pts, ok = cam.backproject(pix, depth[v, u], depth_type="radial")
        back, ok2 = cam.project(pts)
        ok = np.asarray(ok & ok2)
        err = np.linalg.norm(np.asarray(back) - pix, axis=1)[ok]
    grid = viz.draw_polylines(
        image,
        [np.asarray(q) for q, _ in projected],
        valid=[np.asarray(m) for _, m in projected],
        color=(255, 255, 0),
        thickness=2,
    )
    io.write_image(figures / "kitti360_fisheye_rays.png", grid)
    io.write_image(figures / "kitti360_fisheye_lidar_bev.png", viz.bev_image(np.asarray(pts)[ok]))
    return {
        "kitti360/lidar_pixels": int(len(pix)),
        "kitti360/valid_rays_fraction": float(ok.mean()),
        "kitti360/roundtrip_max_px": float(err.max()),
    }


def photometric(data: pathlib.Path, frame: int, downscale: int, figures: pathlib.Path) -> dict:
    """Warp frame t+1 into t with SGBM stereo depth and the ground-truth vs a zero pose."""
    seq = kitti_odometry.KittiOdometrySequence(
        data / "kitti_odometry", "02", frame_offsets=(1,), stereo=True
    )
    sample = seq[list(seq.frames).index(frame)]
    left, right, nxt = (sample["image"][k] for k in ("cur", "stereo", "next"))
    size = (left.shape[1] // downscale, left.shape[0] // downscale)
    left, right, nxt = (
        cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in (left, right, nxt)
    )
    cam = cameras.Pinhole.from_K(sample["K"]).scaled(1 / downscale)
    baseline = float(np.linalg.norm(sample["T_src_tgt"]["stereo"][:3, 3]))
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=64 if downscale > 2 else 96,
        blockSize=5,
        P1=8 * 25,
        P2=32 * 25,
        uniquenessRatio=10,
    )
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right)]
    disp = sgbm.compute(*gray).astype(np.float32) / 16.0
    depth = np.where(disp > 1.0, float(cam.fx) * baseline / np.maximum(disp, 1e-3), 0.0)
    target = jnp.asarray(left, jnp.float32) / 255.0
    source = jnp.asarray(nxt, jnp.float32) / 255.0
    results, maps = {}, []
    for name, T in [("true_pose", sample["T_src_tgt"]["next"]), ("zero_pose", np.eye(4))]:
        warped, valid = warp.warp_image(
            source, cam, cam, jnp.asarray(depth, jnp.float32), jnp.asarray(T, jnp.float32)
        )
        err = warp.photometric_error(warped, target)
        valid = np.asarray(valid) & (depth > 0)
        results[f"odometry/photometric_error_{name}"] = float(np.asarray(err)[valid].mean())
        maps.append(np.where(valid, np.asarray(err), 0.0))
    panel = [left, viz.colorize_depth(depth, max_depth=60.0)]
    panel += [
        cv2.applyColorMap((np.clip(m / 0.5, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[
            ..., ::-1
        ]
        for m in maps
    ]
    io.write_image(figures / "odometry_warp_error.png", np.concatenate(panel, 0))
    return results


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
    """Run the demo; returns (and writes to ``metrics.json``) the measured numbers."""
    dirs = common.workdir_layout(workdir)
    common.write_config(config, workdir)
    data = pathlib.Path(config.data_dir)
    if not data.is_dir():
        raise FileNotFoundError(
            f"real data folder {data} not found; pass --config.data_dir=<shared>/data"
        )
    t0 = time.perf_counter()
    metrics = {}
    metrics.update(kitti_boxes(data, list(config.kitti_frames), dirs["figures"]))
    metrics.update(fisheye(data, dirs["figures"]))
    metrics.update(photometric(data, config.odometry_frame, config.warp_downscale, dirs["figures"]))
    metrics["wall_s"] = time.perf_counter() - t0
    common.write_metrics(metrics, workdir)
    return metrics


if __name__ == "__main__":
    common.main(__file__, train_and_evaluate)
