"""The train state: a pure pytree (no module or optimizer objects inside), checkpointed as is.

``TrainState`` holds what changes during training; the model, the optimizer and the loss are
bound into ``train_step`` by :func:`jaxvision3d.train.loop.make_train_step`, never stored.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

__all__ = ["TrainState", "create_train_state", "param_count"]


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue bit-exactly from a checkpoint.

    Attributes:
      step: int32 scalar, number of ``train_step`` calls so far (skipped ones included); the
        step key is ``fold_in(key, step)`` and data batch ``step`` feeds call ``step``.
      params: the model's ``params`` collection.
      batch_stats: the model's ``batch_stats`` collection (``{}`` for models without BatchNorm).
      opt_state: the optax state of the optimizer bound into ``train_step``.
      skipped_nonfinite: int32 scalar, total steps whose loss or gradients were not finite and
        whose update was therefore dropped (parameters, optimizer and BatchNorm state kept).
      consecutive_nonfinite: int32 scalar, length of the current run of such steps (0 after a
        finite step); a host loop can stop a diverged run on it.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    skipped_nonfinite: jax.Array
    consecutive_nonfinite: jax.Array


def create_train_state(
    variables: Mapping[str, Any], tx: optax.GradientTransformation, *, step: int = 0
) -> TrainState:
    """A fresh state from ``model.init(...)`` variables and the optimizer.

    Args:
      variables: ``{"params": ..., "batch_stats": ...}`` (``batch_stats`` optional); other
        collections are not part of the train state.
      tx: the optimizer (``make_optimizer(...)[0]``).
      step: the starting step (0 for a new run).

    The state shares its arrays with ``variables``: once a ``train_step`` jitted with
    ``donate_argnums=(0,)`` has consumed it, ``variables`` is deleted too (copy them first with
    ``jax.tree.map(jnp.copy, variables)`` if they are needed again).
    """
    params = variables["params"]
    return TrainState(
        step=jnp.asarray(step, jnp.int32),
        params=params,
        batch_stats=variables.get("batch_stats", {}),
        opt_state=tx.init(params),
        skipped_nonfinite=jnp.zeros((), jnp.int32),
        consecutive_nonfinite=jnp.zeros((), jnp.int32),
    )


def param_count(params: Any) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(int(x.size) for x in jax.tree.leaves(params)))
