"""HAC's learning: every level's minibatch updates after an episode, fused into one scan."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from cohac_jax import replay
from cohac_jax.hac_structure import AgentState, Hac

Array = jax.Array
PyTree = Any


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
