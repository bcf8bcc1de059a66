"""The GAC experiment: smoke preset end to end, and resuming from a checkpoint."""

from __future__ import annotations

import json

import pytest

from experiments import gac_mono3d


@pytest.mark.slow
def test_gac_smoke_trains_resumes_and_evaluates(tmp_path):
    config = gac_mono3d.get_config("smoke")
    config.data.cache_dir = str(tmp_path / "data")
    config.train.num_steps = 2
    config.train.ckpt_every = 1
    workdir = tmp_path / "run"
    first = gac_mono3d.train_and_evaluate(config, str(workdir))
    assert first["train/steps"] == 2
    assert "Car/3d/moderate/AP40@0.7" in first and "Car/bbox/moderate/AP40@0.7" in first

    # The same command with more steps continues from the checkpoint instead of restarting.
    config.train.num_steps = 3
    second = gac_mono3d.train_and_evaluate(config, str(workdir))
    assert second["train/steps"] == 3
    steps = [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").open()]
    assert steps == [1, 2, 3]

    assert (workdir / "kitti_eval.txt").read_text().startswith("Car AP@0.70, 0.70, 0.70:")
    predictions = sorted((workdir / "predictions" / "data").glob("*.txt"))
    assert len(predictions) == len(gac_mono3d.dataset_splits(config)[2])
    assert list((workdir / "figures").glob("*_det.png"))
    assert list((workdir / "figures").glob("*_gac_offsets.png"))
    assert json.loads((workdir / "metrics.json").read_text())["train/steps"] == 3
