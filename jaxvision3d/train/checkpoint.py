"""The one checkpoint wrapper (orbax V0 ``CheckpointManager``): pure-pytree states plus JSON extras.

Layout: ``<directory>/<step>/{state, extra}``: ``state`` is the train state converted to nested
dicts of arrays (``flax.serialization.to_state_dict``: no classes, no module objects), ``extra`` a
JSON document (data-loader position, config, anything the run needs to resume). Restoring takes
an *abstract* state (a concrete state, ``jax.eval_shape`` of the init, or a tree of
``jax.ShapeDtypeStruct``) that gives structure, shapes, dtypes and shardings.

Saving is asynchronous: ``save`` returns after the arrays are copied off the device (so the next
``train_step`` may donate them) and the files are written in the background; ``wait()`` (or
``close()``, or leaving the ``with`` block) blocks until they are on disk. All processes of a
multi-host run must call ``save`` and ``restore`` together.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping
from typing import Any

import flax
import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxvision3d.errors import ResumeError

__all__ = ["CheckpointManager"]


def _json_default(value: Any):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (np.ndarray, jax.Array)):
        return np.asarray(value).tolist()
    if hasattr(value, "to_dict"):  # ml_collections.ConfigDict, LoaderState, ...
        return value.to_dict()
    if isinstance(value, pathlib.PurePath):
        return str(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"checkpoint extra: {type(value).__name__} is not JSON-serialisable")


def _as_json(extra: Mapping[str, Any] | None) -> dict:
    if extra is None:
        return {}
    if not isinstance(extra, Mapping) and hasattr(extra, "to_dict"):
        extra = extra.to_dict()
    return json.loads(json.dumps(dict(extra), default=_json_default))


def _abstract_leaf(x: Any) -> Any:
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        return x
    sharding = getattr(x, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)


class CheckpointManager:
    """Save / restore train states under one directory, keeping the latest ``max_to_keep``.

    Args:
      directory: the checkpoint folder (``<workdir>/ckpt``); created if absent.
      max_to_keep: number of most recent checkpoints kept (older ones are deleted).
      async_save: write in a background thread (see the module docstring).

    Example::

        with CheckpointManager(workdir / "ckpt", max_to_keep=3) as ckpt:
            restored = ckpt.restore_latest(state)
            if restored is not None:
                state, extra = restored
            ...
            ckpt.save(step, state, extra={"loader": loader.state_dict()})
    """

    def __init__(
        self, directory: str | pathlib.Path, *, max_to_keep: int = 3, async_save: bool = True
    ):
        self.directory = pathlib.Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, enable_async_checkpointing=async_save, create=True
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(
        self, step: int, state: Any, extra: Mapping[str, Any] | None = None, *, force: bool = False
    ) -> bool:
        """Save ``state`` (any pytree) and a JSON-able ``extra`` dict as checkpoint ``step``.

        Returns False (and saves nothing) when checkpoint ``step`` already exists, unless
        ``force`` (then it is overwritten).
        """
        step = int(step)
        if step in self._manager.all_steps():
            if not force:
                return False
            self._manager.wait_until_finished()
            self._manager.delete(step)
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(flax.serialization.to_state_dict(state)),
            extra=ocp.args.JsonSave(_as_json(extra)),
        )
        return bool(self._manager.save(step, args=args, force=True))

    def latest_step(self) -> int | None:
        """The newest saved step, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """All kept steps, ascending."""
        return sorted(self._manager.all_steps())

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict]:
        """Restore checkpoint ``step`` into the structure of ``abstract_state``.

        Returns:
          ``(state, extra)``: the state with ``abstract_state``'s pytree type, shapes, dtypes
          and shardings; ``extra`` the saved dict (``{}`` if none was given).
        """
        self._manager.wait_until_finished()
        target = jax.tree.map(_abstract_leaf, flax.serialization.to_state_dict(abstract_state))
        try:
            restored = self._manager.restore(
                int(step),
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(target), extra=ocp.args.JsonRestore()
                ),
            )
        except (ValueError, KeyError, TypeError) as e:  # orbax: structure / shape mismatch
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise ResumeError(
                f"checkpoint {self.directory / str(step)} does not fit this run's state "
                f"(another model or config wrote it): {first}"
            ) from None
        state = flax.serialization.from_state_dict(abstract_state, restored["state"])
        extra = restored["extra"] if restored["extra"] is not None else {}
        return state, dict(extra)

    def restore_extra(self, step: int) -> dict:
        """The JSON ``extra`` of checkpoint ``step`` alone (no arrays are read)."""
        self._manager.wait_until_finished()
        restored = self._manager.restore(
            int(step), args=ocp.args.Composite(extra=ocp.args.JsonRestore())
        )
        extra = restored["extra"] if restored["extra"] is not None else {}
        return dict(extra)

    def restore_latest(self, abstract_state: Any) -> tuple[Any, dict] | None:
        """:meth:`restore` of the latest step, or None when there is no checkpoint."""
        step = self.latest_step()
        if step is None:
            return None
        return self.restore(step, abstract_state)

    def wait(self) -> None:
        """Block until pending asynchronous saves are written."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves and release the manager's resources."""
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self) -> CheckpointManager:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
