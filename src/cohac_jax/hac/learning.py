"""HAC's learning: every level's minibatch updates after an episode, fused into one scan."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from cohac_jax import replay
from cohac_jax.hac.structure import AgentState, Hac

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Learning
# ----------------------------------------------------------------------------------------------
def learn_runs(hac: Hac, agent: AgentState, trains: tuple[Array, ...], keys: Array, n_updates: int | None = None):
    """`learn` of every run (leading axis of `agent`, `trains` and `keys`)."""
    return jax.vmap(lambda a, t, k: learn(hac, a, t, k, n_updates))(agent, trains, keys)


def learn(
    hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array, n_updates: int | None = None
) -> tuple[AgentState, dict]:
    """`n_updates` (default `updates_per_episode`) minibatch updates of every level of one run.

    `trains[i]` (n_modules,) masks which modules of level i train (those that collected this episode);
    a module trains only once its ring holds a batch.

    What runs is shaped for few ops per update (the reference workload's update is op-bound on a CPU):
    parameters and Adam moments as one vector per network (`LevelNets.flatten`; not with two critics,
    `LevelNets.flat_updates`), every update's minibatch rows drawn before the updates in one batched call (the
    same keys and values as drawing them inside), and the train mask applied once after them (a module that does
    not train ends where it started, as when every update was masked). The single-module levels update in one
    scan; a moduled level updates only the modules that train, one after another (`_moduled`), instead of all of
    them masked. `tests/test_learn_identical.py` checks it against its earlier form, every update masked.
    With target networks, `learn_plain`: this form rounds their soft updates differently in a few last bits (the
    raveled form; the params-tree form too: 1 of 97 leaves of that test's CoHAC level)."""
    if any(lv.nets.target_networks for lv in hac.levels):
        return learn_plain(hac, agent, trains, key, n_updates)
    cfg = hac.cfg
    ready = tuple(t & (b.size >= cfg.batch_size) for t, b in zip(trains, agent.buffers, strict=True))
    n = cfg.updates_per_episode if n_updates is None else n_updates

    def rows(k):
        ks = jax.random.split(k, hac.L)
        out = []
        for i, lv in enumerate(hac.levels):
            draw = lambda kk, m, buf=agent.buffers[i]: replay.sample_indices(buf, kk, cfg.batch_size, m)
            out.append(jax.vmap(draw)(jax.random.split(ks[i], lv.n_modules), jnp.arange(lv.n_modules)))
        return tuple(out)

    idx = jax.vmap(rows)(jax.random.split(key, n))  # per level (n, n_modules, batch)
    plain = tuple(i for i, lv in enumerate(hac.levels) if lv.n_modules == 1)
    form = lambda lv, ac, f: jax.vmap(f)(ac) if lv.nets.flat_updates else ac
    carry = {i: form(hac.levels[i], agent.levels[i], hac.levels[i].nets.flatten) for i in range(hac.L)}

    def one_update(levels, ii):
        new, metrics = {}, {}
        for i in plain:
            upd, m = jax.vmap(lambda ac, j, i=i: _update(hac, agent, i, ac, j, 0))(levels[i], ii[i])
            new[i] = upd
            metrics.update(_masked_means(i, m, ready[i]))
        return new, metrics

    if plain:
        done, metrics = jax.lax.scan(one_update, {i: carry[i] for i in plain}, {i: idx[i] for i in plain})
        carry.update(done)
        metrics = jax.tree_util.tree_map(lambda x: x.mean(0) if x.shape[0] else jnp.zeros(()), metrics)
    else:
        metrics = {}
    for i, lv in enumerate(hac.levels):
        if lv.n_modules > 1:
            carry[i], per_update = _moduled(hac, agent, i, carry[i], idx[i], ready[i])
            metrics.update(jax.tree_util.tree_map(lambda x: x.mean(0) if x.shape[0] else jnp.zeros(()), per_update))
    levels = []
    for i, lv in enumerate(hac.levels):
        upd, keep = form(lv, carry[i], lv.nets.unflatten), ready[i]
        pick = lambda a, b, keep=keep: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        levels.append(jax.tree_util.tree_map(pick, upd, agent.levels[i]))
    return agent.replace(levels=tuple(levels)), metrics


def _update(hac: Hac, agent: AgentState, i: int, ac: PyTree, idx: Array, module: Array | int):
    """One minibatch update of one module of level i on its rows `idx` (batch,) of ring `module`."""
    nets = hac.levels[i].nets
    update = nets.update_flat if nets.flat_updates else nets.update
    return update(ac, replay.gather(agent.buffers[i], idx, module), agent.hp.ddpg)


def _masked_means(i: int, m: dict, keep: Array) -> dict:
    """Level i's metrics of one update: the mean over the modules that train (`keep`; m's leaves (n_modules,))."""
    w = jnp.maximum(jnp.sum(keep), 1)
    return {f"{name}_{i}": jnp.sum(jnp.where(keep, v, 0.0), axis=-1) / w for name, v in m.items()}


def _moduled(hac: Hac, agent: AgentState, i: int, stack: PyTree, idx: Array, ready: Array):
    """The updates of a moduled level i (`stack`: its modules' actor-critics; `idx` (n, n_modules, batch)): each
    module that trains (`ready`) in turn, its own scan of n updates, the others untouched.

    Computing every module's update and masking all but the collecting ones cost n_modules times one module's
    (docs/results/main_job_cost.md). Usually one module collects in an episode, two where the detector switches
    inside it, any number in principle: a while loop takes the modules in index order until none is left (under a
    vmap over runs it runs as many passes as the run with the most, the others keeping their carry). The per-update
    metrics are rebuilt as the masked mean over modules that every module's update, masked, gave."""
    M, n = hac.levels[i].n_modules, idx.shape[0]
    # the probe's rows by shape: with no updates (n = 0) `idx` has no row to index
    rows = jax.ShapeDtypeStruct(idx.shape[2:], idx.dtype)
    probe = jax.eval_shape(lambda r: _update(hac, agent, i, _take(stack, 0), r, 0)[1], rows)
    values = {k: jnp.zeros((n, M), v.dtype) for k, v in probe.items()}

    def one_module(carry):
        stack, left, values = carry
        m = jnp.argmax(left)

        def one_update(ac, ii):
            return _update(hac, agent, i, ac, ii, m)

        ac, per_update = jax.lax.scan(one_update, _take(stack, m), idx[:, m])
        stack = jax.tree_util.tree_map(lambda s, x: s.at[m].set(x), stack, ac)
        values = {k: v.at[:, m].set(per_update[k]) for k, v in values.items()}
        return stack, left.at[m].set(False), values

    stack, _, values = jax.lax.while_loop(lambda c: jnp.any(c[1]), one_module, (stack, ready, values))
    return stack, _masked_means(i, values, ready[None])


def _take(stack: PyTree, m: Array | int) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[m], stack)


def learn_plain(
    hac: Hac, agent: AgentState, trains: tuple[Array, ...], key: Array, n_updates: int | None = None
) -> tuple[AgentState, dict]:
    """`learn` in its earlier form (params trees, per-leaf Adam, sampling inside the scan, every module
    updated and the train mask applied after every update): what `learn` runs for target networks."""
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
