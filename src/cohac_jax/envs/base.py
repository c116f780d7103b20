"""The environment protocol every cohac-jax env follows.

An env is a small static Python object (hashable, so it can close over jitted code) whose methods
are pure functions of explicit pytrees: `params` (one mode's physics parameters), `state` (the
simulator state) and keys. Mode switching is a parameter swap: `params = mode_params(table, mode)`
with a traced `mode`, so changing modes never recompiles. A mode table comes from a named mode set or a
user's `ModeTable` (`envs/mode_table.py`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.envs.mode_table import NAMED, ModeTable, resolve

Array = jax.Array
PyTree = Any


@dataclass(frozen=True)
class Box:
    """Axis-aligned bounds; `low`/`high` are tuples so a Box is hashable and static."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high):
            raise ValueError(f"Box: low has {len(self.low)} dims, high has {len(self.high)}")
        if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"Box: low {self.low} exceeds high {self.high}")

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def lo(self) -> Array:
        return jnp.asarray(self.low, jnp.float32)

    @property
    def hi(self) -> Array:
        return jnp.asarray(self.high, jnp.float32)

    @property
    def half_range(self) -> Array:
        return (self.hi - self.lo) / 2.0

    @property
    def center(self) -> Array:
        return (self.hi + self.lo) / 2.0

    def sample(self, key: Array) -> Array:
        return jax.random.uniform(key, (self.dim,), jnp.float32, self.lo, self.hi)

    def clip(self, x: Array) -> Array:
        return jnp.clip(x, self.lo, self.hi)


def within(achieved: Array, goal: Array, thresholds: Array) -> Array:
    """HAC's goal test: every dimension within its threshold."""
    return jnp.all(jnp.abs(achieved - goal) <= thresholds, axis=-1)


class Env(abc.ABC):
    """A goal-conditioned env with hidden modes, in HAC's terms.

    The agent's state is `observe(state)` (a flat float32 vector). Level 0 acts in `action_space`;
    levels above propose subgoals in `subgoal_space`; the top level's goal is an end goal.
    """

    name: str
    action_space: Box
    subgoal_space: Box
    end_goal_space: Box  # where training end goals are drawn
    end_goal_thresholds: tuple[float, ...]
    subgoal_thresholds: tuple[float, ...]
    max_actions: int

    def __post_init__(self) -> None:
        """Checks of the settings a user may change on an env dataclass (thresholds, budget)."""
        if not isinstance(self.max_actions, int) or isinstance(self.max_actions, bool) or self.max_actions <= 0:
            raise ValueError(f"env '{self.name}': max_actions must be a positive int, got {self.max_actions!r}")
        for field, thr, dim in (
            ("end_goal_thresholds", self.end_goal_thresholds, self.end_goal_space.dim),
            ("subgoal_thresholds", self.subgoal_thresholds, self.subgoal_space.dim),
        ):
            if len(thr) != dim or not all(isinstance(t, (int, float)) and t > 0 for t in thr):
                raise ValueError(
                    f"env '{self.name}': {field} = {thr!r} is invalid: allowed {dim} positive numbers "
                    "(one per goal dimension)"
                )

    # --- dimensions -----------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def obs_dim(self) -> int: ...

    @property
    def action_dim(self) -> int:
        return self.action_space.dim

    @property
    def action_response_rows(self) -> tuple[int, ...]:
        """The obs rows an action moves within one step (() = every row): what the context detector's action test
        reads by default (`DetectorConfig.action_rows`). A mode table changes the physics, not the obs layout, so
        every mode set of an env shares its rows."""
        return ()

    @property
    def end_goal_dim(self) -> int:
        return len(self.end_goal_thresholds)

    @property
    def subgoal_dim(self) -> int:
        return self.subgoal_space.dim

    # --- modes ----------------------------------------------------------------------------
    def mode_table(self, mode_set: str | ModeTable) -> PyTree:
        """Physics parameters stacked over modes (every leaf has leading axis n_modes), of a named mode set or
        of a validated user table."""
        return self.build_mode_table(self.table_of(mode_set))

    @abc.abstractmethod
    def build_mode_table(self, table: ModeTable) -> PyTree:
        """The env's parameter pytree of a validated table."""

    def table_of(self, mode_set: str | ModeTable) -> ModeTable:
        if isinstance(mode_set, ModeTable):
            if mode_set.env != self.name:
                raise ValueError(f"env '{self.name}': mode table is for env '{mode_set.env}'")
            return mode_set
        self.check_mode_set(mode_set)
        return resolve(self.name, named=mode_set)

    def n_modes(self, mode_set: str | ModeTable) -> int:
        return self.table_of(mode_set).n_modes

    @property
    def mode_sets(self) -> tuple[str, ...]:
        return tuple(NAMED[self.name])

    def check_mode_set(self, mode_set: str) -> None:
        if mode_set not in self.mode_sets:
            raise ValueError(f"env '{self.name}': unknown mode set '{mode_set}'; allowed: {list(self.mode_sets)}")

    # --- dynamics -------------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, params: PyTree, key: Array, goal: Array | None = None) -> PyTree:
        """A start state. `goal` lets an env reject starts too close to the goal (the ant)."""

    @abc.abstractmethod
    def step(self, params: PyTree, state: PyTree, action: Array) -> PyTree:
        """One primitive action (all of its physics substeps)."""

    @abc.abstractmethod
    def observe(self, state: PyTree) -> Array:
        """The agent's state vector."""

    # --- goals ----------------------------------------------------------------------------
    @abc.abstractmethod
    def project_end_goal(self, obs: Array) -> Array: ...

    @abc.abstractmethod
    def project_subgoal(self, obs: Array) -> Array: ...

    def sample_end_goal(self, key: Array) -> Array:
        """A training end goal."""
        return self.end_goal_space.sample(key)

    @abc.abstractmethod
    def test_end_goal(self, key: Array) -> Array:
        """An end goal for test episodes."""

    @abc.abstractmethod
    def dense_reward(self, obs: Array, action: Array, goal: Array) -> Array:
        """Extrinsic dense reward for the flat 'adapted DDPG' baseline."""

    # --- input checking (host side, before any compile) ----------------------------------
    def check_action(self, action: Any) -> None:
        shape = np.shape(action)
        if shape[-1:] != (self.action_dim,):
            raise ValueError(f"env '{self.name}': action must have shape (..., {self.action_dim}), got {shape}")


def mode_params(table: PyTree, mode: Array) -> PyTree:
    """The batched parameter swap: one mode's parameters from a stacked table (traced `mode`)."""
    return jax.tree_util.tree_map(lambda x: x[mode], table)


def drift_params(table: PyTree, position: Array) -> PyTree:
    """The parameters at a drift position (traced float in [0, n_modes - 1]): interpolated between modes
    floor(position) and the next, exactly a mode's at an integer position (`EnvConfig.drift`)."""

    def one(x):
        i = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, x.shape[0] - 2)
        f = (position - i).astype(x.dtype)
        return x[i] * (1 - f) + x[i + 1] * f

    return jax.tree_util.tree_map(one, table)
