"""Tests of jaxvision3d.train.checkpoint and of exact resumption with jaxvision3d.train.loop.fit."""

from __future__ import annotations

import functools
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from jaxvision3d.train import checkpoint, loop, optimizers
from jaxvision3d.train import logging as logging_lib
from jaxvision3d.train import state as state_lib


class TinyNet(nn.Module):
    @nn.compact
    def __call__(self, x, *, train: bool):
        x = nn.Dense(8)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.Dropout(0.3, deterministic=not train)(nn.relu(x))
        return nn.Dense(1)(x)[..., 0]


def _loss_fn(params, batch_stats, batch, key, *, model):
    y, upd = model.apply(
        {"params": params, "batch_stats": batch_stats},
        batch["x"],
        train=True,
        mutable=["batch_stats"],
        rngs={"dropout": key},
    )
    mse = jnp.mean((y - batch["y"]) ** 2)
    return mse, ({"mse": mse}, upd["batch_stats"])


def _batch_fn(step):
    """Deterministic data order: batch ``step`` depends only on the step."""
    rng = np.random.default_rng(1000 + step)
    x = rng.normal(size=(6, 3)).astype(np.float32)
    return {"x": x, "y": np.sin(x).sum(-1).astype(np.float32)}


def _build(seed=0):
    """Everything from scratch, as a new process would: model, optimizer, state, jitted step."""
    model = TinyNet()
    variables = model.init(jax.random.key(seed), jnp.zeros((1, 3)), train=False)
    cfg = optimizers.default_config(
        name="adam", lr=3e-2, grad_clip_norm=1.0, schedule="cosine", t_max=12, eta_min=1e-3
    )
    tx, schedule = optimizers.make_optimizer(cfg)
    step = loop.make_train_step(functools.partial(_loss_fn, model=model), tx, lr_schedule=schedule)
    return state_lib.create_train_state(variables, tx), jax.jit(step, donate_argnums=(0,))


def test_save_restore_roundtrip(tmp_path):
    st, _ = _build()
    st = st.replace(step=jnp.asarray(5, jnp.int32))
    key = jax.random.key(3)
    cfg = ml_collections.ConfigDict({"optim": {"lr": 1e-3}, "seed": 0})
    extra = {"loader": {"epoch": np.int64(2), "batch": 7}, "config": cfg, "shape": (3, 4)}
    with checkpoint.CheckpointManager(tmp_path / "ckpt", max_to_keep=2) as ckpt:
        assert ckpt.latest_step() is None
        assert ckpt.restore_latest(st) is None
        assert ckpt.save(5, {"state": st, "key": key}, extra)
        assert not ckpt.save(5, {"state": st, "key": key}, extra)  # already there
        ckpt.save(6, {"state": st, "key": key})
        ckpt.save(7, {"state": st, "key": key})
        ckpt.wait()
        assert ckpt.all_steps() == [6, 7] and ckpt.latest_step() == 7
    # a new manager on the same folder sees the checkpoints
    with checkpoint.CheckpointManager(tmp_path / "ckpt") as ckpt:
        fresh, _ = _build(seed=1)
        abstract = jax.eval_shape(lambda: {"state": fresh, "key": jax.random.key(0)})
        restored, got_extra = ckpt.restore_latest(abstract)
        assert got_extra == {}
        assert isinstance(restored["state"], state_lib.TrainState)
        jax.tree.map(np.testing.assert_array_equal, restored["state"], st)
        assert jax.random.key_data(restored["key"]).tolist() == jax.random.key_data(key).tolist()
        assert ckpt.save(5, {"state": st, "key": key}, extra)
        _, got_extra = ckpt.restore(5, {"state": fresh, "key": key})
    assert got_extra == {
        "loader": {"epoch": 2, "batch": 7},
        "config": {"optim": {"lr": 1e-3}, "seed": 0},
        "shape": [3, 4],
    }
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        checkpoint._as_json({"f": object()})


@pytest.mark.parametrize("k", [4, 7])
def test_resume_equals_uninterrupted_run(tmp_path, k):
    n_steps, run_key = 12, jax.random.key(7)
    config = ml_collections.ConfigDict({"num_steps": n_steps, "note": "smoke"})

    state, step = _build()
    full = loop.fit(
        state, step, batch_fn=_batch_fn, num_steps=n_steps, key=run_key,
        workdir=tmp_path / "full", ckpt_every=0, progress=False, config=config,
    )  # fmt: skip
    full_params = jax.device_get(full.params)
    full_bs = jax.device_get(full.batch_stats)
    del state, step, full

    # Interrupted run: steps 0..k-1 with a checkpoint at k, then the process "dies".
    state, step = _build()
    positions = []
    part = loop.fit(
        state, step, batch_fn=_batch_fn, num_steps=k, key=run_key,
        workdir=tmp_path / "resumed", ckpt_every=k, progress=False, config=config,
        extra_fn=lambda s: {"loader": {"next_step": s}},
    )  # fmt: skip
    assert int(part.step) == k
    del state, step, part

    # A new process: rebuild everything from scratch, restore, continue to n_steps.
    state, step = _build()
    resumed = loop.fit(
        state, step, batch_fn=_batch_fn, num_steps=n_steps, key=run_key,
        workdir=tmp_path / "resumed", ckpt_every=5, progress=False, config=config,
        on_restore=positions.append,
    )  # fmt: skip
    assert positions == [{"config": config.to_dict(), "loader": {"next_step": k}}]
    assert int(resumed.step) == n_steps
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(full_params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    for a, b in zip(jax.tree.leaves(resumed.batch_stats), jax.tree.leaves(full_bs), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)

    # The logs of the two runs agree step by step.
    full_log = logging_lib.read_metrics(tmp_path / "full")
    res_log = logging_lib.read_metrics(tmp_path / "resumed")
    assert [r["step"] for r in full_log] == list(range(1, n_steps + 1))
    assert [r["step"] for r in res_log] == list(range(1, n_steps + 1))
    assert [r["loss"] for r in res_log] == [r["loss"] for r in full_log]
    assert json.loads((tmp_path / "resumed" / "config.json").read_text())["num_steps"] == n_steps
    ckpt_steps = sorted(int(p.name) for p in (tmp_path / "resumed" / "ckpt").iterdir()
                        if p.name.isdigit())  # fmt: skip
    saves = [k] + [s for s in range(k + 1, n_steps + 1) if s % 5 == 0 or s == n_steps]
    assert ckpt_steps == saves[-3:]  # max_to_keep=3

    # Running again past the end does nothing but restore.
    state, step = _build()
    again = loop.fit(
        state, step, batch_fn=_batch_fn, num_steps=n_steps, key=run_key,
        workdir=tmp_path / "resumed", progress=False,
    )  # fmt: skip
    jax.tree.map(np.testing.assert_array_equal, again.params, resumed.params)
