"""Mode schedules: which hidden mode is active in each training episode, or at each primitive step (`switch_step`)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

SCHEDULES = ("cyclic", "random")
DRIFTS = ("linear", "random_walk")


def check_schedule(order: str, switch_every: int, n_modes: int) -> None:
    if order not in SCHEDULES:
        raise ValueError(f"mode schedule: unknown order '{order}'; allowed: {list(SCHEDULES)}")
    if not isinstance(switch_every, int) or isinstance(switch_every, bool) or switch_every <= 0:
        raise ValueError(f"mode schedule: switch_every must be a positive int, got {switch_every!r}")
    if not isinstance(n_modes, int) or n_modes <= 0:
        raise ValueError(f"mode schedule: n_modes must be a positive int, got {n_modes!r}")


def mode_schedule(key: jax.Array, n_episodes: int, switch_every: int, n_modes: int, order: str = "cyclic"):
    """Mode id of each of `n_episodes` episodes: blocks of `switch_every` episodes.

    cyclic: 0, 1, ..., m-1, 0, ... ; random: each block draws a mode uniformly among the modes other
    than the previous block's (so every switch is a real change), seeded by `key`.
    """
    check_schedule(order, switch_every, n_modes)
    n_blocks = -(-n_episodes // switch_every)
    if order == "cyclic" or n_modes == 1:
        blocks = jnp.arange(n_blocks) % n_modes
    else:
        # a uniform step of 1..m-1 away from the previous mode, modulo m
        steps = jax.random.randint(key, (n_blocks,), 1, n_modes).at[0].set(0)
        blocks = jnp.cumsum(steps) % n_modes
    return jnp.repeat(blocks, switch_every)[:n_episodes].astype(jnp.int32)


def mode_at(episode: jax.Array, blocks: jax.Array, switch_every: int) -> jax.Array:
    """Mode of a (traced) episode index given the per-block mode ids."""
    return blocks[jnp.minimum(episode // switch_every, blocks.shape[0] - 1)]


def switch_step(key: jax.Array, mode: jax.Array, n_modes: int, switch_steps: int, order: str = "cyclic") -> jax.Array:
    """The mode after one primitive step of the in-episode process (`EnvConfig.switch_steps`): with probability
    1 / switch_steps it changes, to the next mode (cyclic) or to one drawn uniformly among the others (random), so
    the intervals are geometric with mean `switch_steps` steps. Pure; `mode` a traced int scalar."""
    k_flip, k_to = jax.random.split(key)
    flip = jax.random.uniform(k_flip) < 1.0 / switch_steps
    step = 1 if order == "cyclic" else jax.random.randint(k_to, (), 1, n_modes)
    return jnp.where(flip, (mode + step) % n_modes, mode).astype(jnp.int32)


def drift_step(key: jax.Array, position: jax.Array, t: jax.Array, n_modes: int, drift: str, drift_steps: int):
    """The drift position after primitive step `t` (the run's steps before it) of `EnvConfig.drift`: a float in
    [0, n_modes - 1]. linear: a triangle wave, `drift_steps` steps from 0 to n_modes - 1 and as many back (a
    function of the step count alone); random_walk: a Gaussian step of std (n_modes - 1) / sqrt(drift_steps),
    reflected at both ends. Pure; traced scalars."""
    top = float(n_modes - 1)
    if drift == "linear":
        phase = jnp.mod(t + 1, 2 * drift_steps).astype(jnp.float32) / drift_steps  # [0, 2)
        return top * jnp.where(phase <= 1.0, phase, 2.0 - phase)
    p = position + top / math.sqrt(drift_steps) * jax.random.normal(key, (), jnp.float32)
    p = top - jnp.abs(top - jnp.abs(p))  # reflected at 0, then at the top (a step is far shorter than the range)
    return jnp.clip(p, 0.0, top)


def nearest_mode(position: jax.Array) -> jax.Array:
    """The table mode nearest a drift position: what the tables report as the true mode."""
    return jnp.round(position).astype(jnp.int32)
