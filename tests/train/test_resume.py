"""Resuming a run: a changed config is a typed error (or forced and recorded), a checkpoint of
another model is a typed error, and metrics.jsonl keeps one record per step after a kill."""

from __future__ import annotations

import functools
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from jaxvision3d.errors import ResumeError
from jaxvision3d.train import logging as logging_lib
from jaxvision3d.train import loop, optimizers
from jaxvision3d.train import state as state_lib
from tests.train.test_loop import TinyNet, batch_fn, loss_fn


def _run(workdir, config, *, num_steps, width=None, fail_at=None, **kw):
    model = TinyNet() if width is None else _Wide(width)
    variables = model.init(jax.random.key(0), jnp.zeros((2, 4)), train=False)
    tx, schedule = optimizers.make_optimizer(optimizers.default_config(name="adam", lr=1e-2))
    step = jax.jit(
        loop.make_train_step(functools.partial(loss_fn, model=model), tx, lr_schedule=schedule)
    )

    def batches(s):
        if fail_at is not None and s == fail_at:
            raise KeyboardInterrupt  # the run is killed before step s + 1
        return batch_fn(s)

    return loop.fit(
        state_lib.create_train_state(variables, tx),
        step,
        batch_fn=batches,
        num_steps=num_steps,
        key=jax.random.key(1),
        workdir=workdir,
        ckpt_every=2,
        config=config,
        progress=False,
        tensorboard=False,
        **kw,
    )


class _Wide(nn.Module):
    """TinyNet's interface with another hidden width: its parameters have other shapes."""

    width: int = 16

    @nn.compact
    def __call__(self, x, *, train: bool):
        x = nn.BatchNorm(use_running_average=not train)(nn.Dense(self.width)(x))
        return {"y": nn.Dense(1)(nn.relu(x))[..., 0]}


CONFIG = {"optim": {"lr": 0.01}, "data": {"batch_size": 8}, "eval": {"score": 0.5}}


def test_changed_config_is_a_typed_error_naming_the_keys(tmp_path):
    _run(tmp_path, CONFIG, num_steps=2)
    before = (tmp_path / "config.json").read_text()
    other = {**CONFIG, "optim": {"lr": 0.5}, "data": {"batch_size": 4}}
    with pytest.raises(ResumeError, match=r"optim\.lr: 0\.01 -> 0\.5") as e:
        _run(tmp_path, other, num_steps=4)
    assert set(e.value.changed) == {"optim.lr", "data.batch_size"}
    assert (tmp_path / "config.json").read_text() == before  # the record stays true
    # ignored sections may change; a longer budget resumes
    state = _run(tmp_path, {**CONFIG, "eval": {"score": 0.1}}, num_steps=4, resume_ignore=("eval",))
    assert int(state.step) == 4


def test_forced_resume_is_recorded(tmp_path):
    _run(tmp_path, CONFIG, num_steps=2)
    other = {**CONFIG, "optim": {"lr": 0.5}}
    state = _run(tmp_path, other, num_steps=4, force_resume=True)
    assert int(state.step) == 4
    (record,) = [
        json.loads(x) for x in (tmp_path / "resume_history.jsonl").read_text().splitlines()
    ]
    assert record["step"] == 2 and record["changed"] == {"optim.lr": [0.01, 0.5]}


def test_checkpoint_of_another_model_is_a_typed_error(tmp_path):
    _run(tmp_path, CONFIG, num_steps=2)
    with pytest.raises(ResumeError, match="does not fit"):
        _run(tmp_path, CONFIG, num_steps=4, width=16, force_resume=True)


def test_metrics_keep_one_record_per_step_after_a_kill(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, CONFIG, num_steps=6, fail_at=3)  # logged 1..3, checkpoint at 2
    assert [r["step"] for r in logging_lib.read_metrics(tmp_path)] == [1, 2, 3]
    _run(tmp_path, CONFIG, num_steps=6)
    assert [r["step"] for r in logging_lib.read_metrics(tmp_path)] == [1, 2, 3, 4, 5, 6]


def test_config_differences():
    saved = {"a": {"b": [1, 2], "c": 1}, "d": "x"}
    assert loop.config_differences(saved, {"a": {"b": (1, 2), "c": 1}, "d": "x"}) == {}
    diff = loop.config_differences(saved, {"a": {"b": (1, 3)}, "d": "x", "e": 1})
    assert diff == {"a.b": ([1, 2], [1, 3]), "a.c": (1, "<absent>"), "e": ("<absent>", 1)}
    assert loop.config_differences(saved, {"a": {"b": 0, "c": 0}, "d": "x"}, ignore=("a",)) == {}
