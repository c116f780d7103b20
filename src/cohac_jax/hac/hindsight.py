"""HAC's hindsight relabelling: an episode's rows -> transitions -> the replay rings."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from cohac_jax import replay
from cohac_jax.envs.base import within
from cohac_jax.hac.acting import Rows
from cohac_jax.hac.ddpg import Transition
from cohac_jax.hac.structure import AgentState, Hac

Array = jax.Array
PyTree = Any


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
