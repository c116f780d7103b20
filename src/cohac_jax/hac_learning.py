"""HAC's learning: every level's minibatch updates after an episode, fused into one scan."""

from __future__ import annotations

import os
from collections.abc import Callable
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
def sequential_updates() -> bool:
    """Update the runs (and a moduled level's modules) one after another instead of as one vmapped batch: off
    unless the environment sets `COHAC_SEQUENTIAL_UPDATES=1` (on one CPU device only).

    On a CPU a vmap over them turns every matmul into a batched one, which XLA's CPU backend runs about 2.5x
    slower per run than one after another (docs/performance.md, session 7). It is not the default because the
    whole training program then rounds differently in a few last bits (XLA fuses the unbatched program
    otherwise): 9 of 135 leaves of `tests/test_step_identical.py`'s HAC run differ."""
    on = os.environ.get("COHAC_SEQUENTIAL_UPDATES", "0") == "1"
    return on and jax.default_backend() == "cpu" and jax.device_count() == 1


def _over(f: Callable, sequential: bool, *xs: PyTree) -> PyTree:
    """`vmap(f)(*xs)`, or the same as a `lax.map` over the leading axis."""
    return jax.lax.map(lambda x: f(*x), xs) if sequential else jax.vmap(f)(*xs)


def learn_runs(hac: Hac, agent: AgentState, trains: tuple[Array, ...], keys: Array, n_updates: int | None = None):
    """`learn` of every run (leading axis of `agent`, `trains` and `keys`)."""
    return _over(lambda a, t, k: learn(hac, a, t, k, n_updates), sequential_updates(), agent, trains, keys)


def learn(
    hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array, n_updates: int | None = None
) -> tuple[AgentState, dict]:
    """`n_updates` (default `updates_per_episode`) minibatch updates of every level of one run, fused into one scan.

    `trains[i]` (n_modules,) masks which modules of level i train (those that collected this episode);
    a module trains only once its ring holds a batch.

    What the scan carries and runs is shaped for few ops per update (the reference workload's update is
    op-bound on a CPU): parameters and Adam moments as one vector per network (`LevelNets.flatten`; not with
    two critics, `LevelNets.flat_updates`), every update's minibatch rows drawn before the
    scan in one batched call (the same keys and values as drawing them inside it), and the train mask applied
    once after the scan (a module that does not train ends where it started, as when every update was masked).
    With target networks, `learn_plain` (this form rounds their soft updates differently in a few last bits)."""
    if any(lv.nets.target_networks for lv in hac.levels):
        return learn_plain(hac, agent, trains, key, n_updates)
    cfg = hac.cfg
    seq = sequential_updates()
    ready = tuple(t & (b.size >= cfg.batch_size) for t, b in zip(trains, agent.buffers, strict=True))
    n = cfg.updates_per_episode if n_updates is None else n_updates

    def rows(k):
        ks = jax.random.split(k, hac.L)
        out = []
        for i, lv in enumerate(hac.levels):
            draw = lambda kk, m, buf=agent.buffers[i]: replay.sample_indices(buf, kk, cfg.batch_size, m)
            out.append(jax.vmap(draw)(jax.random.split(ks[i], lv.n_modules), jnp.arange(lv.n_modules)))
        return tuple(out)

    def one_update(levels, idx):
        new, metrics = [], {}
        for i, lv in enumerate(hac.levels):

            def one(ac, ii, m, lv=lv, buf=agent.buffers[i]):
                update = lv.nets.update_flat if lv.nets.flat_updates else lv.nets.update
                return update(ac, replay.gather(buf, ii, m), agent.hp.ddpg)

            upd, m = _over(one, seq and lv.n_modules > 1, levels[i], idx[i], jnp.arange(lv.n_modules))
            new.append(upd)
            keep = ready[i]
            w = jnp.maximum(jnp.sum(keep), 1)
            for name, v in m.items():
                metrics[f"{name}_{i}"] = jnp.sum(jnp.where(keep, v, 0.0)) / w
        return tuple(new), metrics

    form = lambda lv, ac, f: jax.vmap(f)(ac) if lv.nets.flat_updates else ac
    carry = tuple(form(lv, ac, lv.nets.flatten) for lv, ac in zip(hac.levels, agent.levels, strict=True))
    carry, metrics = jax.lax.scan(one_update, carry, jax.vmap(rows)(jax.random.split(key, n)))
    levels = []
    for i, lv in enumerate(hac.levels):
        upd, keep = form(lv, carry[i], lv.nets.unflatten), ready[i]
        pick = lambda a, b, keep=keep: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        levels.append(jax.tree_util.tree_map(pick, upd, agent.levels[i]))
    metrics = jax.tree_util.tree_map(lambda x: x.mean(0) if x.shape[0] else jnp.zeros(()), metrics)
    return agent.replace(levels=tuple(levels)), metrics


def learn_plain(
    hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array, n_updates: int | None = None
) -> tuple[AgentState, dict]:
    """`learn` as it was before session 7 (params trees, per-leaf Adam, sampling inside the scan, the train mask
    after every update): what `learn` runs for target networks, and the reference `learn` is tested against."""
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
