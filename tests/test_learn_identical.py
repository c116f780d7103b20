"""`hac.learning.learn`'s fast form (raveled Adam, rows drawn before the updates, the train mask after them, a moduled
level's modules updated only where they train) computes what the plain form computes, bit for bit.

The plain form, `hac.learning.learn_plain` (`learn`'s earlier form; what `learn` runs for target networks, whose
soft updates the fast forms round differently), here with the DDPG step's own earlier code (`plain_update`;
the library's shares one step with `update_flat` now): per update, each module of every level samples its
minibatch, updates its params trees with per-leaf Adam, and a module that does not train is masked back after every
update. Every leaf of the state and every metric must be equal, not
close. Cases: CoHAC with 3 modules (the raveled form; in run 0 two modules train, in run 1 one) and the same with two
critics (the params-tree form, where the raveled one is not identical)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cohac_jax.config import EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.hac import learning as hac_learning
from cohac_jax.hac.ddpg import ADAM, LevelNets


def config(agent: str, **hac) -> ExperimentConfig:
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(modes="torque_sign", max_actions=40, switch_every=2),
        hac=HacConfig(levels=2, horizon=4, hidden=(16,), batch_size=8, buffer_episodes=2, **hac),
        detector=DetectorConfig(max_modules=3, known_modes=2, window=15, batch_size=10, warmup_windows=1),
        protocol=ProtocolConfig(episodes=2, test_every=2, test_episodes_per_mode=1, chunk_episodes=2),
        seeds=(0, 1),
    )


def plain_update(nets, ac, batch, hp):
    """`hac.ddpg.LevelNets.update` in its earlier form (its own code, beside `update_flat`'s)."""
    y = nets.td_target(ac, batch, hp.gamma)
    c_loss, c_grad = jax.value_and_grad(nets.critic_loss)(ac.critic, batch, y)
    c_dir, critic_opt = ADAM.update(c_grad, ac.critic_opt, ac.critic)
    critic = jax.tree_util.tree_map(lambda p, u: p - hp.critic_lr * u, ac.critic, c_dir)
    a_loss, a_grad = jax.value_and_grad(nets.actor_loss)(ac.actor, critic, batch)
    a_dir, actor_opt = ADAM.update(a_grad, ac.actor_opt, ac.actor)
    actor = jax.tree_util.tree_map(lambda p, u: p - hp.actor_lr * u, ac.actor, a_dir)
    new = ac.replace(actor=actor, critic=critic, actor_opt=actor_opt, critic_opt=critic_opt)
    if nets.target_networks:
        new = new.replace(
            target_actor=optax.incremental_update(actor, ac.target_actor, hp.tau),
            target_critic=optax.incremental_update(critic, ac.target_critic, hp.tau),
        )
    return new, {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": jnp.mean(y)}


def agent_with_rings(cfg: ExperimentConfig):
    """Two runs with random rings; one module of the moduled level below a batch, another not asked to train."""
    a = protocol.build_agent(cfg)
    state = protocol.init_state(a, cfg).agent
    bufs = []
    for i, b in enumerate(state.buffers):
        data = jax.tree_util.tree_map(lambda x, i=i: jax.random.normal(jax.random.PRNGKey(10 + i), x.shape), b.data)
        cap, n_rings = jax.tree_util.tree_leaves(b.data)[0].shape[2], b.size.shape[1]  # leaves (runs, rings, cap, ...)
        size = jnp.full_like(b.size, cap)
        bufs.append(b.replace(data=data, size=size.at[:, -1].set(cfg.hac.batch_size - 1) if n_rings > 1 else size))
    trains = tuple(jnp.ones((2, lv.n_modules), bool).at[1, 0].set(lv.n_modules == 1) for lv in a.hac.levels)
    return a.hac, state.replace(buffers=tuple(bufs)), trains


@pytest.mark.parametrize(
    ("agent", "hac"),
    [("cohac", {}), ("cohac", {"double_q": True})],
    ids=["cohac", "cohac-double-q"],
)
def test_fast_learn_equals_the_plain_form_bit_for_bit(agent, hac, monkeypatch):
    cfg = config(agent, **hac)
    h, state, trains = agent_with_rings(cfg)
    assert max(lv.n_modules for lv in h.levels) == (3 if agent == "cohac" else 1)
    assert [lv.nets.flat_updates for lv in h.levels] == [not hac] * h.L
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    n = 5

    def run(fn):
        with jax.default_matmul_precision("float32"):
            return jax.jit(fn)(state, trains, keys)

    with monkeypatch.context() as patch:
        patch.setattr(LevelNets, "update", plain_update)
        want = run(lambda s, t, k: jax.vmap(lambda a, tt, kk: hac_learning.learn_plain(h, a, tt, kk, n))(s, t, k))
    got = {"default": run(lambda s, t, k: hac_learning.learn_runs(h, s, t, k, n))}
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(want)[0]]
    for how, out in got.items():
        assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(want)
        leaves = zip(paths, jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(out), strict=True)
        differ = [p for p, w, g in leaves if not np.array_equal(np.asarray(w), np.asarray(g))]
        assert not differ, f"{how}: {len(differ)} of {len(paths)} leaves differ: {differ[:6]}"

    # the masks did something: a module that does not train keeps its params, the others moved
    def moved(level: int, run: int, module: int) -> bool:
        pick = lambda t: [np.asarray(x[run, module]) for x in jax.tree_util.tree_leaves(t)]
        return any(
            not np.array_equal(a, b)
            for a, b in zip(pick(want[0].levels[level]), pick(state.levels[level]), strict=True)
        )

    assert all(moved(i, 0, 0) for i in range(h.L))
    if agent == "cohac":
        m = next(i for i, lv in enumerate(h.levels) if lv.n_modules > 1)
        assert moved(m, 0, 1) and not moved(m, 1, 0) and not moved(m, 0, 2)
