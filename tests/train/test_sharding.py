"""Tests of jaxvision3d.train.sharding.

Two-device data parallelism runs in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (the flag must be set before jax starts;
this pytest process has one CPU device). The model there has BatchNorm: under ``jax.jit`` with a
sharded global batch, its statistics are reduced over the global batch, so one step on two
devices must equal one step on one device.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvision3d.errors import ShapeError
from jaxvision3d.train import sharding

ROOT = pathlib.Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import functools, json, sys
    import jax
    jax.config.update("jax_disable_most_optimizations", True)
    import flax.linen as nn
    import jax.numpy as jnp
    import numpy as np
    from jaxvision3d.errors import ShapeError
    from jaxvision3d.train import loop, optimizers, sharding, state as state_lib

    assert jax.device_count() == 2, jax.devices()

    class Net(nn.Module):
        @nn.compact
        def __call__(self, x, *, train):
            x = nn.Conv(4, (3, 3), use_bias=False)(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
            x = nn.relu(x).mean(axis=(1, 2))
            return nn.Dense(1)(x)[..., 0]

    model = Net()

    def loss_fn(params, batch_stats, batch, key):
        y, upd = model.apply({"params": params, "batch_stats": batch_stats}, batch["x"],
                             train=True, mutable=["batch_stats"])
        noise = 0.01 * jax.random.normal(key, y.shape)  # per-example noise, sharded with y
        mse = jnp.mean((y + noise - batch["y"]) ** 2)
        return mse, ({"mse": mse}, upd["batch_stats"])

    rng = np.random.default_rng(0)
    batch = {"x": rng.normal(size=(8, 6, 6, 3)).astype(np.float32) * 2 + 1,
             "y": rng.normal(size=(8,)).astype(np.float32)}
    variables = model.init(jax.random.key(0), jnp.zeros((1, 6, 6, 3)), train=False)
    tx, sched = optimizers.make_optimizer(optimizers.default_config(name="adam", lr=0.01,
                                                                    grad_clip_norm=1.0))
    step = loop.make_train_step(loss_fn, tx, lr_schedule=sched)
    key = jax.random.key(3)

    results = {}
    for n in (1, 2):
        mesh = sharding.make_mesh(jax.devices()[:n])
        # copies: the donating step would otherwise delete `variables` (replicate on a 1-device
        # mesh returns the input buffers themselves)
        fresh = jax.tree.map(jnp.copy, variables)
        st = sharding.replicate(state_lib.create_train_state(fresh, tx), mesh)
        jitted = sharding.jit_data_parallel(step, mesh)
        sharded = sharding.shard_batch(batch, mesh)
        assert len(sharded["x"].addressable_shards) == n
        assert sharded["x"].addressable_shards[0].data.shape == (8 // n, 6, 6, 3)
        for _ in range(2):
            st, metrics = jitted(st, sharded, sharding.replicate(key, mesh))
        assert st.params["Dense_0"]["kernel"].sharding.is_fully_replicated
        results[n] = {
            "leaves": [np.asarray(x).tolist() for x in jax.tree.leaves(
                (st.params, st.batch_stats, st.opt_state))],
            "metrics": {k: float(v) for k, v in metrics.items()},
        }

    mesh = sharding.make_mesh()
    try:
        sharding.shard_batch({"x": np.zeros((3, 2))}, mesh)
        error = None
    except ShapeError as e:
        error = str(e)
    json.dump({"results": results, "error": error, "devices": jax.device_count()}, sys.stdout)
    """
)


def test_two_devices_equal_one_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300,
        cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout)
    assert out["devices"] == 2
    one, two = out["results"]["1"], out["results"]["2"]
    assert len(one["leaves"]) == len(two["leaves"]) > 0
    for a, b in zip(one["leaves"], two["leaves"], strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5)
    for k, v in one["metrics"].items():
        np.testing.assert_allclose(two["metrics"][k], v, rtol=1e-5, atol=1e-6, err_msg=k)
    assert one["metrics"]["loss"] > 0
    assert out["error"] is not None
    assert "batch size 3" in out["error"] and "2 devices" in out["error"]


def test_single_device_mesh_and_batch_errors():
    mesh = sharding.make_mesh()
    assert mesh.axis_names == ("data",) and mesh.shape["data"] == jax.device_count()
    batch = {"x": np.ones((4, 2), np.float32), "y": np.arange(4)}
    sharded = sharding.shard_batch(batch, mesh)
    assert sharded["x"].sharding == sharding.batch_sharding(mesh)
    np.testing.assert_array_equal(sharded["y"], np.arange(4))
    with pytest.raises(ShapeError, match="scalar"):
        sharding.shard_batch({"x": np.ones((4, 2)), "n": np.float32(3)}, mesh)
    with pytest.raises(ShapeError, match="disagree"):
        sharding.shard_batch({"x": np.ones((4, 2)), "y": np.ones(3)}, mesh)
    state = sharding.replicate({"w": jnp.ones(3)}, mesh)
    assert state["w"].sharding.is_fully_replicated


_DIST_VARS = (
    "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_NTASKS",
    "SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE",
)  # fmt: skip


def test_maybe_initialize_distributed(monkeypatch):
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    for name in _DIST_VARS:
        monkeypatch.delenv(name, raising=False)
    assert sharding.maybe_initialize_distributed() is False
    monkeypatch.setenv("SLURM_JOB_ID", "12")
    monkeypatch.setenv("SLURM_NTASKS", "1")  # a single-task SLURM job is not distributed
    assert sharding.maybe_initialize_distributed() is False and calls == []
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert sharding.maybe_initialize_distributed() is True and calls == [{}]
    monkeypatch.delenv("SLURM_NTASKS")
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    assert sharding.maybe_initialize_distributed() is True
    assert calls[-1] == {
        "coordinator_address": "10.0.0.1:1234",
        "num_processes": 2,
        "process_id": 1,
    }
