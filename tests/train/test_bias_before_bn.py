"""Why the train-step test has no bias before BatchNorm: its gradient is 0 up to rounding."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class _BiasThenBN(nn.Module):
    @nn.compact
    def __call__(self, x):
        x = nn.BatchNorm(use_running_average=False)(nn.Dense(8)(x))
        return nn.Dense(1)(nn.relu(x))[..., 0]


def test_bias_before_training_batchnorm_has_zero_gradient():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(8, 4)), jnp.float32)
    y = x @ jnp.arange(1.0, 5.0)
    model = _BiasThenBN()
    variables = model.init(jax.random.key(0), x)

    def loss(params):
        out, _ = model.apply(
            {"params": params, "batch_stats": variables["batch_stats"]}, x, mutable=["batch_stats"]
        )
        return jnp.mean((out - y) ** 2)

    grads = jax.grad(loss)(variables["params"])
    bias = np.abs(np.asarray(grads["Dense_0"]["bias"]))
    kernel = np.abs(np.asarray(grads["Dense_0"]["kernel"]))
    assert bias.max() < 1e-5 * kernel.max()  # noise, which Adam would normalise to +-lr
