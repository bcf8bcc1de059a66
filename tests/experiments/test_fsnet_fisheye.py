"""The fisheye FSNet experiment: Mei camera through the whole pipeline, smoke preset end to end."""

from __future__ import annotations

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import fsnet, fsnet_fisheye
from jaxvision3d import fsnet as fsnet_lib
from jaxvision3d import io
from jaxvision3d.data import loader as loader_lib
from jaxvision3d.data import transforms as T
from jaxvision3d.depth import photometric


@pytest.fixture(scope="module")
def smoke_config(tmp_path_factory):
    config = fsnet_fisheye.get_config("smoke")
    config.data.cache_dir = str(tmp_path_factory.mktemp("fsnet_fisheye_data"))
    return config


def test_fisheye_camera_comes_from_the_calibration_yaml(smoke_config):
    dataset = fsnet.train_dataset(smoke_config)
    sample = dataset[0]
    K, dist = sample["K"], sample["dist"]
    # The scaled KITTI-360 image_02 model: xi and k1, k2 unchanged by scaling.
    np.testing.assert_allclose(dist[:3], [2.2134, 0.01657, 1.6797], rtol=1e-4)
    h, w = smoke_config.data.render_size
    assert K[0, 0] == pytest.approx(1336.0 * w / 1400, rel=1e-3)
    assert sample["image"].shape[:2] == (h, w)


@pytest.mark.parametrize("model", ["mei", "kb"])
def test_true_radial_distance_minimises_the_fisheye_photometric_loss(smoke_config, model):
    """Fisheye warping with radial distances: the rendered ray distance beats wrong scales, with
    the Mei calibration and with the Kannala-Brandt model fitted to it."""
    config = smoke_config.copy_and_resolve_references()
    config.data.camera_model = model
    dataset = fsnet.train_dataset(config)
    samples = []
    for i in (0, 1):
        s = dataset[i]
        seq_i, j = dataset.index[i]
        seq = dataset.sequences[seq_i]
        frame = int(seq.frames[j])
        dist = io.read_depth_png(seq.sequence_dir / "distance_2" / f"{frame:06d}.png")
        s["depth"] = np.where(dist > 0, dist, 300.0)
        s["valid_mask"] = (s["valid_mask"] > 0) & (dist > 0)
        samples.append(T.Compose([T.ConvertToFloat(), T.KeepOriginal(), T.Normalize()])(s))
    batch = loader_lib.collate(samples, max_objects=0)
    dev = fsnet_lib.device_batch(batch)
    cam = fsnet_lib.batch_camera(model, dev["K"], dev["dist"])

    def loss(scale):
        value, _ = photometric.photometric_loss(
            dev["target"],
            [dev["sources"][:, s] for s in range(dev["sources"].shape[1])],
            {"0": jnp.asarray(batch["depth"], jnp.float32) * scale},
            cam,
            [dev["T_src_tgt"][:, s] for s in range(dev["T_src_tgt"].shape[1])],
            depth_type="radial",
            mask=dev["mask"],
            overlap_penalty=None,  # the KB fit's valid cone ends slightly inside Mei's rim
            automask=False,
            smoothness_weight=0.0,
        )
        return float(value)

    true = loss(1.0)
    assert true < 0.85 * loss(0.7)
    assert true < 0.85 * loss(1.4)


@pytest.mark.slow
def test_fsnet_fisheye_smoke_end_to_end(smoke_config, tmp_path):
    config = smoke_config.copy_and_resolve_references()
    workdir = tmp_path / "run"
    metrics = fsnet_fisheye.train_and_evaluate(config, str(workdir))
    real = pathlib.Path(config.eval.real_kitti360).is_dir()  # ../shared/data, when present
    keys = ["depth/abs_rel", "radial/abs_rel", "radial/median_ratio"]
    for key in keys + ["kitti360_real/abs_rel"] * real:
        assert np.isfinite(metrics[key]), key
    assert (workdir / "figures" / "kitti360_real_depth.png").is_file() == real
    assert list((workdir / "figures").glob("*_bev.png"))
