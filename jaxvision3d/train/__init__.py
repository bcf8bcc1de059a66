"""Training utilities: train state, optimizers, checkpoints, logging, data parallelism, the step.

Modules: ``state`` (``TrainState`` pytree), ``optimizers`` (``make_optimizer`` from an
ml_collections ``optim`` section), ``loop`` (``make_train_step``, resumable ``fit``),
``checkpoint`` (orbax ``CheckpointManager`` wrapper), ``logging`` (``metrics.jsonl``, TensorBoard
events, ``config.json``, progress bar), ``sharding`` (``data`` mesh, ``shard_batch``,
multi-host initialisation).
"""

from jaxvision3d.train import checkpoint, logging, loop, optimizers, sharding, state
from jaxvision3d.train.checkpoint import CheckpointManager
from jaxvision3d.train.logging import MetricWriter, ProgressBar, write_config
from jaxvision3d.train.loop import NonFiniteError, fit, make_train_step
from jaxvision3d.train.optimizers import make_optimizer, make_schedule
from jaxvision3d.train.sharding import make_mesh, maybe_initialize_distributed, shard_batch
from jaxvision3d.train.state import TrainState, create_train_state

__all__ = [
    "checkpoint",
    "logging",
    "loop",
    "optimizers",
    "sharding",
    "state",
    "CheckpointManager",
    "MetricWriter",
    "NonFiniteError",
    "ProgressBar",
    "TrainState",
    "create_train_state",
    "fit",
    "make_mesh",
    "make_optimizer",
    "make_schedule",
    "make_train_step",
    "maybe_initialize_distributed",
    "shard_batch",
    "write_config",
]
