"""The GAC experiment: smoke preset end to end, and resuming from a checkpoint."""

from __future__ import annotations

import json

import pytest

from experiments import common, gac_mono3d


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
    assert len(predictions) == len(common.object_layout_splits(config)[2])
    assert list((workdir / "figures").glob("*_det.png"))
    assert list((workdir / "figures").glob("*_gac_offsets.png"))
    assert json.loads((workdir / "metrics.json").read_text())["train/steps"] == 3


def test_config_errors_are_one_line_without_traceback(tmp_path):
    """A mistyped field, a bad value or an unknown preset: exit 2 and one ``error:`` line."""
    import subprocess
    import sys

    base = [sys.executable, "-m", "experiments.gac_mono3d", f"--workdir={tmp_path}"]
    cases = {
        "--config.optim.lrr=1": 'Did you mean "lr"',
        "--config.optim.lr=abc": "could not convert",
    }
    for override, expected in cases.items():
        run = subprocess.run(
            [*base, "--config=experiments/gac_mono3d.py:smoke", override],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 2, run.stderr
        assert expected in run.stderr and "Traceback" not in run.stderr, run.stderr
    run = subprocess.run(
        [*base, "--config=experiments/gac_mono3d.py:smok"], capture_output=True, text=True
    )
    assert run.returncode == 2 and "unknown preset 'smok'" in run.stderr
    assert "Traceback" not in run.stderr
