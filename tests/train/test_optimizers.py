"""Tests of jaxvision3d.train.optimizers: schedules, update rules, masks.

Schedules are checked against their closed forms (the formulas of torch's ``CosineAnnealingLR``,
``StepLR``, ``MultiStepLR``) and, when PyTorch is importable, against torch's schedulers and
optimizers themselves.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxvision3d.errors import Jaxvision3dError
from jaxvision3d.train import optimizers as O


def _lrs(schedule, counts):
    return np.array([float(schedule(c)) for c in counts])


def test_constant_and_defaults():
    cfg = O.default_config(lr=3e-4)
    assert cfg.name == "adam" and cfg.schedule == "constant"
    np.testing.assert_allclose(_lrs(O.make_schedule(cfg), [0, 10, 10_000]), 3e-4, rtol=1e-6)


def test_cosine_steps_closed_form_and_clamp():
    cfg = O.default_config(lr=1e-3, schedule="cosine", t_max=100, eta_min=1e-5)
    t = np.arange(0, 130)
    want = 1e-5 + (1e-3 - 1e-5) * 0.5 * (1 + np.cos(np.pi * np.minimum(t, 100) / 100))
    np.testing.assert_allclose(_lrs(O.make_schedule(cfg), t), want, rtol=1e-5)
    assert float(O.make_schedule(cfg)(100)) == pytest.approx(1e-5, rel=1e-5)


def test_epoch_unit_is_a_staircase():
    cfg = O.default_config(lr=1e-4, schedule="cosine", unit="epochs", t_max=30, eta_min=3e-5)
    spe = 7
    sched = O.make_schedule(cfg, steps_per_epoch=spe)
    for epoch in (0, 1, 13, 29, 30):
        want = 3e-5 + (1e-4 - 3e-5) * 0.5 * (1 + math.cos(math.pi * epoch / 30))
        got = _lrs(sched, range(epoch * spe, (epoch + 1) * spe))
        np.testing.assert_allclose(got, want, rtol=1e-5)
    with pytest.raises(Jaxvision3dError, match="steps_per_epoch"):
        O.make_schedule(cfg)


def test_step_multistep_and_warmup():
    step = O.default_config(lr=1.0, schedule="step", step_size=15, gamma=0.1)
    np.testing.assert_allclose(
        _lrs(O.make_schedule(step), [0, 14, 15, 29, 30]), [1, 1, 0.1, 0.1, 0.01], rtol=1e-5
    )
    multi = O.default_config(lr=1.0, schedule="multistep", milestones=(40, 60, 80), gamma=0.5)
    np.testing.assert_allclose(
        _lrs(O.make_schedule(multi), [0, 39, 40, 59, 60, 80, 500]),
        [1, 1, 0.5, 0.5, 0.25, 0.125, 0.125],
        rtol=1e-6,
    )
    warm = O.default_config(
        lr=2.0,
        schedule="multistep",
        milestones=(2,),
        gamma=0.5,
        unit="epochs",
        warmup=1,
        warmup_factor=0.1,
    )
    sched = O.make_schedule(warm, steps_per_epoch=10)
    # ramp per step over the first epoch, then the (absolute-time) multistep schedule
    np.testing.assert_allclose(
        _lrs(sched, [0, 5, 10, 19, 20]), [0.2, 2 * (0.1 + 0.9 * 0.5), 2, 2, 1], rtol=1e-6
    )


def test_config_errors():
    with pytest.raises(Jaxvision3dError, match="unknown optimizer config fields"):
        O.make_optimizer({"lr": 1e-3, "lrr": 1.0})
    with pytest.raises(Jaxvision3dError, match="unknown optim.schedule"):
        O.make_schedule({"schedule": "poly"})
    with pytest.raises(Jaxvision3dError, match="unknown optim.name"):
        O.make_optimizer({"name": "lamb"})
    with pytest.raises(Jaxvision3dError, match="t_max"):
        O.make_schedule({"schedule": "cosine"})
    with pytest.raises(Jaxvision3dError, match="unknown optimizer config fields"):
        O.default_config(betas=(0.9, 0.99))


def _run(tx, params, grads_seq):
    state = tx.init(params)
    for g in grads_seq:
        updates, state = tx.update(g, state, params)
        params = optax.apply_updates(params, updates)
    return params


def _grads(n_steps, shape, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(0, 1.0 + t, shape).astype(np.float32) for t in range(n_steps)]


@pytest.mark.parametrize("name", ["adam", "adamw", "sgd"])
def test_update_rules_match_closed_form(name):
    """One independent NumPy implementation of the torch update rules, clipping included."""
    w0 = np.linspace(-1, 1, 6).astype(np.float32)
    gs = _grads(5, w0.shape)
    cfg = O.default_config(
        name=name, lr=0.01, weight_decay=0.1, grad_clip_norm=2.0, momentum=0.8, nesterov=True
    )
    tx, _ = O.make_optimizer(cfg)
    got = np.asarray(_run(tx, {"w": jnp.asarray(w0)}, [{"w": jnp.asarray(g)} for g in gs])["w"])

    w = w0.astype(np.float64)
    m = np.zeros_like(w)
    v = np.zeros_like(w)
    buf = None
    for t, g in enumerate(gs, start=1):
        g = g.astype(np.float64)
        norm = np.linalg.norm(g)
        g = g * min(1.0, 2.0 / norm)
        if name in ("adam", "sgd"):
            g = g + 0.1 * w
        if name == "sgd":
            buf = g if buf is None else 0.8 * buf + g
            w = w - 0.01 * (g + 0.8 * buf)
            continue
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        step = (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
        if name == "adamw":
            w = w - 0.01 * 0.1 * w
        w = w - 0.01 * step
    # optax's SGD trace starts its buffer at zero: 0.8 * 0 + g == g, same as torch's first step.
    np.testing.assert_allclose(got, w, rtol=2e-5, atol=1e-7)


@pytest.mark.parametrize("name", ["adam", "adamw", "sgd"])
def test_matches_torch_optimizers(name):
    torch = pytest.importorskip("torch")
    w0 = np.linspace(-1, 1, 6).astype(np.float32)
    gs = _grads(6, w0.shape, seed=1)
    cfg = O.default_config(
        name=name,
        lr=0.05,
        weight_decay=0.01,
        grad_clip_norm=3.0,
        schedule="step",
        step_size=2,
        gamma=0.5,
        momentum=0.9,
    )
    tx, _ = O.make_optimizer(cfg)
    ours = np.asarray(_run(tx, {"w": jnp.asarray(w0)}, [{"w": jnp.asarray(g)} for g in gs])["w"])

    p = torch.nn.Parameter(torch.from_numpy(w0.copy()))
    if name == "adam":
        opt = torch.optim.Adam([p], lr=0.05, weight_decay=0.01)
    elif name == "adamw":
        opt = torch.optim.AdamW([p], lr=0.05, weight_decay=0.01)
    else:
        opt = torch.optim.SGD([p], lr=0.05, momentum=0.9, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    for g in gs:
        p.grad = torch.from_numpy(g.copy())
        torch.nn.utils.clip_grad_norm_([p], 3.0)
        opt.step()
        sched.step()
    np.testing.assert_allclose(ours, p.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_schedules_match_torch():
    torch = pytest.importorskip("torch")

    def torch_lrs(make, n):
        opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
        sch = make(opt)
        out = []
        for _ in range(n):
            out.append(opt.param_groups[0]["lr"])
            opt.step()
            sch.step()
        return np.array(out)

    spe = 3
    cases = [
        (
            dict(schedule="cosine", t_max=8, eta_min=0.01),
            lambda o: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=8, eta_min=0.01),
        ),
        (
            dict(schedule="step", step_size=3, gamma=0.3),
            lambda o: torch.optim.lr_scheduler.StepLR(o, step_size=3, gamma=0.3),
        ),
        (
            dict(schedule="multistep", milestones=(2, 5), gamma=0.1),
            lambda o: torch.optim.lr_scheduler.MultiStepLR(o, milestones=[2, 5], gamma=0.1),
        ),
    ]
    for fields, make in cases:
        ours = O.make_schedule(
            O.default_config(lr=0.1, unit="epochs", **fields), steps_per_epoch=spe
        )
        want = torch_lrs(make, 9)  # per epoch, epochs 0..8 (within T_max for the cosine)
        got = _lrs(ours, np.arange(9) * spe + spe - 1)  # last step of each epoch
        np.testing.assert_allclose(got, want, rtol=1e-5, err_msg=str(fields))


def test_frozen_mask_zero_updates_and_clip_on_trainable_only():
    params = {"backbone": {"w": jnp.ones(3)}, "head": {"w": jnp.full(2, 2.0)}}
    mask = {"backbone": {"w": True}, "head": {"w": False}}
    cfg = O.default_config(name="adam", lr=0.1, grad_clip_norm=1.0, weight_decay=0.5)
    tx, _ = O.make_optimizer(cfg, frozen_mask=mask)
    grads = {"backbone": {"w": jnp.full(3, 100.0)}, "head": {"w": jnp.array([3.0, 4.0])}}
    state = tx.init(params)
    for _ in range(3):
        updates, state = tx.update(grads, state, params)
        params_new = optax.apply_updates(params, updates)
        np.testing.assert_array_equal(params_new["backbone"]["w"], params["backbone"]["w"])
        params = params_new
    # the head alone with the same optimizer: the frozen backbone's huge gradient is not part of
    # the clipping norm
    tx_head, _ = O.make_optimizer(cfg)
    alone = _run(tx_head, {"w": jnp.full(2, 2.0)}, [{"w": jnp.array([3.0, 4.0])}] * 3)
    np.testing.assert_allclose(params["head"]["w"], alone["w"], rtol=1e-6)
    # callable masks work too
    tx_fn, _ = O.make_optimizer(cfg, frozen_mask=lambda p: jax.tree.map(lambda _: True, p))
    updates, _ = tx_fn.update(grads, tx_fn.init(params), params)
    assert all(float(jnp.abs(u).max()) == 0 for u in jax.tree.leaves(updates))


def test_weight_decay_mask():
    params = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)}
    zero = jax.tree.map(jnp.zeros_like, params)
    tx, _ = O.make_optimizer(
        O.default_config(name="adamw", lr=0.1, weight_decay=0.5),
        weight_decay_mask=O.kernels_only_mask,
    )
    updates, _ = tx.update(zero, tx.init(params), params)
    np.testing.assert_allclose(updates["kernel"], -0.1 * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(updates["bias"], 0.0)


def test_all_finite_and_select():
    good = {"a": jnp.ones(3), "n": jnp.arange(3), "k": jax.random.key(0)}
    assert bool(O.all_finite(good, jnp.float32(1.0)))
    assert not bool(O.all_finite(good, {"b": jnp.array([1.0, jnp.nan])}))
    assert not bool(O.all_finite(jnp.float32(jnp.inf)))
    picked = O.select_tree(jnp.asarray(False), {"x": jnp.ones(2)}, {"x": jnp.zeros(2)})
    np.testing.assert_array_equal(picked["x"], 0.0)
