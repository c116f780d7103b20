"""Environments with hidden modes: the pure-JAX pendulum and the MJX Ant Reacher (`envs.brax_env`: either as a Brax
env; it imports brax, so it is not imported here)."""

from __future__ import annotations

from cohac_jax.envs.base import Box, Env, mode_params, within
from cohac_jax.envs.modes import SCHEDULES, mode_at, mode_schedule
from cohac_jax.envs.pendulum import Pendulum

ENV_NAMES = ("pendulum", "ant_reacher")
# how each env may be simulated (the first is the default): the ant's "fast" physics, `envs/ant_reacher.py`;
# the pendulum is an exact ODE step with nothing to trade
PHYSICS: dict[str, tuple[str, ...]] = {"pendulum": ("thesis",), "ant_reacher": ("thesis", "fast")}


def make_env(name: str, max_actions: int | None = None, physics: str = "thesis") -> Env:
    """An env by name; `max_actions` overrides the env's primitive-action budget per episode, `physics` picks how
    it is simulated (`PHYSICS`)."""
    if name not in ENV_NAMES:
        raise ValueError(f"env: unknown name '{name}'; allowed: {list(ENV_NAMES)}")
    if max_actions is not None and (not isinstance(max_actions, int) or max_actions <= 0):
        raise ValueError(f"env: max_actions must be a positive int, got {max_actions!r}")
    if physics not in PHYSICS[name]:
        raise ValueError(f"env: physics '{physics}' is not one of {list(PHYSICS[name])} for env '{name}'")
    kw = {} if max_actions is None else {"max_actions": max_actions}
    if name == "pendulum":
        return Pendulum(**kw)
    from cohac_jax.envs.ant_reacher import AntReacher  # MJX import is slow: only when asked for

    return AntReacher(physics=physics, **kw)


__all__ = [
    "Box",
    "Env",
    "ENV_NAMES",
    "Pendulum",
    "SCHEDULES",
    "make_env",
    "PHYSICS",
    "mode_at",
    "mode_params",
    "mode_schedule",
    "within",
]
