"""Actor and critic networks of one HAC level (goal-conditioned DDPG, as in Levy et al. 2019)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# DDPG's small uniform init of the output layers keeps initial actions near the centre and Q near q_init.
_final_init = nn.initializers.uniform(scale=6e-3)


def _shifted(init):
    return lambda key, shape, dtype=jnp.float32: init(key, shape, dtype) - 3e-3


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    layer_norm: bool = False  # LayerNorm before each hidden ReLU (bounds the features an update can blow up)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.Dense(h)(x)
            x = nn.relu(nn.LayerNorm()(x) if self.layer_norm else x)
        return nn.Dense(self.out, kernel_init=_shifted(_final_init), bias_init=_shifted(_final_init))(x)


class Actor(nn.Module):
    """pi(s, g) = tanh(MLP(s || g)) * half_range + offset."""

    hidden: Sequence[int]
    action_dim: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, goal: jax.Array, half_range: jax.Array, offset: jax.Array) -> jax.Array:
        x = MLP(self.hidden, self.action_dim, self.layer_norm)(jnp.concatenate([obs, goal], axis=-1))
        return jnp.tanh(x) * half_range + offset


class Critic(nn.Module):
    """Q(s, a, g). With `q_bound = H` the output is -H * sigmoid(x + q_offset), so Q lies in [-H, 0]
    and starts near -0.067 (HAC's q_init); `q_bound = None` gives an unbounded linear output."""

    hidden: Sequence[int]
    q_bound: float | None
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, goal: jax.Array) -> jax.Array:
        x = MLP(self.hidden, 1, self.layer_norm)(jnp.concatenate([obs, action, goal], axis=-1))[..., 0]
        if self.q_bound is None:
            return x
        q_offset = -jnp.log(self.q_bound / 0.067 - 1.0)
        return -self.q_bound * jax.nn.sigmoid(x + q_offset)
