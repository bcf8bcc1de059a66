"""Multi-process data parallelism: two JAX processes on this machine equal one process.

Two Python processes are started with ``jax.distributed.initialize`` on a free localhost port
(CPU, one local device each, cross-process collectives over gloo). Each loads only its own rows
of a fixed global batch (the rows :func:`sharding.process_batch_rows` assigns to it), builds the
global batch with :func:`sharding.shard_batch` and runs three steps of ``loop.fit`` on
``ResNetTiny`` (BatchNorm, so the statistics must be reduced across the processes too). A third,
single process runs the same three steps on the whole global batch; the final parameters,
BatchNorm statistics and optimizer state must agree to 1e-5. (SGD with momentum: with Adam the
float reassociation of the cross-process gradient reduction reaches ~1e-5 in single parameters.)
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
TIMEOUT_S = 300

SCRIPT = textwrap.dedent(
    """
    import json, sys
    mode, out_path = sys.argv[1], sys.argv[2]
    import jax
    jax.config.update("jax_disable_most_optimizations", True)  # compile time on 2 cores
    if mode == "worker":
        process_id, port = int(sys.argv[3]), int(sys.argv[4])
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=f"localhost:{port}", num_processes=2, process_id=process_id,
            initialization_timeout=120,
        )
        assert jax.process_count() == 2 and jax.process_index() == process_id
        assert jax.device_count() == 2 and jax.local_device_count() == 1, jax.devices()
    import jax.numpy as jnp
    import numpy as np
    from jaxvision3d.errors import ShapeError
    from jaxvision3d.models.resnet import ResNetTiny
    from jaxvision3d.train import loop, optimizers, sharding, state as state_lib

    GLOBAL_B = 8
    model = ResNetTiny()

    def loss_fn(params, batch_stats, batch, key):
        feats, upd = model.apply({"params": params, "batch_stats": batch_stats}, batch["x"],
                                 train=True, mutable=["batch_stats"])
        y = feats["layer4"].mean(axis=(1, 2, 3))
        noise = 0.01 * jax.random.normal(key, y.shape)  # per-example, sharded with y
        mse = jnp.mean((y + noise - batch["y"]) ** 2)
        return mse, ({"mse": mse}, upd["batch_stats"])

    # The global batch of step s, a fixed function of s; a process only keeps its own rows.
    def global_batch(step):
        rng = np.random.default_rng(100 + step)
        return {"x": rng.normal(size=(GLOBAL_B, 16, 16, 3)).astype(np.float32),
                "y": rng.normal(size=(GLOBAL_B,)).astype(np.float32)}

    mesh = sharding.make_mesh()
    rows = sharding.process_batch_rows(GLOBAL_B, mesh)
    try:
        sharding.process_batch_rows(GLOBAL_B + 1, mesh)
        rows_error = None
    except ShapeError as e:
        rows_error = str(e)

    def batch_fn(step):
        local = {k: v[rows] for k, v in global_batch(step).items()}
        return sharding.shard_batch(local, mesh)

    variables = model.init(jax.random.key(0), jnp.zeros((1, 16, 16, 3)), train=False)
    init_params = [np.asarray(x).tolist() for x in jax.tree.leaves(variables["params"])]
    # SGD with momentum: Adam divides near-zero gradients by their own magnitude, which blows
    # the float reassociation of the cross-process reduction up to ~1e-5 in a few parameters.
    tx, sched = optimizers.make_optimizer(optimizers.default_config(
        name="sgd", lr=0.05, momentum=0.9, grad_clip_norm=1.0))
    step = loop.make_train_step(loss_fn, tx, lr_schedule=sched)
    st = sharding.replicate(state_lib.create_train_state(variables, tx), mesh)
    jitted = sharding.jit_data_parallel(step, mesh)
    first = batch_fn(0)
    assert first["x"].shape == (GLOBAL_B, 16, 16, 3)
    (shard,) = first["x"].addressable_shards
    assert shard.data.shape == (GLOBAL_B // jax.device_count(), 16, 16, 3)
    st = loop.fit(st, jitted, batch_fn=batch_fn, num_steps=3,
                  key=sharding.replicate(jax.random.key(3), mesh), progress=False)
    assert int(st.step) == 3
    leaves = jax.tree.leaves((st.params, st.batch_stats, st.opt_state))
    assert all(x.sharding.is_fully_replicated for x in leaves)
    out = {
        "process_index": jax.process_index(),
        "rows": [rows.start, rows.stop],
        "rows_error": rows_error,
        "leaves": [np.asarray(x).tolist() for x in leaves],
        "init_params": init_params,
    }
    with open(out_path, "w") as f:
        json.dump(out, f)
    if mode == "worker":
        jax.distributed.shutdown()
    """
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _launch(args, log):
    return subprocess.Popen(
        [sys.executable, "-c", SCRIPT, *map(str, args)],
        stdout=log, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT,
    )  # fmt: skip


def _run_workers(tmp_path):
    """Start the two workers; returns (return codes, logs). Kills both on timeout."""
    port = _free_port()
    procs, logs = [], []
    for i in range(2):
        log = open(tmp_path / f"worker{i}.log", "w")  # noqa: SIM115 - closed below
        logs.append(log)
        procs.append(_launch(["worker", tmp_path / f"worker{i}.json", i, port], log))
    try:
        codes = [p.wait(timeout=TIMEOUT_S) for p in procs]
    except subprocess.TimeoutExpired:
        codes = None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    texts = [(tmp_path / f"worker{i}.log").read_text() for i in range(2)]
    return codes, texts


_CANNOT_INIT = ("UNIMPLEMENTED", "not supported", "Unable to initialize backend")


@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
    codes, logs = _run_workers(tmp_path)
    if codes is None:
        pytest.fail(f"workers timed out after {TIMEOUT_S} s:\n" + "\n----\n".join(logs))
    if any(codes):
        text = "\n----\n".join(f"worker {i} rc={c}:\n{t[-3000:]}" for i, (c, t) in
                               enumerate(zip(codes, logs, strict=True)))  # fmt: skip
        if any(m in log for m in _CANNOT_INIT for log in logs) and "initialize" in text:
            pytest.skip(f"jax.distributed cannot initialise on CPU here:\n{text}")
        pytest.fail(text)

    single = subprocess.run(
        [sys.executable, "-c", SCRIPT, "single", str(tmp_path / "single.json")],
        capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=TIMEOUT_S,
    )  # fmt: skip
    assert single.returncode == 0, single.stdout[-3000:] + single.stderr[-3000:]

    ref = json.loads((tmp_path / "single.json").read_text())
    workers = [json.loads((tmp_path / f"worker{i}.json").read_text()) for i in range(2)]
    assert [w["process_index"] for w in workers] == [0, 1]
    # each process loaded its own half of the global batch, together all of it
    assert sorted(w["rows"] for w in workers) == [[0, 4], [4, 8]]
    assert ref["rows"] == [0, 8] and ref["rows_error"] is None
    for w in workers:
        assert "global batch size 9 is not divisible by the 2 devices" in w["rows_error"]
    n_params = len(ref["init_params"])
    assert n_params > 10
    for w in workers:
        assert len(w["leaves"]) == len(ref["leaves"])
        for a, b in zip(ref["leaves"], w["leaves"], strict=True):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5)
    # the steps moved the parameters: the equality is not that of two untouched initialisations
    moved = [
        np.max(np.abs(np.asarray(a) - np.asarray(b)))
        for a, b in zip(ref["leaves"][:n_params], ref["init_params"], strict=True)
    ]
    assert max(moved) > 1e-3


def test_process_batch_rows_single_process():
    from jaxvision3d.errors import ShapeError
    from jaxvision3d.train import sharding

    mesh = sharding.make_mesh()
    assert sharding.process_batch_rows(8, mesh) == slice(0, 8)
    with pytest.raises(ShapeError, match="global batch size 0"):
        sharding.process_batch_rows(0, mesh)  # no rows to give
