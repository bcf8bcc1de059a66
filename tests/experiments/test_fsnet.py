"""The FSNet experiment: pipeline geometry, the smoke preset end to end, stages and resuming."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import fsnet
from jaxvision3d import fsnet as fsnet_lib
from jaxvision3d import io
from jaxvision3d.data import loader as loader_lib
from jaxvision3d.data import transforms as T
from jaxvision3d.depth import photometric
from jaxvision3d.errors import Jaxvision3dError


@pytest.fixture(scope="module")
def smoke_config(tmp_path_factory):
    config = fsnet.get_config("smoke")
    config.data.cache_dir = str(tmp_path_factory.mktemp("fsnet_data"))
    return config


def _with_gt(config, dataset, i):
    sample = dataset[i]
    s, j = dataset.index[i]
    seq = dataset.sequences[s]
    frame = int(seq.frames[j])
    gt = io.read_depth_png(seq.sequence_dir / "depth_2" / f"{frame:06d}.png")
    sample["depth"] = np.where(gt > 0, gt, 300.0)  # the sky is far away
    return sample


@pytest.mark.parametrize("mirror", [False, True])
def test_ground_truth_depth_minimises_the_photometric_loss(smoke_config, mirror):
    """Through the whole data pipeline (reader, poses, transforms incl. the pose-flipping mirror,
    batching) the true depth explains the sources better than a wrongly scaled one."""
    config = smoke_config.copy_and_resolve_references()
    dataset = fsnet.train_dataset(config)
    steps = [T.ConvertToFloat()]
    if mirror:
        steps.append(fsnet_lib.RandomSequenceMirror(prob=1.0))
    steps += [T.KeepOriginal(), T.Normalize()]
    transform = T.Compose(steps)
    samples = [transform(_with_gt(config, dataset, i), np.random.default_rng(i)) for i in (0, 1)]
    batch = loader_lib.collate(samples, max_objects=0)
    dev = fsnet_lib.device_batch(batch)
    cam = fsnet_lib.batch_camera("pinhole", dev["K"], dev["dist"])

    def loss(scale):
        depth = jnp.asarray(batch["depth"], jnp.float32) * scale
        value, _ = photometric.photometric_loss(
            dev["target"],
            [dev["sources"][:, s] for s in range(dev["sources"].shape[1])],
            {"0": depth},
            cam,
            [dev["T_src_tgt"][:, s] for s in range(dev["T_src_tgt"].shape[1])],
            automask=False,
            smoothness_weight=0.0,
        )
        return float(value)

    true = loss(1.0)
    assert true < 0.8 * loss(0.7)
    assert true < 0.8 * loss(1.4)


def test_mirror_flips_the_mei_tangential_term():
    sample = {
        "image": np.zeros((4, 6, 3), np.float32),
        "K": np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]),
        "dist": np.array([1.5, 0.1, 0.2, 0.01, 0.02], np.float32),
    }
    out = fsnet_lib.RandomSequenceMirror(prob=1.0, model="mei")(sample, np.random.default_rng(0))
    np.testing.assert_allclose(out["dist"], [1.5, 0.1, 0.2, 0.01, -0.02])
    assert out["K"][0, 2] == pytest.approx(6 - 1 - 2.5)
    same = fsnet_lib.RandomSequenceMirror(prob=0.0, model="mei")(sample, np.random.default_rng(0))
    np.testing.assert_array_equal(same["dist"], sample["dist"])


def test_config_errors(smoke_config, tmp_path):
    config = smoke_config.copy_and_resolve_references()
    config.stage = "bogus"
    with pytest.raises(Jaxvision3dError, match="unknown stage"):
        fsnet.train_and_evaluate(config, str(tmp_path / "a"))
    config.stage = "eval"
    with pytest.raises(Jaxvision3dError, match="no student checkpoint"):
        fsnet.train_and_evaluate(config, str(tmp_path / "b"))
    with pytest.raises(ValueError, match="unknown preset"):
        fsnet.get_config("kitti")
    config = fsnet.get_config("kitti_raw")
    with pytest.raises(Jaxvision3dError, match="data.root"):
        fsnet.open_sequences(config, "train")


@pytest.mark.slow
def test_fsnet_smoke_teacher_student_eval_and_resume(smoke_config, tmp_path):
    config = smoke_config.copy_and_resolve_references()
    workdir = tmp_path / "run"
    metrics = fsnet.train_and_evaluate(config, str(workdir))
    for key in (
        "depth/abs_rel",
        "depth/abs_rel_median_scaled",
        "depth/median_ratio",
        "post_opt/abs_rel",
        "post_opt_2d_slic/abs_rel",
        "post_opt_lambda0_0/abs_rel",
        "post_opt_lambda2_0/abs_rel",
    ):
        assert np.isfinite(metrics[key]), key
    assert metrics["depth/num_images"] == 5
    assert metrics["eval/model"] == "student"
    assert list((workdir / "figures").glob("*_depth.png"))
    assert list((workdir / "figures").glob("*_bev.png"))
    for stage in ("teacher", "student"):
        steps = [json.loads(line)["step"] for line in (workdir / stage / "metrics.jsonl").open()]
        assert steps == [1, 2]
    student_log = (workdir / "student" / "metrics.jsonl").read_text()
    assert (
        "loss/distill" in student_log
        and "loss/distill" not in (workdir / "teacher" / "metrics.jsonl").read_text()
    )

    # One more student step resumes the student (the teacher is read from its checkpoint).
    config.stage = "student"
    config.train.student_steps = 3
    fsnet.train_and_evaluate(config, str(workdir))
    steps = [json.loads(line)["step"] for line in (workdir / "student" / "metrics.jsonl").open()]
    assert steps == [1, 2, 3]

    # Evaluating the teacher alone reads its checkpoint.
    config.stage = "eval"
    config.eval.model = "teacher"
    config.eval.post_opt = False
    teacher_metrics = fsnet.train_and_evaluate(config, str(workdir))
    assert teacher_metrics["eval/model"] == "teacher"
    assert "post_opt/abs_rel" not in teacher_metrics
    assert json.loads((workdir / "metrics.json").read_text())["eval/model"] == "teacher"


def test_motion_masks_are_cached_and_excluded_from_the_loss(smoke_config):
    config = smoke_config.copy_and_resolve_references()
    config.loss.motion_mask = True
    dataset = fsnet.train_dataset(config)
    sample = dataset[0]
    moving = sample["motion_mask"]
    assert moving.dtype == np.uint8 and moving.shape == sample["image"].shape[:2]
    sample["valid_mask"][:4] = 0  # e.g. an ego-vehicle mask
    transform = T.Compose([T.ConvertToFloat(), T.KeepOriginal(), T.Normalize()])
    dev = fsnet_lib.device_batch(loader_lib.collate([transform(sample)], max_objects=0))
    expected = (sample["valid_mask"] > 0) & (moving == 0)
    np.testing.assert_array_equal(dev["mask"][0], expected.astype(np.float32))
    # A second dataset reads the same masks from the cache.
    again = fsnet.train_dataset(config)[0]["motion_mask"]
    np.testing.assert_array_equal(again, moving)


def test_kitti_odometry_layout_is_read_like_the_synthetic_default(smoke_config):
    """``data.kind=kitti_odometry`` (real sequences) reads the same frames, poses and cameras."""
    config = smoke_config.copy_and_resolve_references()
    synthetic = fsnet.train_dataset(config)
    config.data.kind = "kitti_odometry"
    config.data.root = str(fsnet.synthetic_root(config) / "train")
    config.data.train_sequences = (0,)
    real = fsnet.train_dataset(config)
    assert len(real) == len(synthetic) > 0
    a, b = real[0], synthetic[0]
    np.testing.assert_array_equal(a["image"], b["image"])
    np.testing.assert_allclose(a["K"], b["K"])
    for name in ("prev", "next"):
        np.testing.assert_allclose(a["T_src_tgt"][name], b["T_src_tgt"][name])
    # The ego car drives forward: the previous frame sees the target's points farther away.
    assert a["T_src_tgt"]["prev"][2, 3] > 0 > a["T_src_tgt"]["next"][2, 3]


def test_depth_maps_are_checked(tmp_path):
    import cv2

    from jaxvision3d.errors import FileFormatError

    with pytest.raises(FileFormatError, match="not found"):
        io.read_depth_png(tmp_path / "missing.png")
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(FileFormatError, match="uint16"):
        io.read_depth_png(tmp_path / "rgb.png")
    cv2.imwrite(str(tmp_path / "d.png"), np.full((4, 5), 512, np.uint16))
    np.testing.assert_array_equal(io.read_depth_png(tmp_path / "d.png"), 2.0)
