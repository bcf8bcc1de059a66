"""The geometry demo's smoke preset runs end to end on the real shared frames."""

from __future__ import annotations

import json

from experiments import geometry_demo


def test_geometry_demo_smoke(tmp_path, data_dir):
    config = geometry_demo.get_config("smoke")
    config.data_dir = str(data_dir)
    metrics = geometry_demo.train_and_evaluate(config, str(tmp_path))
    assert metrics["kitti/box_projection_mean_iou"] > 0.85
    assert metrics["kitti360/roundtrip_max_px"] < 1e-6
    assert (
        metrics["odometry/photometric_error_true_pose"]
        < 0.8 * metrics["odometry/photometric_error_zero_pose"]
    )
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    for name in ("kitti_000000_boxes.png", "kitti360_fisheye_rays.png", "odometry_warp_error.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 1000
