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

Every level holds a stack of `n_modules` actor-critics and replay rings (1 for plain HAC). The
moduled level of CoHAC acts with, and stores into, the module named by `module_fn` (a detector or
an oracle); plain levels always use module 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cohac_jax import replay
from cohac_jax.config import HacConfig, TrainConfig
from cohac_jax.ddpg import ActorCritic, LevelNets, Transition
from cohac_jax.envs import Env, make_env, mode_params, within

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Static structure
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Level:
    nets: LevelNets
    lo: tuple[float, ...]  # action (or subgoal) bounds
    hi: tuple[float, ...]
    thresholds: tuple[float, ...]  # of this level's goal space
    end_goal_level: bool  # top level: goal space is the end-goal space
    max_rows: int  # attempts one episode can record at this level
    n_modules: int = 1


@dataclass(frozen=True)
class Hac:
    env: Env
    cfg: HacConfig
    levels: tuple[Level, ...]

    @property
    def L(self) -> int:
        return len(self.levels)

    def proj(self, i: int, obs: Array) -> Array:
        """State -> level i's goal space."""
        return self.env.project_end_goal(obs) if self.levels[i].end_goal_level else self.env.project_subgoal(obs)

    def capacity(self, i: int) -> int:
        return self.cfg.buffer_episodes * self.levels[i].max_rows * self.transitions_per_row(i)

    def transitions_per_row(self, i: int) -> int:
        return 1 + self.cfg.her_goals + (1 if i > 0 else 0)


def build(env: Env, cfg: HacConfig, n_modules: tuple[int, ...] | None = None) -> Hac:
    """The level structure of an L-level agent on `env`; `n_modules[i]` actor-critics at level i."""
    L, H = cfg.levels, cfg.horizon
    n_modules = n_modules or (1,) * L
    if len(n_modules) != L:
        raise ValueError(f"n_modules has {len(n_modules)} entries for {L} levels")
    levels = []
    for i in range(L):
        box = env.action_space if i == 0 else env.subgoal_space
        top = i == L - 1
        goal_dim = env.end_goal_dim if top else env.subgoal_dim
        nets = LevelNets(
            obs_dim=env.obs_dim,
            goal_dim=goal_dim,
            action_dim=box.dim,
            half_range=tuple(float(x) for x in box.half_range),
            offset=tuple(float(x) for x in box.center),
            hidden=cfg.hidden,
            q_bound=float(H),
            gamma=cfg.gamma,
            actor_lr=cfg.actor_lr,
            critic_lr=cfg.critic_lr,
            n_critics=2 if cfg.double_q else 1,
            target_networks=cfg.target_networks,
            tau=cfg.tau,
        )
        thresholds = env.end_goal_thresholds if top else env.subgoal_thresholds
        # a training call of level i makes at most H attempts, and is called at most H^(L-1-i) times
        max_rows = min(env.max_actions, H ** (L - i))
        levels.append(Level(nets, box.low, box.high, thresholds, top, max_rows, n_modules[i]))
    return Hac(env, cfg, tuple(levels))


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
@struct.dataclass
class AgentState:
    """Every run's learnable state: per level a module-stacked ActorCritic and replay rings."""

    levels: tuple[ActorCritic, ...]
    buffers: tuple[replay.Buffer, ...]


@struct.dataclass
class TrainState:
    agent: AgentState
    key: Array
    episode: Array  # training episodes done


@struct.dataclass
class Rows:
    """One level's record of an episode: one row per finished attempt (fixed size, masked)."""

    obs: Array
    proposed: Array  # the action (subgoal) the level proposed
    hindsight: Array  # the proposed subgoal if reached, else the subgoal reached
    next_obs: Array
    goal: Array
    achieved: Array  # next_obs projected to this level's goal space
    penalty: Array  # tested subgoal missed after the level below used all H attempts
    seq: Array  # which call (attempt sequence) of the level: HER relabels within it
    module: Array


@struct.dataclass
class Core:
    """The small per-run episode carry."""

    env_state: PyTree
    obs: Array
    goals: tuple[Array, ...]
    actions: tuple[Array, ...]
    start_obs: Array  # (L, obs_dim): state at the start of each level's current attempt
    attempts: Array  # (L,) attempts made in each level's current call
    greedy: Array  # (L,) level acts without noise (a tested subgoal above it, or a test episode)
    next_test: Array  # (L,) the subgoal this level proposed is being tested
    need: Array  # (L,) level chooses a new action at the next step
    seq: Array  # (L,) current call index per level
    n_rows: Array  # (L,)
    steps: Array
    done: Array
    success: Array
    key: Array


def init_agent(hac: Hac, key: Array) -> AgentState:
    keys = jax.random.split(key, hac.L)
    levels, buffers = [], []
    for i, (lv, k) in enumerate(zip(hac.levels, keys, strict=True)):
        levels.append(jax.vmap(lv.nets.init)(jax.random.split(k, lv.n_modules)))
        n = lv.nets
        example = Transition(
            obs=jnp.zeros(n.obs_dim),
            action=jnp.zeros(n.action_dim),
            reward=jnp.zeros(()),
            next_obs=jnp.zeros(n.obs_dim),
            goal=jnp.zeros(n.goal_dim),
            terminal=jnp.zeros(()),
        )
        buffers.append(replay.init(example, hac.capacity(i), lv.n_modules))
    return AgentState(tuple(levels), tuple(buffers))


def init_train_state(hac: Hac, key: Array) -> TrainState:
    k1, k2 = jax.random.split(key)
    return TrainState(init_agent(hac, k1), k2, jnp.zeros((), jnp.int32))


def _empty_rows(hac: Hac) -> tuple[Rows, ...]:
    out = []
    for lv in hac.levels:
        R, n = lv.max_rows, lv.nets
        z = lambda *s, dt=jnp.float32, R=R: jnp.zeros((R, *s), dt)
        out.append(
            Rows(
                obs=z(n.obs_dim),
                proposed=z(n.action_dim),
                hindsight=z(n.action_dim),
                next_obs=z(n.obs_dim),
                goal=z(n.goal_dim),
                achieved=z(n.goal_dim),
                penalty=z(dt=bool),
                seq=z(dt=jnp.int32),
                module=z(dt=jnp.int32),
            )
        )
    return tuple(out)


def init_episode(hac: Hac, env_params: PyTree, key: Array, train: bool) -> Core:
    env, L = hac.env, hac.L
    kg, kr, kc = jax.random.split(key, 3)
    end_goal = env.sample_end_goal(kg) if train else env.test_end_goal(kg)
    env_state = env.reset(env_params, kr, end_goal)
    obs = env.observe(env_state)
    goals = tuple(end_goal if i == L - 1 else jnp.zeros(hac.levels[i].nets.goal_dim) for i in range(L))
    actions = tuple(jnp.zeros(lv.nets.action_dim) for lv in hac.levels)
    falses = jnp.zeros((L,), bool)
    ints = jnp.zeros((L,), jnp.int32)
    return Core(
        env_state=env_state,
        obs=obs,
        goals=goals,
        actions=actions,
        start_obs=jnp.zeros((L, env.obs_dim)),
        attempts=ints,
        greedy=falses.at[L - 1].set(not train),
        next_test=falses,
        need=jnp.ones((L,), bool),
        seq=ints.at[: L - 1].set(-1),
        n_rows=ints,
        steps=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), bool),
        success=jnp.zeros((), bool),
        key=kc,
    )


# ----------------------------------------------------------------------------------------------
# One primitive step of one run
# ----------------------------------------------------------------------------------------------
def _module_params(tree: PyTree, m: Array | int) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[m], tree)


def _explore(hac: Hac, i: int, key: Array, greedy_action: Array) -> Array:
    """HAC's exploration: a uniform random action w.p. eps, else Gaussian noise scaled to half-ranges."""
    lv, cfg = hac.levels[i], hac.cfg
    lo, hi = jnp.asarray(lv.lo), jnp.asarray(lv.hi)
    k1, k2, k3 = jax.random.split(key, 3)
    uniform = jax.random.uniform(k1, lo.shape, jnp.float32, lo, hi)
    noise = cfg.noise * (hi - lo) / 2.0 * jax.random.normal(k2, lo.shape)
    noisy = jnp.clip(greedy_action + noise, lo, hi)
    return jnp.where(jax.random.uniform(k3) < cfg.random_action_prob, uniform, noisy)


def step(hac: Hac, agent: AgentState, env_params: PyTree, module: Array, core: Core, rows, train: bool):
    """One primitive action of one run. `module[i]` is the module level i acts and stores with.

    Returns the new (core, rows) and the primitive transition (obs, action, next_obs) for a detector.
    """
    L, H, cfg, env = hac.L, hac.cfg.horizon, hac.cfg, hac.env
    key, *keys = jax.random.split(core.key, 2 * L + 1)
    goals, actions = list(core.goals), list(core.actions)
    attempts, greedy, next_test = core.attempts, core.greedy, core.next_test
    seq, start_obs, obs = core.seq, core.start_obs, core.obs

    # 1. top-down: each level that needs an action chooses one; a new subgoal opens a call below it
    for i in reversed(range(L)):
        if i < L - 1:
            new_call = core.need[i + 1]
            goals[i] = jnp.where(new_call, actions[i + 1], goals[i])
            attempts = attempts.at[i].set(jnp.where(new_call, 0, attempts[i]))
            greedy = greedy.at[i].set(jnp.where(new_call, next_test[i + 1] | (not train), greedy[i]))
            seq = seq.at[i].add(new_call.astype(jnp.int32))
        nets = hac.levels[i].nets
        a = nets.act(_module_params(agent.levels[i].actor, module[i]), obs, goals[i])
        if train:
            a = jnp.where(greedy[i], a, _explore(hac, i, keys[2 * i], a))
            test_it = greedy[i] | (jax.random.uniform(keys[2 * i + 1]) < cfg.subgoal_test_prob)
            next_test = next_test.at[i].set(jnp.where(core.need[i], test_it, next_test[i]))
        actions[i] = jnp.where(core.need[i], a, actions[i])
        start_obs = start_obs.at[i].set(jnp.where(core.need[i], obs, start_obs[i]))

    # 2. the primitive action
    env_state = env.step(env_params, core.env_state, actions[0])
    next_obs = env.observe(env_state)
    steps = core.steps + 1

    # 3. which goals are reached (every level's, after every primitive action)
    achieved = jnp.stack(
        [within(hac.proj(i, next_obs), goals[i], jnp.asarray(hac.levels[i].thresholds)) for i in range(L)]
    )
    reached_here_or_above = jnp.flip(jnp.cumsum(jnp.flip(achieved.astype(jnp.int32)))) > 0
    out_of_budget = steps >= env.max_actions

    # 4. bottom-up: finished attempts are recorded; a level's call ends on its goal, a goal above,
    #    the budget, or H attempts (the top level of a test episode ignores H: it runs to the budget)
    rows = list(rows)
    completes, maxed_below = jnp.ones((), bool), jnp.zeros((), bool)
    ended = []
    for i in range(L):
        attempts = attempts.at[i].add(completes.astype(jnp.int32))
        if train:
            if i == 0:
                hindsight = actions[0]
            else:
                hindsight = jnp.where(achieved[i - 1], actions[i], env.project_subgoal(next_obs))
            row = Rows(
                obs=start_obs[i],
                proposed=actions[i],
                hindsight=hindsight,
                next_obs=next_obs,
                goal=goals[i],
                achieved=hac.proj(i, next_obs),
                penalty=(i > 0) & next_test[i] & maxed_below,
                seq=seq[i],
                module=module[i],
            )
            record = completes & ~core.done
            idx = jnp.where(record, core.n_rows[i], hac.levels[i].max_rows)  # out of range: dropped
            rows[i] = jax.tree_util.tree_map(lambda buf, x, idx=idx: buf.at[idx].set(x, mode="drop"), rows[i], row)
        limit = attempts[i] >= H
        if i == L - 1 and not train:
            limit = jnp.zeros((), bool)
        end_i = completes & (reached_here_or_above[i] | out_of_budget | limit)
        maxed_below = end_i & (attempts[i] >= H) & ~achieved[i]
        completes = end_i
        ended.append(end_i)
    ended = jnp.stack(ended)
    n_rows = core.n_rows + (jnp.concatenate([jnp.ones((1,), bool), ended[:-1]]) & train).astype(jnp.int32)

    new = Core(
        env_state=env_state,
        obs=next_obs,
        goals=tuple(goals),
        actions=tuple(actions),
        start_obs=start_obs,
        attempts=attempts,
        greedy=greedy,
        next_test=next_test,
        need=jnp.concatenate([jnp.ones((1,), bool), ended[:-1]]),
        seq=seq,
        n_rows=n_rows,
        steps=steps,
        done=ended[L - 1],
        success=core.success | achieved[L - 1],
        key=key,
    )
    # a finished run stands still (its row writes were already masked)
    new = jax.tree_util.tree_map(lambda n, o: jnp.where(core.done, o, n), new, core)
    return new, tuple(rows), (obs, actions[0], next_obs)


# ----------------------------------------------------------------------------------------------
# One episode for a batch of runs
# ----------------------------------------------------------------------------------------------
ModuleFn = Callable[[PyTree, tuple], tuple[PyTree, Array]]


def collect(hac: Hac, agent: AgentState, env_params: PyTree, key: Array, train: bool, modules: Array | None = None):
    """Run one episode for every run of the batch (leading axis of all inputs).

    `modules` (runs, L) fixes the module each level uses this episode (0 for plain HAC; the true mode
    for an oracle). Returns (core, rows): final per-run episode state and the recorded rows.
    """
    runs = key.shape[0]
    modules = jnp.zeros((runs, hac.L), jnp.int32) if modules is None else modules
    core = jax.vmap(lambda p, k: init_episode(hac, p, k, train))(env_params, key)
    rows = jax.vmap(lambda _: _empty_rows(hac))(jnp.arange(runs)) if train else tuple(() for _ in hac.levels)

    def body(carry):
        core, rows = carry
        core, rows, _ = jax.vmap(lambda a, p, m, c, r: step(hac, a, p, m, c, r, train))(
            agent, env_params, modules, core, rows
        )
        return core, rows

    return jax.lax.while_loop(lambda c: jnp.any(~c[0].done), body, (core, rows))


# ----------------------------------------------------------------------------------------------
# Rows -> transitions -> replay rings
# ----------------------------------------------------------------------------------------------
def expand(hac: Hac, i: int, rows: Rows, n_rows: Array, key: Array):
    """Level i's transitions of one episode: hindsight action, penalty and hindsight-goal copies.

    Returns (transitions with leading axis T, valid mask (T,), module (T,)).
    """
    lv, cfg = hac.levels[i], hac.cfg
    R, n, thr = lv.max_rows, cfg.her_goals, jnp.asarray(lv.thresholds)
    valid = jnp.arange(R) < n_rows
    reward = lambda ach, g: jnp.where(within(ach, g, thr), 0.0, -1.0)
    terminal = lambda ach, g: within(ach, g, thr).astype(jnp.float32)

    # hindsight action transitions, with the level's own goal
    hind = Transition(
        rows.obs,
        rows.hindsight,
        reward(rows.achieved, rows.goal),
        rows.next_obs,
        rows.goal,
        terminal(rows.achieved, rows.goal),
    )
    parts, masks = [hind], [valid]

    # subgoal-testing penalty: the proposed subgoal, -H, terminal
    if i > 0:
        pen = Transition(
            rows.obs,
            rows.proposed,
            jnp.full((R,), -float(cfg.horizon)),
            rows.next_obs,
            rows.goal,
            jnp.ones((R,)),
        )
        parts.append(pen)
        masks.append(valid & rows.penalty)

    # hindsight goals: per attempt sequence, (n - 1) achieved states at random plus the last one;
    # every transition of the sequence is relabelled with each (HAC's finalize_goal_replay)
    seq = jnp.where(valid, rows.seq, R)
    seq_len = jax.ops.segment_sum(valid.astype(jnp.int32), seq, num_segments=R + 1)[:R]
    seq_start = jnp.cumsum(seq_len) - seq_len
    u = jax.random.uniform(key, (R, n))
    k = jnp.arange(n)
    for_seq = jnp.where(
        k[None] == n - 1, seq_len[:, None] - 1, jnp.floor(u * seq_len[:, None]).astype(jnp.int32)
    )  # (R, n) offsets per sequence
    n_goals = jnp.minimum(n, seq_len)  # a short sequence gets fewer goals (len - 1 random + last)
    goal_ok = (k[None] == n - 1) | (k[None] < n_goals[:, None] - 1)
    rseq = jnp.clip(rows.seq, 0, R - 1)
    goal_idx = seq_start[rseq][:, None] + for_seq[rseq]  # (R, n)
    her_goal = rows.achieved[jnp.clip(goal_idx, 0, R - 1)]  # (R, n, goal_dim)
    for j in range(n):
        g = her_goal[:, j]
        parts.append(
            Transition(
                rows.obs,
                rows.hindsight,
                reward(rows.achieved, g),
                rows.next_obs,
                g,
                terminal(rows.achieved, g),
            )
        )
        masks.append(valid & goal_ok[rseq, j])

    cat = lambda *xs: jnp.concatenate(xs, axis=0)
    trans = jax.tree_util.tree_map(cat, *parts)
    mask = cat(*masks)
    module = jnp.tile(rows.module, len(parts))
    return trans, mask, module


def store(hac: Hac, agent: AgentState, rows: tuple[Rows, ...], n_rows: Array, key: Array) -> AgentState:
    """Write one run's episode into its replay rings."""
    keys = jax.random.split(key, hac.L)
    buffers = []
    for i in range(hac.L):
        trans, mask, module = expand(hac, i, rows[i], n_rows[i], keys[i])
        buffers.append(replay.add(agent.buffers[i], trans, mask, module))
    return agent.replace(buffers=tuple(buffers))


# ----------------------------------------------------------------------------------------------
# Learning
# ----------------------------------------------------------------------------------------------
def learn(hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array) -> tuple[AgentState, dict]:
    """`updates_per_episode` minibatch updates of every level of one run, fused into one scan.

    `trains[i]` (n_modules,) masks which modules of level i train (those that collected this episode);
    a module trains only once its ring holds a batch.
    """
    cfg = hac.cfg
    ready = tuple(t & (b.size >= cfg.batch_size) for t, b in zip(trains, agent.buffers, strict=True))

    def one_update(levels, k):
        ks = jax.random.split(k, hac.L)
        new, metrics = [], {}
        for i, lv in enumerate(hac.levels):
            buf = agent.buffers[i]
            mk = jax.random.split(ks[i], lv.n_modules)
            batch = jax.vmap(lambda kk, m, buf=buf: replay.sample(buf, kk, cfg.batch_size, m))(
                mk, jnp.arange(lv.n_modules)
            )
            upd, m = jax.vmap(lv.nets.update)(levels[i], batch)
            keep = ready[i]
            new.append(
                jax.tree_util.tree_map(
                    lambda n, o, keep=keep: jnp.where(keep.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), upd, levels[i]
                )
            )
            w = jnp.maximum(jnp.sum(keep), 1)
            for name, v in m.items():
                metrics[f"{name}_{i}"] = jnp.sum(jnp.where(keep, v, 0.0)) / w
        return tuple(new), metrics

    levels, metrics = jax.lax.scan(one_update, agent.levels, jax.random.split(key, cfg.updates_per_episode))
    metrics = jax.tree_util.tree_map(lambda x: x.mean(0) if x.shape[0] else jnp.zeros(()), metrics)
    return agent.replace(levels=levels), metrics


# ----------------------------------------------------------------------------------------------
# Episodes and compiled programs
# ----------------------------------------------------------------------------------------------
def train_episode(hac: Hac, state: TrainState, env_params: PyTree, modules: Array | None = None):
    """One training episode of every run (batched state): collect, store, learn."""
    keys = jax.vmap(lambda k: jax.random.split(k, 4))(state.key)
    core, rows = collect(hac, state.agent, env_params, keys[:, 0], train=True, modules=modules)
    agent = jax.vmap(lambda a, r, n, k: store(hac, a, r, n, k))(state.agent, rows, core.n_rows, keys[:, 1])
    pre = state.episode < hac.cfg.pretrain_episodes  # (runs,)

    def trains_of(rows_run, n_rows, p):
        # a module trains after an episode only if it collected transitions in it
        out = []
        for i, lv in enumerate(hac.levels):
            valid = (jnp.arange(lv.max_rows) < n_rows[i]).astype(jnp.int32)
            collected = jax.ops.segment_sum(valid, rows_run[i].module, num_segments=lv.n_modules) > 0
            out.append(collected & ~p)
        return tuple(out)

    trains = jax.vmap(trains_of)(rows, core.n_rows, pre)
    agent, losses = jax.vmap(lambda a, t, k: learn(hac, a, t, k))(agent, trains, keys[:, 2])
    metrics = {
        "success": core.success,
        "length": core.steps,
        **{f"rows_{i}": core.n_rows[:, i] for i in range(hac.L)},
        **{f"buffer_{i}": agent.buffers[i].size.sum(axis=-1) for i in range(hac.L)},
        **losses,
    }
    return TrainState(agent, keys[:, 3], state.episode + 1), metrics


def test_episode(hac: Hac, agent: AgentState, env_params: PyTree, key: Array, modules: Array | None = None):
    """One greedy episode of every run: nothing stored, nothing learned."""
    core, _ = collect(hac, agent, env_params, key, train=False, modules=modules)
    return {"success": core.success, "length": core.steps}


def _env_params_for(hac: Hac, mode_set: str, modes: Array) -> PyTree:
    return jax.vmap(lambda m: mode_params(hac.env.mode_table(mode_set), m))(modes)


@partial(jax.jit, static_argnums=(0, 2, 3), donate_argnums=(1,))
def train_chunk(hac: Hac, state: TrainState, n_episodes: int, mode_set: str, modes: Array):
    """`n_episodes` training episodes for every run; `modes` (runs, n_episodes) is each episode's mode."""

    def body(s, m):
        return train_episode(hac, s, _env_params_for(hac, mode_set, m))

    return jax.lax.scan(body, state, modes.T)


@partial(jax.jit, static_argnums=(0, 3, 4))
def evaluate(hac: Hac, agent: AgentState, key: Array, n_episodes: int, mode_set: str, modes: Array):
    """`n_episodes` greedy test episodes per run, in mode `modes` (runs,); metrics (n_episodes, runs)."""
    params = _env_params_for(hac, mode_set, modes)

    def body(_, k):
        return None, test_episode(hac, agent, params, k)

    keys = jax.vmap(lambda k: jax.random.split(k, n_episodes))(key).swapaxes(0, 1)
    return jax.lax.scan(body, None, keys)[1]


def setup(config: TrainConfig) -> Hac:
    """Validated config -> static structure (no compile happens here)."""
    env = make_env(config.env.name, config.env.max_actions)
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
    return train_chunk(hac, state, config.episodes, config.env.modes, modes)
