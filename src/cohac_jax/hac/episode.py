"""Hierarchical Actor-Critic (Levy et al. 2019) as nested pure functions, for any L >= 1, H >= 1.

Reading order, top to bottom:
  `Hac`            static structure: one `LevelNets` per level, bounds, thresholds, row budgets.
  `step`           one primitive action of one run: levels that need a new action choose top-down,
                   the env steps, goals are checked, finished attempts are recorded bottom-up.
  `collect`        one episode for a batch of runs: a `while_loop` whose body is `vmap(step)`, so the
                   loop predicate is "any run still going" and no per-run `select` copies the carry.
  `expand`         an episode's rows -> transitions: hindsight actions, subgoal-test penalties and
                   hindsight goals; written to the replay rings in one bulk scatter (never in a carry).
  `learn`          after each training episode: `updates_per_episode` minibatches for every level,
                   fused into one `scan`.
  `train_episode` / `test_episode` / `train` / `evaluate`: the compiled programs.

The stages live in `hac.structure`, `hac.acting`, `hac.hindsight` and `hac.learning`.

Every level holds a stack of `n_modules` actor-critics and replay rings (1 for plain HAC). The
moduled level of CoHAC acts with, and stores into, the module named by `module_fn` (a detector or
an oracle); plain levels always use module 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from cohac_jax.config import TrainConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.base import drift_params, mode_params, within
from cohac_jax.envs.modes import nearest_mode
from cohac_jax.hac.acting import (
    Rows,
    StepSwitch,
    Tracker,
    collect,
)
from cohac_jax.hac.hindsight import (
    store_episodes,
)
from cohac_jax.hac.learning import (
    learn_runs,
)
from cohac_jax.hac.structure import (
    AgentState,
    Hac,
    TrainState,
    at_precision,
    build,
    init_train_state,
)

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Episodes and compiled programs
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Wiring:
    """How an agent feeds its levels (static): the source of the moduled level's module id and the
    extra inputs. Plain HAC: all defaults."""

    tracker: Tracker | None = None  # a context detector chooses the moduled level's module
    moduled_level: int = 0
    oracle: bool = False  # the true mode chooses the moduled level's module
    onehot_levels: tuple[int, ...] = ()  # levels whose input gets a one-hot of the true mode
    value_input: bool = False  # with a drift: those levels get the true position / (n_modes - 1) instead
    n_modes: int = 1
    switch: StepSwitch | None = None  # the mode switches at primitive training steps (`EnvConfig.switch_steps`)


def _inputs(hac: Hac, wiring: Wiring, true_mode: Array, position: Array | None = None):
    """Per-run module ids (runs, L) and context (runs, C) for an episode in mode `true_mode` (runs,); a drift's
    `position` (runs,) feeds a value input (a test episode, without one, sits at its mode)."""
    runs = true_mode.shape[0]
    modules = jnp.zeros((runs, hac.L), jnp.int32)
    if wiring.oracle:
        modules = modules.at[:, wiring.moduled_level].set(true_mode)
    if wiring.value_input:
        position = true_mode.astype(jnp.float32) if position is None else position
        return modules, (position / max(wiring.n_modes - 1, 1))[:, None]
    c = wiring.n_modes if wiring.onehot_levels else 0
    context = jax.nn.one_hot(true_mode, wiring.n_modes)[:, :c]
    return modules, context


@at_precision
def train_episode(hac: Hac, wiring: Wiring, state: TrainState, env_params: PyTree, true_mode: Array, n_envs: int = 1):
    """One training step of every run (batched state): collect, store, learn.

    `n_envs` episodes per run are collected side by side (same mode, `true_mode` (runs,)), all stored, then
    `n_envs * updates_per_episode` updates: the updates per collected episode are unchanged. Metrics have
    leaves (runs, ...) for one episode per run, (runs, n_envs, ...) for more.

    With `wiring.switch` the episode starts in `state.env_mode` (not `true_mode`, the episode schedule's) and the
    mode may switch at its steps; `true_mode` in the metrics is then the mode it started in."""
    runs, N = true_mode.shape[0], n_envs
    if wiring.switch is not None and wiring.switch.drifts:
        table = hac.env.mode_table(wiring.switch.mode_set)
        true_mode = nearest_mode(state.env_drift[0])
        env_params = jax.vmap(lambda p: drift_params(table, p))(state.env_drift[0])
    elif wiring.switch is not None:
        true_mode = state.env_mode
        env_params = jax.vmap(lambda m: mode_params(hac.env.mode_table(wiring.switch.mode_set), m))(true_mode)
    keys = jax.vmap(lambda k: jax.random.split(k, 4))(state.key)
    spread = lambda tree: jax.tree_util.tree_map(lambda x: jnp.repeat(x, N, axis=0), tree)
    if N == 1:
        ep_keys, acting = keys[:, 0], state.agent
    else:
        ep_keys = jax.vmap(lambda k: jax.random.split(k, N))(keys[:, 0]).reshape(runs * N, -1)
        # the episodes of a run act with its networks: a copy per episode (buffers stay out of the loop)
        acting = AgentState(spread(state.agent.levels), (), spread(state.agent.hp))
    modules, context = _inputs(hac, wiring, jnp.repeat(true_mode, N))
    ep = collect(
        hac,
        acting,
        spread(env_params) if N > 1 else env_params,
        ep_keys,
        True,
        modules,
        context,
        wiring.tracker,
        state.tracker,
        wiring.moduled_level,
        n_envs=N,
        switch=wiring.switch,
        mode=true_mode,
        inputs_of=partial(_inputs, hac, wiring),
        drift_state=state.env_drift,
    )
    core, rows = ep.core, ep.rows
    # per run: (N, ...) episodes
    per_run = lambda tree: jax.tree_util.tree_map(lambda x: x.reshape(runs, N, *x.shape[1:]), tree)
    rows_r, n_rows_r = per_run(rows), per_run(core.n_rows)
    agent = jax.vmap(lambda a, r, n, k: store_episodes(hac, a, r, n, k))(state.agent, rows_r, n_rows_r, keys[:, 1])
    pre = state.episode < hac.cfg.pretrain_episodes  # (runs,)

    def trains_of(rows_run, n_rows, p):
        # a module trains after an episode only if it collected transitions in it (in any of the run's episodes)
        out = []
        for i, lv in enumerate(hac.levels):
            valid = (jnp.arange(lv.max_rows)[None] < n_rows[:, i, None]).astype(jnp.int32)
            seg = lambda v, m, lv=lv: jax.ops.segment_sum(v, m, num_segments=lv.n_modules)
            collected = jax.vmap(seg)(valid, rows_run[i].module).sum(0) > 0
            out.append(collected & ~p)
        return tuple(out)

    trains = jax.vmap(trains_of)(rows_r, n_rows_r, pre)
    n_updates = hac.cfg.updates_per_episode * N
    agent, losses = learn_runs(hac, agent, trains, keys[:, 2], n_updates)
    # per-episode metrics (runs * N, ...) -> (runs, N, ...); per-run ones repeated over the run's episodes
    per_ep = lambda x: x.reshape(runs, N, *x.shape[1:])
    per_run_rep = lambda x: jnp.repeat(x[:, None], N, axis=1)
    metrics = {
        "success": per_ep(core.success),
        "length": per_ep(core.steps),
        "true_mode": per_run_rep(true_mode),
        "usage": per_ep(ep.usage),
        **{f"rows_{i}": per_ep(core.n_rows[:, i]) for i in range(hac.L)},
        **{f"buffer_{i}": per_run_rep(agent.buffers[i].size.sum(axis=-1)) for i in range(hac.L)},
        **{f"reached_{i}": per_ep(_subgoal_hit_rate(hac, i, rows[i], core.n_rows[:, i])) for i in range(1, hac.L)},
        **{k: per_run_rep(v) for k, v in losses.items()},
    }
    if wiring.switch is not None:
        metrics["switches"] = per_ep(ep.switches)
        metrics["usage_modes"] = per_ep(ep.usage_modes)
        metrics["events"], metrics["n_events"] = per_ep(ep.events[0]), per_ep(ep.events[1])
    if ep.drift is not None:  # where the drift stood when the episode started
        metrics["drift_position"] = per_ep(state.env_drift[0])
    if wiring.tracker is not None:
        # the detector follows each run's first episode: its windows are logged with that episode
        first = lambda x: jnp.zeros((runs, N, *x.shape[1:]), x.dtype).at[:, 0].set(x)
        metrics["windows"] = jax.tree_util.tree_map(first, ep.windows)
        metrics["n_windows"] = first(ep.n_windows)
    if N == 1:
        metrics = jax.tree_util.tree_map(lambda x: x[:, 0], metrics)
    new = state.replace(agent=agent, tracker=ep.tracker, key=keys[:, 3], episode=state.episode + N)
    if wiring.switch is not None:
        new = new.replace(env_mode=ep.mode)
    if ep.drift is not None:
        new = new.replace(env_drift=ep.drift)
    return new, metrics


def _subgoal_hit_rate(hac: Hac, i: int, rows: Rows, n_rows: Array) -> Array:
    """Fraction of level i's subgoals that level i - 1 reached this episode (batched over runs)."""
    thr = jnp.asarray(hac.levels[i - 1].thresholds)
    hit = within(hac.env.project_subgoal(rows.next_obs[..., : hac.env.obs_dim]), rows.proposed, thr)
    valid = jnp.arange(hac.levels[i].max_rows)[None] < n_rows[:, None]
    return jnp.sum(hit & valid, axis=1) / jnp.maximum(n_rows, 1)


@at_precision
def test_episode(
    hac: Hac, wiring: Wiring, agent: AgentState, tracker_state: PyTree, env_params: PyTree, key: Array, true_mode: Array
):
    """One greedy episode of every run: nothing stored, nothing learned. The detector (if any) scores
    and switches but does not train; its state is returned so a test phase can thread it."""
    modules, context = _inputs(hac, wiring, true_mode)
    ep = collect(
        hac,
        agent,
        env_params,
        key,
        False,
        modules,
        context,
        wiring.tracker,
        tracker_state,
        wiring.moduled_level,
        learn_tracker=False,
    )
    return ep.tracker, {"success": ep.core.success, "length": ep.core.steps, "usage": ep.usage}


def _env_params_for(hac: Hac, mode_set: str, modes: Array) -> PyTree:
    return jax.vmap(lambda m: mode_params(hac.env.mode_table(mode_set), m))(modes)


@partial(jax.jit, static_argnums=(0, 2, 3), donate_argnums=(1,))
def train_chunk(hac: Hac, state: TrainState, n_episodes: int, mode_set: str, modes: Array):
    """Plain HAC: `n_episodes` training episodes per run; `modes` (runs, n_episodes) each episode's mode."""

    def body(s, m):
        return train_episode(hac, Wiring(), s, _env_params_for(hac, mode_set, m), m)

    return jax.lax.scan(body, state, modes.T)


@partial(jax.jit, static_argnums=(0, 3, 4))
def evaluate(hac: Hac, agent: AgentState, key: Array, n_episodes: int, mode_set: str, modes: Array):
    """Plain HAC: `n_episodes` greedy test episodes per run in mode `modes` (runs,); metrics (n_episodes, runs)."""
    params = _env_params_for(hac, mode_set, modes)

    def body(_, k):
        return None, test_episode(hac, Wiring(), agent, None, params, k, modes)[1]

    keys = jax.vmap(lambda k: jax.random.split(k, n_episodes))(key).swapaxes(0, 1)
    return jax.lax.scan(body, None, keys)[1]


def setup(config: TrainConfig) -> Hac:
    """Validated config -> static structure (no compile happens here)."""
    env = make_env(config.env.name, config.env.max_actions, config.env.physics)
    return build(env, config.hac)


def train(config: TrainConfig, seeds: list[int] | tuple[int, ...], modes: Array | None = None):
    """Train one agent per seed for `config.episodes` episodes in one compiled program.

    `modes` (runs, episodes) gives each episode's mode (default: mode 0 throughout). Returns the final
    batched TrainState and per-episode metrics with leaves (episodes, runs).
    """
    if not seeds:
        raise ValueError("train: seeds must be a non-empty sequence of ints")
    hac = setup(config)
    runs = len(seeds)
    if modes is None:
        modes = jnp.zeros((runs, config.episodes), jnp.int32)
    state = jax.vmap(lambda s: init_train_state(hac, jax.random.PRNGKey(s)))(jnp.asarray(seeds))
    return train_chunk(hac, state, config.episodes, config.env.table, modes)
