"""Speed of the KITTI object evaluation on a synthetic val-sized set (3769 frames).

The set is seeded and procedural: about 4.5 objects per frame (Car, Pedestrian, Cyclist, Van,
DontCare) placed in front of a KITTI camera (P2 of the object benchmark), 2D boxes projected from
the 3D boxes, random occlusion / truncation levels; detections are the GT with localisation,
size and heading noise, misses, duplicates and false positives, scored with a noisy confidence.
``evaluate`` runs end to end (3 classes, bbox / BEV / 3D / AOS, both overlap sets, AP11 and
AP40): one cold call (including jit compilation of the IoU kernels), then the median of 3 warm
calls.

    python benchmarks/kitti_eval.py [--frames 3769] [--out benchmarks/results/kitti_eval.json]

Target: <= 15 s warm on 2 CPU cores (the official C++ evaluator takes about 7 s for AP11 only).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from jaxvision3d.data.kitti import KittiObjects  # noqa: E402

P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)
IMAGE_W, IMAGE_H = 1242.0, 375.0
# class: (probability, mean h w l, std h w l)
CLASSES = {
    "Car": (0.50, (1.53, 1.63, 3.88), (0.14, 0.10, 0.43)),
    "Pedestrian": (0.14, (1.76, 0.66, 0.84), (0.11, 0.14, 0.23)),
    "Cyclist": (0.08, (1.74, 0.60, 1.76), (0.09, 0.12, 0.18)),
    "Van": (0.08, (2.21, 1.90, 5.08), (0.32, 0.14, 0.65)),
    "DontCare": (0.20, None, None),
}


def _corners(loc, dims, ry):
    """(N, 8, 3) corners of KITTI boxes (bottom centre loc, dims h w l)."""
    h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    x = np.concatenate([l, l, -l, -l, l, l, -l, -l], 1) / 2
    y = np.concatenate([0 * h] * 4 + [-h] * 4, 1)
    z = np.concatenate([w, -w, -w, w, w, -w, -w, w], 1) / 2
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    xr = c * x + s * z + loc[:, 0:1]
    zr = -s * x + c * z + loc[:, 2:3]
    return np.stack([xr, y + loc[:, 1:2], zr], -1)


def _project_boxes(loc, dims, ry):
    """2D boxes of the projected 3D boxes, clipped to the image, and the truncation ratio."""
    pts = _corners(loc, dims, ry)
    hom = np.concatenate([pts, np.ones(pts.shape[:2] + (1,))], -1) @ P2.T
    uv = hom[..., :2] / np.maximum(hom[..., 2:3], 0.1)
    raw = np.concatenate([uv.min(1), uv.max(1)], 1)
    clipped = raw.copy()
    clipped[:, [0, 2]] = np.clip(raw[:, [0, 2]], 0, IMAGE_W - 1)
    clipped[:, [1, 3]] = np.clip(raw[:, [1, 3]], 0, IMAGE_H - 1)
    area = np.maximum((raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1]), 1e-6)
    inside = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    return clipped, np.clip(1 - inside / area, 0, 1)


def _frame(rng: np.random.Generator):
    n = int(rng.poisson(4.5))
    names = rng.choice(list(CLASSES), size=n, p=[v[0] for v in CLASSES.values()])
    gt_rows, dt_rows = [], []
    real = [k for k in names if k != "DontCare"]
    m = len(real)
    if m:
        mean = np.array([CLASSES[k][1] for k in real])
        std = np.array([CLASSES[k][2] for k in real])
        dims = np.abs(mean + std * rng.standard_normal((m, 3)))
        z = rng.uniform(5, 60, m)
        x = rng.uniform(-0.6, 0.6, m) * z * 0.9
        y = 1.7 + rng.normal(0, 0.1, m)
        loc = np.stack([x, y, z], 1)
        ry = rng.uniform(-np.pi, np.pi, m)
        bbox, trunc = _project_boxes(loc, dims, ry)
        alpha = ry - np.arctan2(x, z)
        alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
        occ = rng.choice(4, size=m, p=[0.55, 0.25, 0.15, 0.05])
        for i, k in enumerate(real):
            gt_rows.append((k, trunc[i], occ[i], alpha[i], bbox[i], dims[i], loc[i], ry[i]))
            if rng.random() < 0.15:  # miss
                continue
            for dup in range(1 + (rng.random() < 0.1)):
                sigma = 0.02 + 0.01 * z[i] / 10
                dloc = loc[i] + rng.normal(0, sigma, 3) * np.array([1, 0.3, 3])
                ddims = dims[i] * np.exp(rng.normal(0, 0.06, 3))
                dry = ry[i] + rng.normal(0, 0.15) + (np.pi if rng.random() < 0.05 else 0)
                dbox, _ = _project_boxes(dloc[None], ddims[None], np.array([dry]))
                dalpha = dry - np.arctan2(dloc[0], dloc[2])
                quality = np.exp(-np.abs(dloc[2] - z[i]) / 2)
                score = float(np.clip(0.5 * quality + 0.5 * rng.random() - 0.2 * dup, 0.01, 1))
                dname = k if rng.random() > 0.05 else rng.choice(["Car", "Pedestrian", "Cyclist"])
                dt_rows.append((dname, dalpha, dbox[0], ddims, dloc, dry, score))
    for _ in range(int(rng.poisson(1.0))):  # false positives
        k = rng.choice(["Car", "Pedestrian", "Cyclist"], p=[0.6, 0.25, 0.15])
        mean, std = np.array(CLASSES[k][1]), np.array(CLASSES[k][2])
        ddims = np.abs(mean + std * rng.standard_normal(3))
        zz = rng.uniform(5, 60)
        dloc = np.array([rng.uniform(-0.5, 0.5) * zz, 1.7, zz])
        dry = rng.uniform(-np.pi, np.pi)
        dbox, _ = _project_boxes(dloc[None], ddims[None], np.array([dry]))
        dt_rows.append(
            (
                k,
                dry - np.arctan2(dloc[0], dloc[2]),
                dbox[0],
                ddims,
                dloc,
                dry,
                float(rng.uniform(0.01, 0.6)),
            )
        )
    for k in names:
        if k == "DontCare":
            x1, y1 = rng.uniform(0, 1100), rng.uniform(140, 220)
            box = np.array([x1, y1, x1 + rng.uniform(10, 120), y1 + rng.uniform(8, 40)])
            gt_rows.append(("DontCare", -1, -1, -10, box, -np.ones(3), -1000 * np.ones(3), -10))
    gt = KittiObjects.from_arrays(
        name=[r[0] for r in gt_rows],
        truncated=np.round([r[1] for r in gt_rows], 2),
        occluded=[r[2] for r in gt_rows],
        alpha=np.round([r[3] for r in gt_rows], 2),
        bbox=np.round(np.array([r[4] for r in gt_rows]).reshape(-1, 4), 2),
        dimensions=np.round(np.array([r[5] for r in gt_rows]).reshape(-1, 3), 2),
        location=np.round(np.array([r[6] for r in gt_rows]).reshape(-1, 3), 2),
        rotation_y=np.round([r[7] for r in gt_rows], 2),
    )
    dt = KittiObjects.from_arrays(
        name=[r[0] for r in dt_rows],
        alpha=np.round([r[1] for r in dt_rows], 2),
        bbox=np.round(np.array([r[2] for r in dt_rows]).reshape(-1, 4), 2),
        dimensions=np.round(np.array([r[3] for r in dt_rows]).reshape(-1, 3), 2),
        location=np.round(np.array([r[4] for r in dt_rows]).reshape(-1, 3), 2),
        rotation_y=np.round([r[5] for r in dt_rows], 2),
        score=np.round([r[6] for r in dt_rows], 4),
    )
    return gt, dt


def make_synthetic(n_frames: int = 3769, seed: int = 0):
    """Seeded synthetic (gt_frames, det_frames) in KITTI layout (see the module docstring)."""
    rng = np.random.default_rng(seed)
    gts, dts = [], []
    for _ in range(n_frames):
        g, d = _frame(rng)
        gts.append(g)
        dts.append(d)
    return gts, dts


def _versions() -> dict:
    import jax

    out = {"python": platform.python_version(), "numpy": np.__version__, "jax": jax.__version__}
    try:
        import scipy

        out["scipy"] = scipy.__version__
    except ImportError:  # pragma: no cover
        pass
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=3769)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "kitti_eval.json"))
    args = parser.parse_args(argv)

    from jaxvision3d.eval.kitti_object import evaluate

    t0 = time.perf_counter()
    gts, dts = make_synthetic(args.frames, args.seed)
    gen_s = time.perf_counter() - t0
    n_gt = sum(len(g) for g in gts)
    n_dt = sum(len(d) for d in dts)

    t0 = time.perf_counter()
    result = evaluate(gts, dts)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        again = evaluate(gts, dts)
        warm.append(time.perf_counter() - t0)
    assert again == result
    report = {
        "command": " ".join(["python benchmarks/kitti_eval.py", *(argv or sys.argv[1:])]),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
        },
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
        "frames": args.frames,
        "gt_objects": n_gt,
        "gt_objects_per_frame": round(n_gt / max(args.frames, 1), 3),
        "detections": n_dt,
        "what": "evaluate(): Car/Pedestrian/Cyclist x bbox/bev/3d/aos x easy/moderate/hard x "
        "strict+loose overlaps x AP11+AP40",
        "wall_s_warm": round(statistics.median(warm), 3),
        "wall_s_warm_all": [round(w, 3) for w in warm],
        "wall_s_cold": round(cold, 3),
        "generate_s": round(gen_s, 3),
        "target_s": 15,
        "sample_metrics": {
            k: round(result[k], 4)
            for k in (
                "Car/3d/moderate/AP40@0.7",
                "Car/bev/moderate/AP40@0.7",
                "Car/bbox/moderate/AP11@0.7",
                "Pedestrian/3d/moderate/AP40@0.5",
                "Cyclist/3d/moderate/AP40@0.5",
            )
        },
    }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
