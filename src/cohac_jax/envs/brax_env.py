"""Our hidden-mode envs as `brax.envs.base.Env`, for Brax's training agents (and anyone's Brax script).

`brax_env(name, mode_table=..., switch_every=..., schedule=...)` wraps one of our envs (`envs.base.Env`):

- observation: the env's state vector ++ the episode's end goal; actions in [-1, 1] (Brax's policies squash
  with tanh), mapped affinely onto the env's action box;
- reward: the env's dense extrinsic reward (the one the `hac.ddpg` agent learns from); `done` = the goal reached
  (HAC's success test, a true terminal); `metrics['success']` = the same, sparse;
- the hidden mode lives in `State.info['mode']` and follows a per-env episode counter (`info['episode']`):
  episode e of an env runs in the mode of block e // switch_every of the schedule, so mode blocks are counted
  in each env's own episodes. An episode ends on success or after `max_actions` actions: wrap with
  `episode_length = env.max_actions` (what `training_wrap` and the `brax_*` agents do) so the counter and
  Brax's `EpisodeWrapper` agree.

Resets under `AutoResetWrapper`. Brax's wrapper restarts a finished env from `info['first_pipeline_state']` /
`info['first_obs']`, the state its `reset` drew, so every episode of an env would start from one start state
and goal. Where those keys are present (the env is wrapped by it), `step` stores a fresh start for the next
episode there (new start, new training goal, drawn from `info['rng']`): every episode draws its own, as in
the thesis's protocol. Without the wrapper nothing of that is touched.

`PhaseEnv` is the test-phase twin: the mode is fixed per env by `training_wrap` (equal blocks of envs per
mode, mode 0 first), goals are the env's test goals, and `metrics` also count success and steps per mode,
so Brax's `Evaluator` (one episode per eval env) measures a whole greedy test phase per mode.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs import training as brax_training
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State, Wrapper

from cohac_jax.envs.base import Env, mode_params, within
from cohac_jax.envs.modes import check_schedule, mode_at, mode_schedule

PyTree = Any


class HiddenModeEnv(BraxEnv):
    """A training env: one of our envs, its mode advanced per env by the episode counter (see the module doc)."""

    def __init__(self, env: Env, table: PyTree, switch_every: int, blocks: jax.Array):
        self.env = env
        self.table = table
        self.n_modes = int(jax.tree_util.tree_leaves(table)[0].shape[0])
        self.switch_every = switch_every
        self.blocks = blocks  # (n_blocks,) mode of each block of switch_every episodes

    # --- Brax's interface ----------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.env.obs_dim + self.env.end_goal_dim

    @property
    def action_size(self) -> int:
        return self.env.action_dim

    @property
    def backend(self) -> str:
        return "mjx" if self.env.name == "ant_reacher" else "jax"

    @property
    def max_actions(self) -> int:
        return self.env.max_actions

    def reset(self, rng: jax.Array) -> State:
        return self._start(rng, self.mode_of(jnp.zeros((), jnp.int32)), jnp.zeros((), jnp.int32))

    def step(self, state: State, action: jax.Array) -> State:
        env, info = self.env, state.info
        goal = state.obs[env.obs_dim :]
        a = env.action_space.center + env.action_space.half_range * jnp.clip(action, -1.0, 1.0)
        sim = env.step(mode_params(self.table, info["mode"]), state.pipeline_state, a)
        obs = env.observe(sim)
        success = within(env.project_end_goal(obs), goal, jnp.asarray(env.end_goal_thresholds))
        t = info["t"] + 1
        ended = success | (t >= env.max_actions)  # Brax's EpisodeWrapper truncates at the same step
        episode = info["episode"] + ended.astype(jnp.int32)
        rng, key = jax.random.split(info["rng"])
        new_info = {
            **info,
            "t": jnp.where(ended, 0, t),
            "episode": episode,
            "mode": self.next_mode(info["mode"], episode),
            "rng": rng,
        }
        if "first_obs" in info:  # under AutoResetWrapper: the next episode's own start and goal
            fresh = self._start(key, new_info["mode"], episode)
            new_info["first_pipeline_state"] = fresh.pipeline_state
            new_info["first_obs"] = fresh.obs
        f = jnp.float32
        return state.replace(
            pipeline_state=sim,
            obs=jnp.concatenate([obs, goal]),
            reward=env.dense_reward(obs, a, goal).astype(f),
            done=success.astype(f),
            metrics={**state.metrics, **self._metrics(success, info["mode"])},
            info=new_info,
        )

    # --- parts the test-phase env changes ------------------------------------------------
    def mode_of(self, episode: jax.Array) -> jax.Array:
        return mode_at(episode, self.blocks, self.switch_every)

    def next_mode(self, mode: jax.Array, episode: jax.Array) -> jax.Array:
        return self.mode_of(episode)

    def goal(self, key: jax.Array) -> jax.Array:
        return self.env.sample_end_goal(key)

    def _metrics(self, success: jax.Array, mode: jax.Array) -> dict[str, jax.Array]:
        return {"success": success.astype(jnp.float32)}

    def _start(self, rng: jax.Array, mode: jax.Array, episode: jax.Array) -> State:
        k_goal, k_start, k_next = jax.random.split(rng, 3)
        goal = self.goal(k_goal)
        sim = self.env.reset(mode_params(self.table, mode), k_start, goal)
        obs = jnp.concatenate([self.env.observe(sim), goal])
        zero = jnp.zeros((), jnp.float32)
        metrics = self._metrics(jnp.zeros((), bool), mode)
        info = {"mode": mode, "episode": episode, "t": jnp.zeros((), jnp.int32), "rng": k_next}
        return State(sim, obs, zero, zero, metrics, info)


class PhaseEnv(HiddenModeEnv):
    """A test-phase env: test goals, the mode fixed per env (`reset_in`), success and steps counted per mode."""

    def __init__(self, env: Env, table: PyTree):
        super().__init__(env, table, 1, jnp.zeros((1,), jnp.int32))

    def reset(self, rng: jax.Array) -> State:
        return self.reset_in(rng, jnp.zeros((), jnp.int32))

    def reset_in(self, rng: jax.Array, mode: jax.Array) -> State:
        return self._start(rng, jnp.asarray(mode, jnp.int32), jnp.zeros((), jnp.int32))

    def next_mode(self, mode: jax.Array, episode: jax.Array) -> jax.Array:
        return mode

    def goal(self, key: jax.Array) -> jax.Array:
        return self.env.test_end_goal(key)

    def _metrics(self, success: jax.Array, mode: jax.Array) -> dict[str, jax.Array]:
        out = {"success": success.astype(jnp.float32)}
        for m in range(self.n_modes):  # Brax's EvalWrapper sums these over each env's first episode
            here = (mode == m).astype(jnp.float32)
            out[f"success_mode{m}"] = success * here
            out[f"steps_mode{m}"] = here
        return out


class PerModeVmap(Wrapper):
    """Brax's VmapWrapper for a `PhaseEnv`: env i of n runs in mode i * n_modes // n (equal blocks)."""

    def reset(self, rng: jax.Array) -> State:
        n, m = rng.shape[0], self.env.n_modes
        if n % m:
            raise ValueError(f"a test phase needs a multiple of {m} envs (one block per mode), got {n}")
        modes = jnp.arange(n, dtype=jnp.int32) // (n // m)
        return jax.vmap(self.env.reset_in)(rng, modes)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


def training_wrap(env: BraxEnv, episode_length: int, action_repeat: int = 1, randomization_fn=None) -> Wrapper:
    """`brax.envs.training.wrap` for our envs (pass it as Brax's `wrap_env_fn`): a `PhaseEnv` gets the per-mode
    vmap instead of Brax's VmapWrapper, then Brax's EpisodeWrapper and AutoResetWrapper as `wrap` applies them."""
    base = env.unwrapped
    if isinstance(base, HiddenModeEnv) and episode_length != base.max_actions:
        raise ValueError(f"episode_length = {episode_length} must equal the env's max_actions = {base.max_actions}")
    if action_repeat != 1:
        raise ValueError(f"action_repeat = {action_repeat}: our envs take one primitive action per step (use 1)")
    if not isinstance(env, PhaseEnv):
        return brax_training.wrap(env, episode_length, action_repeat, randomization_fn)
    if randomization_fn is not None:
        raise ValueError("a test phase env takes no randomization_fn")
    env = brax_training.EpisodeWrapper(PerModeVmap(env), episode_length, action_repeat)
    return brax_training.AutoResetWrapper(env)


def _table(env: Env, mode_table: str | PyTree) -> PyTree:
    if isinstance(mode_table, str):
        return env.mode_table(mode_table)
    leaves = jax.tree_util.tree_leaves(mode_table)
    if not leaves or len({jnp.shape(x)[0] if jnp.ndim(x) else -1 for x in leaves}) != 1 or jnp.ndim(leaves[0]) == 0:
        raise ValueError("brax_env: mode_table must be a mode-set name or a pytree stacked over modes (axis 0)")
    return mode_table


def brax_env(
    name: str,
    mode_table: str | PyTree = "torque_sign",
    switch_every: int = 200,
    schedule: str = "cyclic",
    *,
    max_actions: int | None = None,
    seed: int = 0,
    n_blocks: int = 4096,
    test: bool = False,
) -> HiddenModeEnv:
    """Our env `name` as a Brax env (see the module doc).

    `mode_table`: a mode set of the env ("torque_sign", ...) or a physics-parameter table stacked over modes.
    `switch_every`: an env's episodes per mode block; `schedule`: "cyclic" or "random" (drawn from `seed` as
    the protocol draws a run's: key seed + 7919; blocks past `n_blocks` keep the last block's mode).
    `test`: the test-phase env (`PhaseEnv`) instead, for `training_wrap` / Brax's `eval_env`."""
    from cohac_jax.envs import make_env

    env = make_env(name, max_actions)
    table = _table(env, mode_table)
    if test:
        return PhaseEnv(env, table)
    n_modes = int(jax.tree_util.tree_leaves(table)[0].shape[0])
    check_schedule(schedule, switch_every, n_modes)
    if not isinstance(n_blocks, int) or n_blocks < 1:
        raise ValueError(f"brax_env: n_blocks must be a positive int, got {n_blocks!r}")
    sched = mode_schedule(jax.random.PRNGKey(seed + 7919), n_blocks, 1, n_modes, schedule)
    return HiddenModeEnv(env, table, switch_every, sched)
