"""HAC's acting loop: one primitive step of one run (`step`) and one episode for a batch of runs (`collect`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from cohac_jax.envs.base import drift_params, mode_params, within
from cohac_jax.envs.mode_table import ModeTable
from cohac_jax.envs.modes import drift_step, nearest_mode, switch_step
from cohac_jax.hac.structure import AgentState, Hac, HacHyper

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Episode records
# ----------------------------------------------------------------------------------------------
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

    # optional: `closes_at_episode_end`, `window_pending`; `judges_in_tests` with `judge(state)` (a test episode's
    # window step: switch only) and `records_in_tests(state)` (whether a test episode fills the run's window)


def _where_runs(mask: Array, new: PyTree, old: PyTree) -> PyTree:
    """`new` for the runs where `mask` (runs,), else `old`, leaf by leaf."""
    return jax.tree_util.tree_map(lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old)


EVENTS = 64  # per-step changes (true mode or acting module) an episode of a `StepSwitch` run records, at most


@dataclass(frozen=True)
class StepSwitch:
    """The mode changing at primitive steps inside an episode (static). `switch_steps` (`EnvConfig.switch_steps`):
    each step of a running episode switches its mode with probability 1 / `switch_steps`, in the order `order`,
    and the env's parameters follow at the next step (the batched parameter swap, per step). `drift`
    (`EnvConfig.drift`, then `switch_steps` is 0): a position between the table's modes moves at every step
    (`envs.modes.drift_step`), the parameters are interpolated there, and the mode is the nearest one."""

    mode_set: str | ModeTable
    n_modes: int
    switch_steps: int
    order: str = "cyclic"
    drift: str = "off"
    drift_steps: int = 0

    @property
    def drifts(self) -> bool:
        return self.drift != "off"


@struct.dataclass
class Episode:
    core: Core  # final per-run episode state (steps, success, n_rows, ...)
    rows: tuple  # per level Rows (training episodes only)
    tracker: PyTree  # detector state after the episode (None without one)
    usage: Array  # (runs, n_modules) primitive steps the moduled level spent in each module
    windows: PyTree  # per-run log of the detector windows closed in this episode (None without one)
    n_windows: Array  # (runs,)
    # with a `StepSwitch` (else None): the mode each run ends in (runs,), its switches (runs,), and the steps of
    # each module in each true mode (runs, n_modules, n_modes)
    mode: Array | None = None
    switches: Array | None = None
    usage_modes: Array | None = None
    # with a drifting `StepSwitch`: each run's (position, steps so far) at the episode's end
    drift: tuple | None = None
    # with a `StepSwitch`: each step where the true mode or the acting module changed, (runs, EVENTS, 3) rows of
    # (step in the episode, true mode, module) from step 0 on, and how many there were (runs,) (beyond EVENTS: lost)
    events: tuple | None = None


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
    switch: StepSwitch | None = None,
    mode: Array | None = None,
    inputs_of: Callable[..., tuple[Array, Array]] | None = None,
    drift_state: tuple | None = None,
) -> Episode:
    """Run one episode for every run of the batch (leading axis of all inputs).

    `n_envs` > 1: the batch is runs x n_envs episodes (run-major), collected side by side by each run's
    agent; the detector state is per run (leading axis runs) and follows each run's first episode, whose
    active module every episode of the run acts with (they share one mode).

    `modules` (runs, L) fixes the module each level uses (0 for plain HAC; the true mode for an
    oracle). With a `tracker`, the moduled level follows the detector's active module step by step; the
    detector scores every primitive transition, and (when `learn_tracker`) closes its windows inside
    the loop: the window update runs under a batch-level `cond`, so it costs nothing on steps where
    no run's window is full. Without `learn_tracker` a tracker that `judges_in_tests` closes them with its
    verdict alone (a switch; nothing learns).

    `switch` (one episode per run): the mode changes at primitive steps, starting from `mode` (runs,), whose
    parameters `env_params` must be (the reset reads them; each step derives its mode's); `inputs_of(mode,
    position)` gives the (modules, context) that follow the true mode (the oracle's module, the one-hot or value
    input), and each closed window records the true mode at its close. A drifting `switch` starts at
    `drift_state` = (position, steps so far) (runs,) and records the position too.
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
    if switch is not None:
        if n_envs != 1:
            raise ValueError("collect: switches at primitive steps need one episode per run (n_envs = 1)")
        table = hac.env.mode_table(switch.mode_set)
        skeys = jax.vmap(lambda k: jax.random.fold_in(k, 2))(key)
        # (mode, switches, module x mode steps): the mode process of every run; its env parameters are derived per step
        drift = (jnp.zeros((runs,), jnp.float32), jnp.zeros((runs,), jnp.int32)) if drift_state is None else drift_state
        sw = (mode, jnp.zeros((runs,), jnp.int32), jnp.zeros((runs, n_mod, switch.n_modes), jnp.int32), *drift)
        # the per-step trace as change points: (rows, count, last (mode, module))
        ev = (
            jnp.zeros((runs, EVENTS, 3), jnp.int32),
            jnp.zeros((runs,), jnp.int32),
            jnp.full((runs, 2), -1, jnp.int32),
        )
        sw = (*sw, *ev)
        if windows is not None:
            shape = jax.tree_util.tree_leaves(windows)[0].shape[:2]
            windows = {**windows, "true_mode": jnp.zeros(shape, jnp.int32)}
            if switch.drifts:
                windows["true_position"] = jnp.zeros(shape, jnp.float32)
    else:
        sw = None
    # a test episode of the action test: its windows fill and close with the verdict alone (`Tracker.judge`)
    judging = tracker is not None and not learn_tracker and getattr(tracker, "judges_in_tests", False)

    def current_modules(ts):
        if tracker is None:
            return modules
        return modules.at[:, moduled_level].set(jnp.repeat(jax.vmap(tracker.active)(ts), n_envs, axis=0))

    def one_step(carry):
        core, rows, ts, usage, windows, n_windows, it, sw = carry
        running = ~core.done
        params, ctx, mods = env_params, context, current_modules(ts)
        if sw is not None:
            m_now, n_sw, u_modes, p_now, t, ev_rows, ev_n, ev_last = sw
            if switch.drifts:
                params = jax.vmap(lambda p: drift_params(table, p))(p_now)
            else:
                params = jax.vmap(lambda m: mode_params(table, m))(m_now)
            follow_mods, ctx = inputs_of(m_now, p_now)
            mods = follow_mods if tracker is None else mods  # a detector chooses its own module
            u_modes = u_modes + (
                jax.nn.one_hot(mods[:, moduled_level], n_mod, dtype=jnp.int32)[:, :, None]
                * jax.nn.one_hot(m_now, switch.n_modes, dtype=jnp.int32)[:, None, :]
                * running[:, None, None]
            )
        usage = usage + jax.nn.one_hot(mods[:, moduled_level], n_mod, dtype=jnp.int32) * running[:, None]
        if sw is not None:  # a change point of the trace: the true mode or the acting module differs from the last
            now = jnp.stack([m_now, mods[:, moduled_level]], axis=1)
            changed = running & jnp.any(now != ev_last, axis=1)
            row = jnp.concatenate([core.steps[:, None], now], axis=1)
            at = jnp.where(changed, ev_n, EVENTS)
            ev_rows = jax.vmap(lambda b, i, r: b.at[i].set(r, mode="drop"))(ev_rows, at, row)
            ev_n, ev_last = ev_n + changed.astype(jnp.int32), jnp.where(changed[:, None], now, ev_last)
        core, rows, (o, a, o2) = jax.vmap(lambda *x: step(hac, *x, train))(agent, params, mods, ctx, core, rows)
        if sw is not None:  # the mode of the next step: a running episode may switch
            ks = jax.vmap(lambda k: jax.random.fold_in(k, it))(skeys)
            if switch.drifts:  # every step taken moves the position; the next episode goes on from it
                d_step = lambda k, p, s: drift_step(k, p, s, switch.n_modes, switch.drift, switch.drift_steps)
                pos = jnp.where(running, jax.vmap(d_step)(ks, p_now, t), p_now)
                t = t + running.astype(jnp.int32)
                nxt = nearest_mode(pos)
            else:
                pos = p_now
                nxt = jax.vmap(lambda k, m: switch_step(k, m, switch.n_modes, switch.switch_steps, switch.order))(
                    ks, m_now
                )
                nxt = jnp.where(running & ~core.done, nxt, m_now)
            n_sw = n_sw + (nxt != m_now).astype(jnp.int32)
            sw = (nxt, n_sw, u_modes, pos, t, ev_rows, ev_n, ev_last)
        if tracker is not None:
            # a test episode fills the window of a run that judges it (every run, or a mixed population's action runs)
            record = lambda s: learn_tracker or (judging and tracker.records_in_tests(s))
            ts = jax.vmap(lambda s, *x: tracker.observe(s, *x, record=record(s)))(
                ts, lead(o), lead(a), lead(o2), lead(running)
            )
            if learn_tracker:
                full = jax.vmap(tracker.window_full)(ts)
                ts, windows, n_windows = jax.lax.cond(
                    jnp.any(full),
                    partial(close_windows, full, it, truth(m_now, p_now) if sw is not None else None),
                    lambda args: args,
                    (ts, windows, n_windows),
                )
            elif judging:
                ts = judge_windows(jax.vmap(tracker.window_full)(ts), ts)
        return core, rows, ts, usage, windows, n_windows, it + 1, sw

    def truth(mode_now, pos_now):
        """What a window records of the true mode at its close (switches inside episodes)."""
        return {"true_mode": mode_now, **({"true_position": pos_now} if switch.drifts else {})}

    def close_windows(full, it, true_mode, args):
        ts, windows, n_windows = args
        ks = jax.vmap(lambda k: jax.random.fold_in(k, it))(tkeys)
        ts = _where_runs(full, jax.vmap(tracker.update)(ts, ks), ts)
        rec = jax.vmap(tracker.window_record)(ts)
        if true_mode is not None:  # switches inside episodes: the true mode at the window's close
            rec = {**rec, **true_mode}
        idx = jnp.where(full, n_windows, windows_cap)
        windows = jax.tree_util.tree_map(
            lambda w, r: jax.vmap(lambda wi, ri, ii: wi.at[ii].set(ri, mode="drop"))(w, r, idx),
            windows,
            rec,
        )
        return ts, windows, n_windows + full.astype(jnp.int32)

    def judge_windows(due, ts):
        """A test episode's window step where `due` (runs,): the verdict only (`Tracker.judge`)."""

        return jax.lax.cond(jnp.any(due), lambda t: _where_runs(due, jax.vmap(tracker.judge)(t), t), lambda t: t, ts)

    def body(carry):
        # several primitive steps per iteration: one loop predicate (a device-to-host copy on a GPU) per k steps;
        # a finished run stands still, so the extra steps at the end change nothing
        for _ in range(hac.cfg.steps_per_iteration):
            carry = one_step(carry)
        return carry

    windows_cap = 0 if windows is None else jax.tree_util.tree_leaves(windows)[0].shape[1]
    init = (core, rows, tracker_state, usage, windows, jnp.zeros((n_runs,), jnp.int32), jnp.zeros((), jnp.int32), sw)
    core, rows, ts, usage, windows, n_windows, it, sw = jax.lax.while_loop(lambda c: jnp.any(~c[0].done), body, init)
    if tracker is not None and learn_tracker and getattr(tracker, "closes_at_episode_end", False):
        # detector hook (`DetectorConfig.close_at_episode_end`): the episode's partial window closes at its end
        pending = jax.vmap(tracker.window_pending)(ts)
        ts, windows, n_windows = jax.lax.cond(
            jnp.any(pending),
            partial(close_windows, pending, it, None if sw is None else truth(sw[0], sw[3])),
            lambda args: args,
            (ts, windows, n_windows),
        )
    if judging and tracker.closes_at_episode_end:
        ts = judge_windows(jax.vmap(tracker.window_pending)(ts), ts)
    if train:
        rows = tuple(_unpack_rows(hac, i, r) for i, r in enumerate(rows))
    if sw is not None:
        drift = (sw[3], sw[4]) if switch.drifts else None
        return Episode(core, rows, ts, usage, windows, n_windows, *sw[:3], drift=drift, events=(sw[5], sw[6]))
    return Episode(core, rows, ts, usage, windows, n_windows)
