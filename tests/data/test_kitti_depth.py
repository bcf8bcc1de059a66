"""The KITTI depth completion reader on a miniature layout written here (two drives, 2-3 frames,
32x96 images), and the GAC depth experiment's kitti preset building its datasets from it."""

from __future__ import annotations

import numpy as np
import pytest

from jaxvision3d import depth_unet, io
from jaxvision3d.data import kitti_depth
from jaxvision3d.errors import CalibrationError, FileFormatError

H, W = 32, 96
DATE = "2011_09_26"
DRIVES = {"train": {"2011_09_26_drive_0001_sync": 3, "2011_09_26_drive_0005_sync": 2}}
DRIVES["val"] = {"2011_09_26_drive_0002_sync": 2}


def _P(k: int) -> np.ndarray:
    return np.array([[70.0 + k, 0, 48, -3.5 * k], [0, 70.0 + k, 16, 0.1 * k], [0, 0, 1, 0.002 * k]])


def _fmt(a) -> str:
    return " ".join(f"{v:.6e}" for v in np.asarray(a, np.float64).ravel())


def _write_calib(date_dir):
    date_dir.mkdir(parents=True, exist_ok=True)
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for k in range(4):
        lines += [
            f"S_{k:02d}: 1.392000e+03 5.120000e+02",
            f"K_{k:02d}: {_fmt(_P(k)[:, :3])}",
            f"D_{k:02d}: 0 0 0 0 0",
            f"R_{k:02d}: {_fmt(np.eye(3))}",
            f"T_{k:02d}: 0 0 0",
            f"S_rect_{k:02d}: {W} {H}",
            f"R_rect_{k:02d}: {_fmt(np.eye(3))}",
            f"P_rect_{k:02d}: {_fmt(_P(k))}",
        ]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")


def _layout(tmp_path):
    """``(root, raw_root)`` of a miniature depth completion + raw layout, both cameras."""
    root, raw = tmp_path / "depth", tmp_path / "raw"
    rng = np.random.default_rng(0)
    for split, drives in DRIVES.items():
        for drive, n in drives.items():
            for cam in ("image_02", "image_03"):
                for f in range(5, 5 + n):
                    name = f"{f:010d}.png"
                    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                    io.write_image(raw / DATE / drive / cam / "data" / name, image)
                    depth = np.where(rng.random((H, W)) < 0.3, rng.uniform(1, 80, (H, W)), 0.0)
                    gt = root / "data_depth_annotated" / split / drive / "proj_depth"
                    io.write_depth_png(gt / "groundtruth" / cam / name, depth)
    _write_calib(raw / DATE)
    return root, raw


def _gt(root, split, drive, cam, frame):
    return (
        root / "data_depth_annotated" / split / drive / "proj_depth" / "groundtruth" / cam
    ) / f"{frame:010d}.png"


def test_samples_match_the_files_and_the_calibration(tmp_path):
    root, raw = _layout(tmp_path)
    ds = depth_unet.KittiDepthCompletion(root, raw, "train")
    assert len(ds) == 5 and ds.drives == sorted(DRIVES["train"])
    assert ds.ids[0] == "2011_09_26_drive_0001_sync_image_02_0000000005"
    s = ds[4]
    assert set(s) == {"image", "P2", "depth", "id"}  # the keys of DepthDataset's samples
    drive = "2011_09_26_drive_0005_sync"
    np.testing.assert_array_equal(
        s["image"], io.read_image(raw / DATE / drive / "image_02" / "data" / "0000000006.png")
    )
    np.testing.assert_array_equal(
        s["depth"], io.read_depth_png(_gt(root, "train", drive, "image_02", 6))
    )
    assert s["depth"].dtype == np.float32 and s["image"].dtype == np.uint8
    np.testing.assert_allclose(s["P2"], _P(2), rtol=1e-6)
    assert s["P2"].shape == (3, 4) and s["id"] == f"{drive}_image_02_0000000006"

    both = kitti_depth.KittiDepthCompletion(root, raw, "val", cameras=("image_02", "image_03"))
    assert len(both) == 4 and len(set(both.ids)) == 4
    right = [i for i, (_, cam, _) in enumerate(both.frames) if cam == "image_03"]
    s3 = both[right[0]]
    np.testing.assert_allclose(s3["P2"], _P(3), rtol=1e-6)  # image_03 is projected with P_rect_03
    drive = "2011_09_26_drive_0002_sync"
    np.testing.assert_array_equal(
        s3["image"], io.read_image(raw / DATE / drive / "image_03" / "data" / "0000000005.png")
    )
    one = kitti_depth.KittiDepthCompletion(
        root, raw, "train", drives=["2011_09_26_drive_0005_sync"]
    )
    assert len(one) == 2


def test_bad_inputs_raise_typed_errors_naming_the_file(tmp_path):
    root, raw = _layout(tmp_path)
    drive = "2011_09_26_drive_0001_sync"
    missing = raw / DATE / drive / "image_02" / "data" / "0000000006.png"
    missing.unlink()
    ds = kitti_depth.KittiDepthCompletion(root, raw, "train")
    with pytest.raises(FileFormatError, match="0000000006.png") as e:
        ds[1]
    assert e.value.path == str(missing)

    gt = _gt(root, "train", drive, "image_02", 7)
    io.write_depth_png(gt, np.ones((H, W - 8), np.float32))
    with pytest.raises(FileFormatError, match="0000000007.png") as e:
        ds[2]
    assert e.value.path == str(gt)

    calib = raw / DATE / "calib_cam_to_cam.txt"
    calib.unlink()
    with pytest.raises(CalibrationError, match="calib_cam_to_cam.txt") as e:
        kitti_depth.KittiDepthCompletion(root, raw, "train")
    assert e.value.path == str(calib)
    with pytest.raises(FileFormatError, match="data_depth_annotated"):
        kitti_depth.KittiDepthCompletion(tmp_path / "nothing", raw, "train")


def test_selection_cropped(tmp_path):
    folder = tmp_path / "val_selection_cropped"
    drive = "2011_09_26_drive_0002_sync"
    image = np.full((H, W, 3), 7, np.uint8)
    io.write_image(folder / "image" / f"{drive}_image_0000000005_image_02.png", image)
    gt = folder / "groundtruth_depth" / f"{drive}_groundtruth_depth_0000000005_image_02.png"
    io.write_depth_png(gt, np.full((H, W), 12.5, np.float32))
    (folder / "intrinsics").mkdir()
    k = folder / "intrinsics" / f"{drive}_image_0000000005_image_02.txt"
    k.write_text("721.5 0 596.5 0 721.5 149.8 0 0 1\n")
    ds = depth_unet.KittiDepthSelection(folder)
    s = ds[0]
    assert set(s) == {"image", "P2", "depth", "id"} and len(ds) == 1
    np.testing.assert_array_equal(s["image"], image)
    np.testing.assert_array_equal(s["depth"], io.read_depth_png(gt))
    np.testing.assert_allclose(s["P2"], [[721.5, 0, 596.5, 0], [0, 721.5, 149.8, 0], [0, 0, 1, 0]])
    k.unlink()
    with pytest.raises(CalibrationError, match=k.name):
        ds[0]


def test_gac_depth_kitti_preset_reads_the_layout(tmp_path):
    from experiments import gac_depth

    root, raw = _layout(tmp_path)
    config = gac_depth.get_config("kitti")
    assert config.data.kind == "kitti_depth_completion"
    config.data.root, config.data.raw_root = str(root), str(raw)
    train_set, val_set = gac_depth.make_datasets(config)
    assert isinstance(train_set, kitti_depth.KittiDepthCompletion) and train_set.split == "train"
    assert len(train_set) == 5 and len(val_set) == 2 and val_set.split == "val"
    s = train_set[0]
    assert s["image"].shape == (H, W, 3) and s["depth"].shape == (H, W)
    config.data.kind = "kitti_object"  # the object layout stays an option
    with pytest.raises(FileNotFoundError, match="object-layout"):
        gac_depth.make_datasets(config)
