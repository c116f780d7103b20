"""HAC's inverted-pendulum task in pure JAX.

Physics (SPEC section 2): a point mass m on a massless pole of length l, hinge damping b, gravity g,
torque u in [-2, 2]; theta = 0 is upright. One action = `substeps` MuJoCo steps of `dt`, integrated
exactly as MuJoCo's default Euler integrator does with its implicit damping term:
    qacc   = (m g l sin(th) + sign * u - b * thdot) / (m l^2 + dt * b)
    thdot += dt * qacc ;  th += dt * thdot
`tests/test_pendulum.py` checks this against real MuJoCo on `assets/pendulum.xml`.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from cohac_jax.envs.base import Box, Env
from cohac_jax.envs.mode_table import ModeTable


@struct.dataclass
class PendulumParams:
    mass: jax.Array
    length: jax.Array
    damping: jax.Array
    gravity: jax.Array
    torque_sign: jax.Array


@struct.dataclass
class PendulumState:
    theta: jax.Array
    theta_dot: jax.Array


def wrap_angle(theta: jax.Array) -> jax.Array:
    """Wrap to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - theta, 2 * jnp.pi)


@dataclass(frozen=True)
class Pendulum(Env):
    max_actions: int = 1000
    dt: float = 0.002
    substeps: int = 10
    name: str = "pendulum"
    action_space: Box = Box((-2.0,), (2.0,))
    subgoal_space: Box = Box((-float(jnp.pi), -15.0), (float(jnp.pi), 15.0))
    end_goal_space: Box = Box((-0.2793, -0.6), (0.2793, 0.6))
    end_goal_thresholds: tuple[float, ...] = (0.16581, 0.6)
    subgoal_thresholds: tuple[float, ...] = (0.16581, 0.6)

    @property
    def action_response_rows(self) -> tuple[int, ...]:
        # thdot: the torque moves the velocity within a step; cos / sin th follow only through it
        return (2,)

    @property
    def obs_dim(self) -> int:
        return 3

    def build_mode_table(self, table: ModeTable) -> PendulumParams:
        # every parameter is a float32 column over modes (the named sets: the same arrays as before tables)
        return PendulumParams(**{k: jnp.asarray(v, jnp.float32) for k, v in table.columns})

    def reset(self, params, key, goal=None) -> PendulumState:
        k1, k2 = jax.random.split(key)
        theta = jax.random.uniform(k1, (), jnp.float32, jnp.pi / 4, 7 * jnp.pi / 4)
        theta_dot = jax.random.uniform(k2, (), jnp.float32, -0.05, 0.05)
        return PendulumState(theta, theta_dot)

    def step(self, params: PendulumParams, state: PendulumState, action: jax.Array) -> PendulumState:
        u = params.torque_sign * jnp.clip(action[0], -2.0, 2.0)
        inertia = params.mass * params.length**2
        h = self.dt

        def substep(s, _):
            th, w = s
            qacc = (params.mass * params.gravity * params.length * jnp.sin(th) + u - params.damping * w) / (
                inertia + h * params.damping
            )
            w = w + h * qacc
            return (th + h * w, w), None

        # unrolled: a rolled substep loop is its own device loop (launches and a predicate copy per substep on a GPU)
        (th, w), _ = jax.lax.scan(
            substep, (state.theta, state.theta_dot), None, length=self.substeps, unroll=self.substeps
        )
        # the barrier makes XLA compute the substeps once, into buffers every consumer reads: without it, the
        # unrolled chain is recomputed inside each consumer fusion (observation, env-state select, packed row), and
        # LLVM contracts `w + h * qacc` / `th + h * w` into FMAs in some copies only, so one state read 1 ulp apart
        # in different places (docs/design.md, "Unrolled substeps"; tests/test_step_identical.py)
        th, w = jax.lax.optimization_barrier((th, w))
        return PendulumState(th, w)

    def observe(self, state: PendulumState) -> jax.Array:
        return jnp.stack([jnp.cos(state.theta), jnp.sin(state.theta), state.theta_dot]).astype(jnp.float32)

    def project_end_goal(self, obs: jax.Array) -> jax.Array:
        theta = jnp.arctan2(obs[..., 1], obs[..., 0])  # already in (-pi, pi]
        return jnp.stack([theta, jnp.clip(obs[..., 2], -15.0, 15.0)], axis=-1)

    def project_subgoal(self, obs: jax.Array) -> jax.Array:
        return self.project_end_goal(obs)

    def test_end_goal(self, key: jax.Array) -> jax.Array:
        return jnp.zeros((2,), jnp.float32)

    def dense_reward(self, obs, action, goal) -> jax.Array:
        # the usual gym pendulum cost; the adapted DDPG baseline has no goal input
        theta = jnp.arctan2(obs[..., 1], obs[..., 0])
        return -(theta**2 + 0.1 * obs[..., 2] ** 2 + 0.001 * jnp.sum(action**2, axis=-1))
