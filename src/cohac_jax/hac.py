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

from dataclasses import dataclass
from functools import partial, wraps
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from cohac_jax import replay
from cohac_jax.config import HacConfig, TrainConfig
from cohac_jax.ddpg import ActorCritic, DdpgHyper, LevelNets, Transition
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
    context_dim: int = 0  # extra input appended to the state (the onehot agent's true mode)
    goal_input: bool = True  # False: the networks do not see the goal (flat DDPG)
    dense: bool = False  # extrinsic dense reward, no hindsight goals (flat DDPG)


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
        env = self.env
        return env.project_end_goal(obs) if self.levels[i].end_goal_level else env.project_subgoal(obs)

    def goal_dim(self, i: int) -> int:
        return self.env.end_goal_dim if self.levels[i].end_goal_level else self.env.subgoal_dim

    def capacity(self, i: int) -> int:
        return self.cfg.buffer_episodes * self.levels[i].max_rows * self.transitions_per_row(i)

    def transitions_per_row(self, i: int) -> int:
        if self.levels[i].dense:
            return 1
        return 1 + self.cfg.her_goals + (1 if i > 0 else 0)


def build(
    env: Env,
    cfg: HacConfig,
    n_modules: tuple[int, ...] | None = None,
    context_dims: tuple[int, ...] | None = None,
    dense_flat: bool = False,
) -> Hac:
    """The level structure of an L-level agent on `env`.

    `n_modules[i]` actor-critics (and replay rings) at level i; `context_dims[i]` extra inputs at level
    i; `dense_flat` makes the single level of a 1-level agent an extrinsic-reward DDPG without goal input.
    """
    L, H = cfg.levels, cfg.horizon
    n_modules = n_modules or (1,) * L
    context_dims = context_dims or (0,) * L
    if len(n_modules) != L or len(context_dims) != L:
        raise ValueError(f"n_modules {n_modules} / context_dims {context_dims} need {L} entries (one per level)")
    if dense_flat and L != 1:
        raise ValueError(f"dense_flat needs a 1-level agent, got levels={L}")
    levels = []
    for i in range(L):
        box = env.action_space if i == 0 else env.subgoal_space
        top = i == L - 1
        goal_dim = env.end_goal_dim if top else env.subgoal_dim
        nets = LevelNets(
            obs_dim=env.obs_dim + context_dims[i],
            goal_dim=0 if dense_flat else goal_dim,
            action_dim=box.dim,
            half_range=tuple(float(x) for x in box.half_range),
            offset=tuple(float(x) for x in box.center),
            hidden=cfg.hidden,
            q_bound=None if dense_flat else float(H),
            n_critics=2 if cfg.double_q else 1,
            target_networks=cfg.target_networks,
        )
        thresholds = env.end_goal_thresholds if top else env.subgoal_thresholds
        # a training call of level i makes at most H attempts, and is called at most H^(L-1-i) times
        max_rows = min(env.max_actions, H ** (L - i))
        levels.append(
            Level(
                nets,
                box.low,
                box.high,
                thresholds,
                top,
                max_rows,
                n_modules[i],
                context_dims[i],
                not dense_flat,
                dense_flat,
            )
        )
    return Hac(env, cfg, tuple(levels))


# `hac.matmul_precision = None` per backend, by measurement (docs/performance.md, "Matmul precision"): on the
# CPU the three run at the same speed (XLA's CPU dots compute in float32 whatever is asked); on an H200 true
# float32 is 1.25x slower than tf32, which is JAX's own default there, and bfloat16 gains nothing at these shapes
MATMUL_DEFAULTS = {"cpu": "float32", "gpu": "tf32", "cuda": "tf32", "rocm": "tf32"}
# JAX's names; bfloat16 as the algorithm preset, since JAX's "bfloat16" precision runs as TF32 on NVIDIA GPUs
_JAX_PRECISION = {"float32": "float32", "tf32": "tensorfloat32", "bfloat16": "BF16_BF16_F32"}


def matmul_precision(cfg: HacConfig) -> str:
    """`cfg.matmul_precision` resolved for the default backend."""
    return cfg.matmul_precision or MATMUL_DEFAULTS.get(jax.default_backend(), "float32")


def _at_precision(fn):
    """Trace `fn(hac, ...)` with every matmul (acting, updates) at the config's precision."""

    @wraps(fn)
    def traced(hac: Hac, *args, **kwargs):
        with jax.default_matmul_precision(_JAX_PRECISION[matmul_precision(hac.cfg)]):
            return fn(hac, *args, **kwargs)

    return traced


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
# HacConfig fields that are traced per run (a population varies them without recompiling)
HYPER_FIELDS = ("actor_lr", "critic_lr", "gamma", "tau", "noise", "random_action_prob", "subgoal_test_prob")


@struct.dataclass
class HacHyper:
    """One run's numeric HAC hyper-parameters: float32 scalars in the state, not static config."""

    ddpg: DdpgHyper
    noise: Array
    random_action_prob: Array
    subgoal_test_prob: Array

    @classmethod
    def of(cls, cfg: HacConfig) -> HacHyper:
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(
            DdpgHyper.of(cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.tau),
            f(cfg.noise),
            f(cfg.random_action_prob),
            f(cfg.subgoal_test_prob),
        )


@struct.dataclass
class AgentState:
    """Every run's learnable state: per level a module-stacked ActorCritic and replay rings, and the run's
    numeric hyper-parameters."""

    levels: tuple[ActorCritic, ...]
    buffers: tuple[replay.Buffer, ...]
    hp: HacHyper


@struct.dataclass
class TrainState:
    agent: AgentState
    key: Array
    episode: Array  # training episodes done
    tracker: PyTree = None  # context-detector state (None without one)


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
    start_obs: tuple[Array, ...]  # each level's input state at the start of its current attempt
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
    return AgentState(tuple(levels), tuple(buffers), HacHyper.of(hac.cfg))


def init_train_state(hac: Hac, key: Array) -> TrainState:
    k1, k2 = jax.random.split(key)
    return TrainState(init_agent(hac, k1), k2, jnp.zeros((), jnp.int32))


def _row_widths(hac: Hac, i: int) -> tuple[int, ...]:
    """Widths of level i's `Rows` fields in a packed row, in field order."""
    n, g = hac.levels[i].nets, hac.goal_dim(i)
    return (n.obs_dim, n.action_dim, n.action_dim, n.obs_dim, g, g, 1, 1, 1)


def _pack_row(row: Rows) -> Array:
    """One attempt's record as one float32 vector (penalty, seq and module as exact small floats), so an episode's
    row is one scatter per level instead of one per field."""
    f = lambda x: jnp.atleast_1d(x).astype(jnp.float32)
    return jnp.concatenate(
        [
            f(x)
            for x in (
                row.obs,
                row.proposed,
                row.hindsight,
                row.next_obs,
                row.goal,
                row.achieved,
                row.penalty,
                row.seq,
                row.module,
            )
        ]
    )


def _unpack_rows(hac: Hac, i: int, packed: Array) -> Rows:
    """Packed rows (..., R, width) -> `Rows` (leading axes kept)."""
    ends = [0]
    for w in _row_widths(hac, i):
        ends.append(ends[-1] + w)
    cols = [packed[..., a:b] for a, b in zip(ends[:-1], ends[1:], strict=True)]
    obs, proposed, hindsight, next_obs, goal, achieved, penalty, seq, module = cols
    return Rows(
        obs,
        proposed,
        hindsight,
        next_obs,
        goal,
        achieved,
        penalty[..., 0] > 0.5,
        seq[..., 0].astype(jnp.int32),
        module[..., 0].astype(jnp.int32),
    )


def _empty_rows(hac: Hac) -> tuple[Array, ...]:
    """One run's packed episode rows: per level (max_rows, width) zeros (unpacked: all fields zero / False)."""
    return tuple(jnp.zeros((lv.max_rows, sum(_row_widths(hac, i))), jnp.float32) for i, lv in enumerate(hac.levels))


def init_episode(hac: Hac, env_params: PyTree, key: Array, train: bool) -> Core:
    env, L = hac.env, hac.L
    kg, kr, kc = jax.random.split(key, 3)
    end_goal = env.sample_end_goal(kg) if train else env.test_end_goal(kg)
    env_state = env.reset(env_params, kr, end_goal)
    obs = env.observe(env_state)
    goals = tuple(end_goal if i == L - 1 else jnp.zeros(hac.goal_dim(i)) for i in range(L))
    actions = tuple(jnp.zeros(lv.nets.action_dim) for lv in hac.levels)
    falses = jnp.zeros((L,), bool)
    ints = jnp.zeros((L,), jnp.int32)
    return Core(
        env_state=env_state,
        obs=obs,
        goals=goals,
        actions=actions,
        start_obs=tuple(jnp.zeros(lv.nets.obs_dim) for lv in hac.levels),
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


def _draws(hac: Hac, keys: list[Array]) -> list[tuple[Array, Array, Array, Array]]:
    """Every level's random numbers of one training step, drawn in a few batched calls.

    Level i's draws are those of HAC's exploration from `keys[2 i]` (split in three: a uniform action, Gaussian
    noise, the eps coin) and its subgoal-test coin from `keys[2 i + 1]`: the same keys and values as one call per
    draw (a vmap of a draw over keys gives the per-key values bit for bit), in 4-6 random-bit computations per
    step instead of 5 per level (on a CPU each is a loop; on a GPU each is a kernel)."""
    L = hac.L
    ks = jnp.stack(keys)
    sub = jax.vmap(lambda k: jax.random.split(k, 3))(ks[0::2])  # (L, 3, key)
    coins = jax.vmap(jax.random.uniform)(jnp.concatenate([sub[:, 2], ks[1::2]]))  # eps coins, then test coins
    uniform, normal = [None] * L, [None] * L
    shapes: dict[int, list[int]] = {}
    for i, lv in enumerate(hac.levels):
        shapes.setdefault(len(lv.lo), []).append(i)
    for d, idx in shapes.items():  # levels whose actions have the same size share one call per draw
        lo = jnp.asarray([hac.levels[i].lo for i in idx], jnp.float32)
        hi = jnp.asarray([hac.levels[i].hi for i in idx], jnp.float32)
        u = jax.vmap(lambda k, lo, hi, d=d: jax.random.uniform(k, (d,), jnp.float32, lo, hi))(sub[idx, 0], lo, hi)
        n = jax.vmap(lambda k, d=d: jax.random.normal(k, (d,)))(sub[idx, 1])
        for j, i in enumerate(idx):
            uniform[i], normal[i] = u[j], n[j]
    return [(uniform[i], normal[i], coins[i], coins[L + i]) for i in range(L)]


def _explore(hac: Hac, hp: HacHyper, i: int, draws: tuple[Array, Array, Array, Array], greedy_action: Array) -> Array:
    """HAC's exploration: a uniform random action w.p. eps, else Gaussian noise scaled to half-ranges."""
    lv = hac.levels[i]
    lo, hi = jnp.asarray(lv.lo), jnp.asarray(lv.hi)
    uniform, normal, coin, _ = draws
    noise = hp.noise * (hi - lo) / 2.0 * normal
    noisy = jnp.clip(greedy_action + noise, lo, hi)
    return jnp.where(coin < hp.random_action_prob, uniform, noisy)


def step(hac: Hac, agent: AgentState, env_params: PyTree, module: Array, context: Array, core: Core, rows, train: bool):
    """One primitive action of one run. `module[i]` is the module level i acts and stores with;
    `context` is appended to the state of levels with a context input.

    Returns the new (core, rows) and the primitive transition (obs, action, next_obs) for a detector.
    """
    L, H, env = hac.L, hac.cfg.horizon, hac.env
    key, *keys = jax.random.split(core.key, 2 * L + 1)
    draws = _draws(hac, keys) if train else None
    goals, actions, start_obs = list(core.goals), list(core.actions), list(core.start_obs)
    attempts, greedy, next_test = core.attempts, core.greedy, core.next_test
    seq, obs = core.seq, core.obs

    def level_input(i: int, o: Array) -> Array:
        c = hac.levels[i].context_dim
        return jnp.concatenate([o, context[:c]]) if c else o

    # 1. top-down: each level that needs an action chooses one; a new subgoal opens a call below it
    for i in reversed(range(L)):
        lv = hac.levels[i]
        if i < L - 1:
            new_call = core.need[i + 1]
            goals[i] = jnp.where(new_call, actions[i + 1], goals[i])
            attempts = attempts.at[i].set(jnp.where(new_call, 0, attempts[i]))
            greedy = greedy.at[i].set(jnp.where(new_call, next_test[i + 1] | (not train), greedy[i]))
            seq = seq.at[i].add(new_call.astype(jnp.int32))
        x = level_input(i, obs)
        g = goals[i] if lv.goal_input else goals[i][:0]
        a = lv.nets.act(_module_params(agent.levels[i].actor, module[i]), x, g)
        if train:
            a = jnp.where(greedy[i], a, _explore(hac, agent.hp, i, draws[i], a))
            test_it = greedy[i] | (draws[i][3] < agent.hp.subgoal_test_prob)
            next_test = next_test.at[i].set(jnp.where(core.need[i], test_it, next_test[i]))
        actions[i] = jnp.where(core.need[i], a, actions[i])
        start_obs[i] = jnp.where(core.need[i], x, start_obs[i])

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
                next_obs=level_input(i, next_obs),
                goal=goals[i],
                achieved=hac.proj(i, next_obs),
                penalty=(i > 0) & next_test[i] & maxed_below,
                seq=seq[i],
                module=module[i],
            )
            record = completes & ~core.done
            idx = jnp.where(record, core.n_rows[i], hac.levels[i].max_rows)  # out of range: dropped
            rows[i] = rows[i].at[idx].set(_pack_row(row), mode="drop")
        limit = attempts[i] >= H
        if i == L - 1 and not train:
            limit = jnp.zeros((), bool)
        end_i = completes & (reached_here_or_above[i] | out_of_budget | limit)
        maxed_below = end_i & (attempts[i] >= H) & ~achieved[i]
        completes = end_i
        ended.append(end_i)
    ended = jnp.stack(ended)
    finished_below = jnp.concatenate([jnp.ones((1,), bool), ended[:-1]])  # level i finished an attempt

    new = Core(
        env_state=env_state,
        obs=next_obs,
        goals=tuple(goals),
        actions=tuple(actions),
        start_obs=tuple(start_obs),
        attempts=attempts,
        greedy=greedy,
        next_test=next_test,
        need=finished_below,
        seq=seq,
        n_rows=core.n_rows + (finished_below & train).astype(jnp.int32),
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
class Tracker(Protocol):
    """What HAC needs of a context detector (single-run functions; `collect` vmaps them)."""

    n_modules: int
    window: int  # primitive transitions per detector window

    def observe(
        self, state: PyTree, obs: Array, action: Array, next_obs: Array, valid: Array, record: bool
    ) -> PyTree: ...

    def window_full(self, state: PyTree) -> Array: ...

    def update(self, state: PyTree, key: Array) -> PyTree: ...

    def active(self, state: PyTree) -> Array: ...

    def window_record(self, state: PyTree) -> dict[str, Array]: ...


@struct.dataclass
class Episode:
    core: Core  # final per-run episode state (steps, success, n_rows, ...)
    rows: tuple  # per level Rows (training episodes only)
    tracker: PyTree  # detector state after the episode (None without one)
    usage: Array  # (runs, n_modules) primitive steps the moduled level spent in each module
    windows: PyTree  # per-run log of the detector windows closed in this episode (None without one)
    n_windows: Array  # (runs,)


def collect(
    hac: Hac,
    agent: AgentState,
    env_params: PyTree,
    key: Array,
    train: bool,
    modules: Array | None = None,
    context: Array | None = None,
    tracker: Tracker | None = None,
    tracker_state: PyTree = None,
    moduled_level: int = 0,
    learn_tracker: bool = True,
    n_envs: int = 1,
) -> Episode:
    """Run one episode for every run of the batch (leading axis of all inputs).

    `n_envs` > 1: the batch is runs x n_envs episodes (run-major), collected side by side by each run's
    agent; the detector state is per run (leading axis runs) and follows each run's first episode, whose
    active module every episode of the run acts with (they share one mode).

    `modules` (runs, L) fixes the module each level uses (0 for plain HAC; the true mode for an
    oracle). With a `tracker`, the moduled level follows the detector's active module step by step; the
    detector scores every primitive transition, and (when `learn_tracker`) closes its windows inside
    the loop: the window update runs under a batch-level `cond`, so it costs nothing on steps where
    no run's window is full.
    """
    runs = key.shape[0]  # episodes in the batch (runs x n_envs)
    n_runs = runs // n_envs
    lead = lambda x: x.reshape(n_runs, n_envs, *x.shape[1:])[:, 0]  # each run's first episode
    modules = jnp.zeros((runs, hac.L), jnp.int32) if modules is None else modules
    context = jnp.zeros((runs, 0)) if context is None else context
    n_mod = hac.levels[moduled_level].n_modules
    # only the networks enter the loop: a replay ring closed over by the while loop would be copied when it
    # is updated in place after the episode
    agent = AgentState(agent.levels, (), agent.hp)
    core = jax.vmap(lambda p, k: init_episode(hac, p, k, train))(env_params, key)
    rows = jax.vmap(lambda _: _empty_rows(hac))(jnp.arange(runs)) if train else tuple(() for _ in hac.levels)
    usage = jnp.zeros((runs, n_mod), jnp.int32)
    if tracker is not None and learn_tracker:
        W = hac.env.max_actions // tracker.window + 2  # windows one episode can close
        example = tracker.window_record(jax.tree_util.tree_map(lambda x: x[0], tracker_state))
        windows = jax.tree_util.tree_map(lambda x: jnp.zeros((n_runs, W, *jnp.shape(x)), jnp.result_type(x)), example)
    else:
        windows = None
    tkeys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(lead(key))

    def current_modules(ts):
        if tracker is None:
            return modules
        return modules.at[:, moduled_level].set(jnp.repeat(jax.vmap(tracker.active)(ts), n_envs, axis=0))

    def one_step(carry):
        core, rows, ts, usage, windows, n_windows, it = carry
        running = ~core.done
        mods = current_modules(ts)
        usage = usage + jax.nn.one_hot(mods[:, moduled_level], n_mod, dtype=jnp.int32) * running[:, None]
        core, rows, (o, a, o2) = jax.vmap(lambda *x: step(hac, *x, train))(agent, env_params, mods, context, core, rows)
        if tracker is not None:
            ts = jax.vmap(lambda *x: tracker.observe(*x, record=learn_tracker))(
                ts, lead(o), lead(a), lead(o2), lead(running)
            )
            if learn_tracker:
                full = jax.vmap(tracker.window_full)(ts)

                def close_windows(args):
                    ts, windows, n_windows = args
                    ks = jax.vmap(lambda k: jax.random.fold_in(k, it))(tkeys)
                    upd = jax.vmap(tracker.update)(ts, ks)
                    pick = lambda n, o: jnp.where(full.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)
                    ts = jax.tree_util.tree_map(pick, upd, ts)
                    rec = jax.vmap(tracker.window_record)(ts)
                    idx = jnp.where(full, n_windows, windows_cap)
                    windows = jax.tree_util.tree_map(
                        lambda w, r: jax.vmap(lambda wi, ri, ii: wi.at[ii].set(ri, mode="drop"))(w, r, idx),
                        windows,
                        rec,
                    )
                    return ts, windows, n_windows + full.astype(jnp.int32)

                ts, windows, n_windows = jax.lax.cond(
                    jnp.any(full), close_windows, lambda args: args, (ts, windows, n_windows)
                )
        return core, rows, ts, usage, windows, n_windows, it + 1

    def body(carry):
        # several primitive steps per iteration: one loop predicate (a device-to-host copy on a GPU) per k steps;
        # a finished run stands still, so the extra steps at the end change nothing
        for _ in range(hac.cfg.steps_per_iteration):
            carry = one_step(carry)
        return carry

    windows_cap = 0 if windows is None else jax.tree_util.tree_leaves(windows)[0].shape[1]
    init = (core, rows, tracker_state, usage, windows, jnp.zeros((n_runs,), jnp.int32), jnp.zeros((), jnp.int32))
    core, rows, ts, usage, windows, n_windows, _ = jax.lax.while_loop(lambda c: jnp.any(~c[0].done), body, init)
    if train:
        rows = tuple(_unpack_rows(hac, i, r) for i, r in enumerate(rows))
    return Episode(core, rows, ts, usage, windows, n_windows)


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
    reached = lambda ach, g: within(ach, g, thr).astype(jnp.float32)
    net_goal = (lambda g: g) if lv.goal_input else (lambda g: g[..., :0])

    if lv.dense:
        # flat DDPG: the env's extrinsic reward; the episode's end (the goal region) is terminal
        raw_next = rows.next_obs[:, : hac.env.obs_dim]
        r = hac.env.dense_reward(raw_next, rows.hindsight, rows.goal)
        t = Transition(
            rows.obs, rows.hindsight, r, rows.next_obs, net_goal(rows.goal), reached(rows.achieved, rows.goal)
        )
        return t, valid, rows.module

    # hindsight action transitions, with the level's own goal
    term = reached(rows.achieved, rows.goal)
    parts = [Transition(rows.obs, rows.hindsight, term - 1.0, rows.next_obs, rows.goal, term)]
    masks = [valid]

    # subgoal-testing penalty: the proposed subgoal, -H, terminal
    if i > 0:
        penalty = jnp.full((R,), -float(cfg.horizon))
        parts.append(Transition(rows.obs, rows.proposed, penalty, rows.next_obs, rows.goal, jnp.ones((R,))))
        masks.append(valid & rows.penalty)

    # hindsight goals: per attempt sequence, (n - 1) achieved states at random plus the last one;
    # every transition of the sequence is relabelled with each (HAC's finalize_goal_replay)
    seq = jnp.where(valid, rows.seq, R)
    seq_len = jax.ops.segment_sum(valid.astype(jnp.int32), seq, num_segments=R + 1)[:R]
    seq_start = jnp.cumsum(seq_len) - seq_len
    u = jax.random.uniform(key, (R, n))
    k = jnp.arange(n)
    offset = jnp.where(k[None] == n - 1, seq_len[:, None] - 1, jnp.floor(u * seq_len[:, None]).astype(jnp.int32))
    n_goals = jnp.minimum(n, seq_len)  # a short sequence gets fewer goals (len - 1 random + last)
    goal_ok = (k[None] == n - 1) | (k[None] < n_goals[:, None] - 1)
    rseq = jnp.clip(rows.seq, 0, R - 1)
    goal_idx = seq_start[rseq][:, None] + offset[rseq]  # (R, n)
    her_goal = rows.achieved[jnp.clip(goal_idx, 0, R - 1)]  # (R, n, goal_dim)
    for j in range(n):
        g = her_goal[:, j]
        term = reached(rows.achieved, g)
        parts.append(Transition(rows.obs, rows.hindsight, term - 1.0, rows.next_obs, g, term))
        masks.append(valid & goal_ok[rseq, j])

    cat = lambda *xs: jnp.concatenate(xs, axis=0)
    return jax.tree_util.tree_map(cat, *parts), cat(*masks), jnp.tile(rows.module, len(parts))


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
def learn(
    hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array, n_updates: int | None = None
) -> tuple[AgentState, dict]:
    """`n_updates` (default `updates_per_episode`) minibatch updates of every level of one run, fused into one scan.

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
            upd, m = jax.vmap(lambda ac, b, lv=lv: lv.nets.update(ac, b, agent.hp.ddpg))(levels[i], batch)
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

    n = cfg.updates_per_episode if n_updates is None else n_updates
    levels, metrics = jax.lax.scan(one_update, agent.levels, jax.random.split(key, n))
    metrics = jax.tree_util.tree_map(lambda x: x.mean(0) if x.shape[0] else jnp.zeros(()), metrics)
    return agent.replace(levels=levels), metrics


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
    n_modes: int = 1


def _inputs(hac: Hac, wiring: Wiring, true_mode: Array):
    """Per-run module ids (runs, L) and context (runs, C) for an episode in mode `true_mode` (runs,)."""
    runs = true_mode.shape[0]
    modules = jnp.zeros((runs, hac.L), jnp.int32)
    if wiring.oracle:
        modules = modules.at[:, wiring.moduled_level].set(true_mode)
    c = wiring.n_modes if wiring.onehot_levels else 0
    context = jax.nn.one_hot(true_mode, wiring.n_modes)[:, :c]
    return modules, context


@_at_precision
def train_episode(hac: Hac, wiring: Wiring, state: TrainState, env_params: PyTree, true_mode: Array, n_envs: int = 1):
    """One training step of every run (batched state): collect, store, learn.

    `n_envs` episodes per run are collected side by side (same mode, `true_mode` (runs,)), all stored, then
    `n_envs * updates_per_episode` updates: the updates per collected episode are unchanged. Metrics have
    leaves (runs, ...) for one episode per run, (runs, n_envs, ...) for more."""
    runs, N = true_mode.shape[0], n_envs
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
    agent, losses = jax.vmap(lambda a, t, k: learn(hac, a, t, k, n_updates))(agent, trains, keys[:, 2])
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
    if wiring.tracker is not None:
        # the detector follows each run's first episode: its windows are logged with that episode
        first = lambda x: jnp.zeros((runs, N, *x.shape[1:]), x.dtype).at[:, 0].set(x)
        metrics["windows"] = jax.tree_util.tree_map(first, ep.windows)
        metrics["n_windows"] = first(ep.n_windows)
    if N == 1:
        metrics = jax.tree_util.tree_map(lambda x: x[:, 0], metrics)
    new = state.replace(agent=agent, tracker=ep.tracker, key=keys[:, 3], episode=state.episode + N)
    return new, metrics


def store_episodes(hac: Hac, agent: AgentState, rows: tuple[Rows, ...], n_rows: Array, key: Array) -> AgentState:
    """Write one run's N episodes (leading axis of `rows` and `n_rows` (N, L)) into its replay rings, in order."""
    N = n_rows.shape[0]
    if N == 1:
        return store(hac, agent, jax.tree_util.tree_map(lambda x: x[0], rows), n_rows[0], key)
    keys = jax.random.split(key, N * hac.L).reshape(N, hac.L, -1)
    buffers = []
    for i in range(hac.L):
        trans, mask, module = jax.vmap(lambda r, n, k, i=i: expand(hac, i, r, n[i], k[i]))(rows[i], n_rows, keys)
        flat = lambda x: x.reshape(-1, *x.shape[2:])
        buffers.append(replay.add(agent.buffers[i], jax.tree_util.tree_map(flat, trans), flat(mask), flat(module)))
    return agent.replace(buffers=tuple(buffers))


def _subgoal_hit_rate(hac: Hac, i: int, rows: Rows, n_rows: Array) -> Array:
    """Fraction of level i's subgoals that level i - 1 reached this episode (batched over runs)."""
    thr = jnp.asarray(hac.levels[i - 1].thresholds)
    hit = within(hac.env.project_subgoal(rows.next_obs[..., : hac.env.obs_dim]), rows.proposed, thr)
    valid = jnp.arange(hac.levels[i].max_rows)[None] < n_rows[:, None]
    return jnp.sum(hit & valid, axis=1) / jnp.maximum(n_rows, 1)


@_at_precision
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
