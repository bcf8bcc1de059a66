"""Optimizers and learning-rate schedules built from an ml_collections ``optim`` section.

The reference code trains with PyTorch ``Adam``/``AdamW``/``SGD``, ``clip_grad_norm_`` and
``CosineAnnealingLR``/``StepLR``/``MultiStepLR`` stepped once per epoch; this module reproduces
those update rules with optax:

* ``adam``: ``clip -> g + wd * p (L2, as torch Adam's weight_decay) -> Adam -> -lr``;
* ``adamw``: ``clip -> AdamW`` (decoupled decay ``p -= lr * wd * p``, as torch AdamW);
* ``sgd``: ``clip -> g + wd * p -> momentum (torch: no dampening) -> -lr``.

Gradient clipping acts on the global norm of the trainable gradients, before weight decay (torch
clips ``.grad`` before ``optimizer.step()``). Frozen parameters (a boolean mask, True = frozen)
receive zero updates through ``optax.multi_transform``.

Non-finite steps are not handled by the optimizer: ``train_step``
(:func:`jaxvision3d.train.loop.make_train_step`) tests loss and gradients with :func:`all_finite`
and keeps the old parameters, optimizer state *and* BatchNorm statistics (which optax never sees)
with :func:`select_tree`, counting skipped steps in the train state and the metrics.

Config fields (``default_config()`` lists them with their defaults)::

    name            "adam" | "adamw" | "sgd"
    lr              base (peak) learning rate
    weight_decay    L2 for adam/sgd, decoupled for adamw
    b1, b2, eps     Adam moments and epsilon (torch defaults 0.9, 0.999, 1e-8)
    momentum, nesterov   SGD
    grad_clip_norm  global-norm clip; 0 or None = off
    schedule        "constant" | "cosine" | "step" | "multistep"
    unit            "steps" | "epochs": unit of t_max, step_size, milestones and warmup
    t_max, eta_min  cosine: lr goes from lr to eta_min over t_max units, then stays at eta_min
    step_size, gamma     step: lr * gamma ** floor(t / step_size)
    milestones, gamma    multistep: lr * gamma ** (number of milestones <= t)
    warmup          linear warm-up length (same unit; 0 = none)
    warmup_factor   warm-up starts at lr * warmup_factor

With ``unit="epochs"`` the schedule is a staircase of the epoch index ``step // steps_per_epoch``
(torch schedulers stepped once per epoch), while the warm-up ramps per step over
``warmup * steps_per_epoch`` steps. Warm-up multiplies the schedule (time is not shifted, so
milestones keep their meaning). Unlike torch's closed form, the cosine does not rise again after
``t_max``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax

from jaxvision3d.errors import Jaxvision3dError

__all__ = [
    "all_finite",
    "default_config",
    "kernels_only_mask",
    "make_optimizer",
    "make_schedule",
    "select_tree",
]

_DEFAULTS = dict(
    name="adam",
    lr=1e-4,
    weight_decay=0.0,
    b1=0.9,
    b2=0.999,
    eps=1e-8,
    momentum=0.9,
    nesterov=False,
    grad_clip_norm=0.0,
    schedule="constant",
    unit="steps",
    t_max=0,
    eta_min=0.0,
    step_size=0,
    gamma=0.1,
    milestones=(),
    warmup=0,
    warmup_factor=0.01,
)


def default_config(**overrides) -> ml_collections.ConfigDict:
    """The ``optim`` section with every field at its default (overridden by ``overrides``)."""
    cfg = dict(_DEFAULTS)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise Jaxvision3dError(f"unknown optimizer config fields: {sorted(unknown)}")
    cfg.update(overrides)
    cfg["milestones"] = tuple(cfg["milestones"])
    return ml_collections.ConfigDict(cfg)


def _get(config: Any, name: str):
    if isinstance(config, Mapping):
        value = config.get(name, _DEFAULTS[name])
    else:
        value = getattr(config, name, _DEFAULTS[name])
    return _DEFAULTS[name] if value is None and name != "grad_clip_norm" else value


def _check_fields(config: Any) -> None:
    keys = config.keys() if hasattr(config, "keys") else ()
    unknown = set(keys) - set(_DEFAULTS)
    if unknown:
        raise Jaxvision3dError(
            f"unknown optimizer config fields: {sorted(unknown)} (known: {sorted(_DEFAULTS)})"
        )


def make_schedule(config: Any, *, steps_per_epoch: int | None = None) -> optax.Schedule:
    """The learning rate as a function of the update count (see the module docstring).

    Args:
      config: the ``optim`` section (ConfigDict or dict); missing fields take their defaults.
      steps_per_epoch: needed when ``unit="epochs"``.

    Returns:
      ``schedule(count) -> lr`` (float32 scalar), jittable.
    """
    _check_fields(config)
    lr = float(_get(config, "lr"))
    kind = _get(config, "schedule")
    unit = _get(config, "unit")
    if unit not in ("steps", "epochs"):
        raise Jaxvision3dError(f"optim.unit must be 'steps' or 'epochs', got {unit!r}")
    if unit == "epochs" and not steps_per_epoch:
        raise Jaxvision3dError("optim.unit='epochs' needs steps_per_epoch > 0")
    per = int(steps_per_epoch) if unit == "epochs" else 1

    def t_of(count):
        count = jnp.asarray(count)
        return (count // per if per > 1 else count).astype(jnp.float32)

    if kind == "constant":

        def main(count):
            return jnp.full((), lr, jnp.float32)

    elif kind == "cosine":
        t_max = float(_get(config, "t_max"))
        eta_min = float(_get(config, "eta_min"))
        if t_max <= 0:
            raise Jaxvision3dError(f"cosine schedule needs optim.t_max > 0, got {t_max}")

        def main(count):
            t = jnp.minimum(t_of(count), t_max)
            return eta_min + (lr - eta_min) * 0.5 * (1.0 + jnp.cos(jnp.pi * t / t_max))

    elif kind == "step":
        step_size = int(_get(config, "step_size"))
        gamma = float(_get(config, "gamma"))
        if step_size <= 0:
            raise Jaxvision3dError(f"step schedule needs optim.step_size > 0, got {step_size}")

        def main(count):
            return lr * gamma ** jnp.floor(t_of(count) / step_size)

    elif kind == "multistep":
        milestones = jnp.asarray(sorted(float(m) for m in _get(config, "milestones")))
        gamma = float(_get(config, "gamma"))
        if milestones.size == 0:
            raise Jaxvision3dError("multistep schedule needs non-empty optim.milestones")

        def main(count):
            passed = jnp.sum(t_of(count) >= milestones)
            return lr * gamma ** passed.astype(jnp.float32)

    else:
        raise Jaxvision3dError(
            f"unknown optim.schedule {kind!r} (constant, cosine, step, multistep)"
        )

    warmup_steps = float(_get(config, "warmup")) * per
    factor = float(_get(config, "warmup_factor"))
    if warmup_steps <= 0:
        return main

    def schedule(count):
        frac = jnp.minimum(jnp.asarray(count, jnp.float32) / warmup_steps, 1.0)
        return main(count) * (factor + (1.0 - factor) * frac)

    return schedule


def kernels_only_mask(params: Any) -> Any:
    """True for parameters of rank >= 2 (conv/dense kernels): decay those, not biases or norms."""
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def make_optimizer(
    config: Any,
    *,
    steps_per_epoch: int | None = None,
    frozen_mask: Any | Callable[[Any], Any] | None = None,
    weight_decay_mask: Any | Callable[[Any], Any] | None = None,
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Build the optimizer and its learning-rate schedule from the ``optim`` config section.

    Args:
      config: the ``optim`` section (see the module docstring; ``default_config()``).
      steps_per_epoch: updates per epoch, for ``unit="epochs"``.
      frozen_mask: boolean pytree like the params (or a function of the params returning one);
        True leaves get zero updates and no optimizer state, and are left out of the clipping
        norm. E.g. :func:`jaxvision3d.models.resnet.frozen_mask`.
      weight_decay_mask: boolean pytree / function; True leaves are decayed (default: all, as
        torch); :func:`kernels_only_mask` spares biases and norm parameters.

    Returns:
      ``(tx, schedule)``: the ``optax.GradientTransformation`` and ``schedule(count) -> lr``
      (for logging; ``tx`` uses the same function).
    """
    _check_fields(config)
    schedule = make_schedule(config, steps_per_epoch=steps_per_epoch)
    name = _get(config, "name")
    wd = float(_get(config, "weight_decay"))
    clip = _get(config, "grad_clip_norm")
    parts = []
    if clip:
        parts.append(optax.clip_by_global_norm(float(clip)))
    if name in ("adam", "sgd") and wd > 0:
        parts.append(optax.add_decayed_weights(wd, mask=weight_decay_mask))
    if name == "adam":
        parts.append(
            optax.scale_by_adam(
                b1=float(_get(config, "b1")),
                b2=float(_get(config, "b2")),
                eps=float(_get(config, "eps")),
            )
        )
        parts.append(optax.scale_by_learning_rate(schedule))
    elif name == "adamw":
        parts.append(
            optax.adamw(
                schedule,
                b1=float(_get(config, "b1")),
                b2=float(_get(config, "b2")),
                eps=float(_get(config, "eps")),
                weight_decay=wd,
                mask=weight_decay_mask,
            )
        )
    elif name == "sgd":
        momentum = float(_get(config, "momentum"))
        if momentum:
            parts.append(optax.trace(decay=momentum, nesterov=bool(_get(config, "nesterov"))))
        parts.append(optax.scale_by_learning_rate(schedule))
    else:
        raise Jaxvision3dError(f"unknown optim.name {name!r} (adam, adamw, sgd)")
    tx = optax.chain(*parts)
    if frozen_mask is not None:

        def labels(params):
            mask = frozen_mask(params) if callable(frozen_mask) else frozen_mask
            return jax.tree.map(lambda f: "frozen" if f else "trainable", mask)

        tx = optax.multi_transform({"trainable": tx, "frozen": optax.set_to_zero()}, labels)
    return tx, schedule


def all_finite(*trees: Any) -> jax.Array:
    """Scalar bool: every element of every floating leaf of ``trees`` is finite."""
    leaves = [x for t in trees for x in jax.tree.leaves(t)]
    checks = [
        jnp.all(jnp.isfinite(x)) for x in leaves if jnp.issubdtype(jnp.result_type(x), jnp.inexact)
    ]
    if not checks:
        return jnp.asarray(True)
    return jnp.all(jnp.stack(checks))


def select_tree(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise ``where(pred, on_true, on_false)`` for two pytrees of the same structure."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)
