"""Data parallelism with ``jax.sharding``: a 1-D ``data`` mesh, batch split, parameters replicated.

One program for one device, one host with several devices and several hosts: ``train_step`` is
jitted with explicit in/out shardings (state and key replicated, batch split along its leading
axis over ``data``), and XLA inserts the gradient all-reduce. No ``pmap``, no ``shard_map``.

BatchNorm under this scheme: the model code sees the *global* batch (a sharded ``jax.Array``), so
the batch mean and variance are reduced over all devices, i.e. synchronised BatchNorm comes for
free (what PyTorch DDP needs SyncBN for), and one step on N devices equals one step on one device
with the same global batch up to float reassociation. Per-device statistics (unsynchronised BN)
would need ``shard_map`` with a BatchNorm ``axis_name``; nothing here does that.

Multi-host: one process per host, all running the same program. Call
:func:`maybe_initialize_distributed` before anything touches the devices; then
:func:`make_mesh` spans the devices of all processes, :func:`replicate` places the (identical on
every process) state on all of them, each process loads only the rows
:func:`process_batch_rows` gives it (``B / process_count`` rows of the global batch ``B``) and
:func:`shard_batch` assembles the global array with ``jax.make_array_from_process_local_data``.
Only process 0 writes logs (``MetricWriter``). ``tests/train/test_multihost.py`` checks that two
processes equal one process with the same global batch.

Cluster launch (same command on every host, only the process id differs)::

    # host i of N (i = 0 .. N-1); host 0 runs the coordinator on a free port
    JAX_COORDINATOR_ADDRESS=host0.example:1234 JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i \\
        python my_train.py ...

where ``my_train.py`` calls :func:`maybe_initialize_distributed` first (the ``experiments/``
command lines do not do so yet, nor load their rows with :func:`process_batch_rows`). Under
SLURM (``srun --nodes=N --ntasks-per-node=1 python my_train.py``) or Open MPI (``mpirun -np N
--map-by ppr:1:node python my_train.py``) no variables are needed: jax reads the process count,
id and coordinator from the scheduler. CPU-only processes (tests, debugging) also need
``jax.config.update("jax_cpu_collectives_implementation", "gloo")`` before the initialisation
for cross-process collectives.

On a CPU test with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before jax is
imported).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxvision3d.errors import ShapeError

__all__ = [
    "DATA_AXIS",
    "batch_sharding",
    "jit_data_parallel",
    "make_mesh",
    "maybe_initialize_distributed",
    "process_batch_rows",
    "replicate",
    "replicated_sharding",
    "shard_batch",
]

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``data`` over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """Every device holds the full array (parameters, optimizer state, keys, metrics)."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``data``; other axes whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place a pytree (e.g. the train state) fully replicated on the mesh.

    Arrays already placed that way are returned as they are (no copy): after a donating
    ``train_step`` consumed the result, the input's buffers are gone too.

    Multi-host: every process passes the same values (e.g. the same ``model.init`` seed, or a
    restored checkpoint); each process's devices get a copy of its own value (``device_put``
    cannot target the other processes' devices). PRNG key arrays are replicated via their key
    data.
    """
    sharding = replicated_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: _replicate_global(x, sharding), tree)


def _replicate_global(x: Any, sharding: NamedSharding) -> jax.Array:
    if isinstance(x, jax.Array):
        if x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = _replicate_global(jax.random.key_data(x), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Split every leaf of a batch along its leading axis over the mesh's ``data`` axis.

    Args:
      batch: pytree of arrays with a common leading batch axis ``B`` (host NumPy or device
        arrays). Single process: the global batch. Multi-host: this process's slice
        (``B / process_count`` rows), assembled into the global batch.
      mesh: from :func:`make_mesh`.

    Returns:
      The same pytree of ``jax.Array``s sharded with :func:`batch_sharding`.

    Raises:
      ShapeError: a leaf has no leading axis, leaves disagree on ``B``, or ``B`` is not
        divisible by the number of devices (the message names both).
    """
    sharding = batch_sharding(mesh)
    n_devices = mesh.shape[DATA_AXIS]
    n_local = len([d for d in mesh.devices.flat if d.process_index == jax.process_index()])
    multi = jax.process_count() > 1
    leaves, _ = jax.tree_util.tree_flatten_with_path(batch)
    sizes = {}
    for path, x in leaves:
        name = jax.tree_util.keystr(path) or "batch"
        if np.ndim(x) == 0:
            raise ShapeError(
                f"batch leaf {name} is a scalar: every leaf needs a leading batch axis"
            )
        sizes[name] = np.shape(x)[0]
    if len(set(sizes.values())) > 1:
        raise ShapeError(f"batch leaves disagree on the batch size: {sizes}")
    if sizes:
        b = next(iter(sizes.values()))
        per = n_local if multi else n_devices
        if b % per:
            what = "per-process batch size" if multi else "batch size"
            raise ShapeError(
                f"{what} {b} is not divisible by the {per} devices of the data axis "
                f"(global mesh: {n_devices} devices)"
            )
    if multi:
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch
        )
    return jax.device_put(batch, sharding)


def process_batch_rows(global_batch_size: int, mesh: Mesh) -> slice:
    """The rows of the global batch that this process must load and pass to :func:`shard_batch`.

    The rows follow the mesh: those of the devices of this process, in mesh order (with
    :func:`make_mesh`'s default ``jax.devices()`` order, process ``i`` of ``P`` gets rows
    ``i * B / P`` to ``(i + 1) * B / P``). One process: ``slice(0, global_batch_size)``.

    Raises:
      ShapeError: ``global_batch_size`` is not divisible by the number of devices, or this
        process's devices are not contiguous along the mesh (a hand-made device order).
    """
    n_devices = mesh.shape[DATA_AXIS]
    if global_batch_size <= 0 or global_batch_size % n_devices:
        raise ShapeError(
            f"global batch size {global_batch_size} is not divisible by the {n_devices} devices "
            "of the data axis"
        )
    indices = batch_sharding(mesh).addressable_devices_indices_map((global_batch_size,))
    spans = sorted({(s[0].indices(global_batch_size)[:2]) for s in indices.values()})
    for (_, stop), (start, _) in zip(spans, spans[1:], strict=False):
        if stop != start:
            raise ShapeError(
                f"the devices of process {jax.process_index()} hold non-contiguous rows {spans} "
                "of the global batch: order the mesh's devices by process"
            )
    return slice(spans[0][0], spans[-1][1])


def jit_data_parallel(train_step: Callable, mesh: Mesh, *, donate_state: bool = True) -> Callable:
    """``jax.jit`` a ``train_step(state, batch, key) -> (state, metrics)`` for the mesh.

    State and key in, state and metrics out are replicated; the batch is split over ``data``.
    The state is donated (its buffers reused for the new state) unless ``donate_state=False``.
    Inputs must already be placed: :func:`replicate` the state (and key), :func:`shard_batch`
    the batch.
    """
    rep, data = replicated_sharding(mesh), batch_sharding(mesh)
    return jax.jit(
        train_step,
        in_shardings=(rep, data, rep),
        out_shardings=(rep, rep),
        donate_argnums=(0,) if donate_state else (),
    )


def _int_env(name: str) -> int | None:
    value = os.environ.get(name)
    try:
        return int(value) if value is not None else None
    except ValueError:
        return None


def maybe_initialize_distributed() -> bool:
    """Call ``jax.distributed.initialize()`` when a multi-process launch is detected.

    Detected launches: ``JAX_COORDINATOR_ADDRESS`` (with ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID``), SLURM with ``SLURM_NTASKS > 1``, Open MPI with
    ``OMPI_COMM_WORLD_SIZE > 1``. Single-process runs (no such variables) do nothing. Must run
    before the first use of the devices; calling it again is harmless.

    Returns:
      True when the distributed runtime is (now) initialised.
    """
    is_initialized = getattr(jax.distributed, "is_initialized", None)
    if is_initialized is not None and is_initialized():
        return True
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=_int_env("JAX_NUM_PROCESSES"),
            process_id=_int_env("JAX_PROCESS_ID"),
        )
        return True
    slurm = _int_env("SLURM_NTASKS")
    if slurm is not None and slurm > 1 and "SLURM_JOB_ID" in os.environ:
        jax.distributed.initialize()
        return True
    ompi = _int_env("OMPI_COMM_WORLD_SIZE")
    if ompi is not None and ompi > 1:
        jax.distributed.initialize()
        return True
    return False
