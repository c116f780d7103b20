"""HAC mechanisms on hand-checkable cases, batch independence, and a learning smoke test."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cohac_jax import replay
from cohac_jax.config import ConfigError, EnvConfig, HacConfig, TrainConfig
from cohac_jax.envs.base import mode_params, within
from cohac_jax.envs.pendulum import Pendulum
from cohac_jax.hac import acting, hindsight, structure
from cohac_jax.hac import episode as H

TINY = dict(hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=2)


def episode(env, cfg, seed=0, train=True):
    """One episode of one run: (core, rows) without the batch axis."""
    hac = structure.build(env, cfg)
    agent = jax.vmap(lambda k: structure.init_agent(hac, k))(jax.random.PRNGKey(seed)[None])
    params = jax.vmap(lambda m: mode_params(env.mode_table("stationary"), m))(jnp.zeros((1,), jnp.int32))
    ep = jax.jit(lambda a, p, k: acting.collect(hac, a, p, k, train))(agent, params, jax.random.PRNGKey(seed + 1)[None])
    core, rows = ep.core, ep.rows
    squeeze = lambda t: jax.tree_util.tree_map(lambda x: x[0], t)
    return hac, squeeze(agent), squeeze(core), squeeze(rows)


def valid_rows(rows, n):
    return jax.tree_util.tree_map(lambda x: np.asarray(x[:n]), rows)


@pytest.mark.parametrize("thr, reached", [((1e3, 1e3), True), ((1e-6, 1e-6), False)])
def test_hindsight_action_is_the_subgoal_only_when_reached(thr, reached):
    env = Pendulum(max_actions=60, subgoal_thresholds=thr)
    hac, _, core, rows = episode(env, HacConfig(levels=2, horizon=5, **TINY))
    r1 = valid_rows(rows[1], int(core.n_rows[1]))
    assert len(r1.obs) > 0
    hit = np.asarray(within(env.project_subgoal(jnp.asarray(r1.next_obs)), jnp.asarray(r1.proposed), jnp.asarray(thr)))
    assert bool(hit.all()) == reached and bool(hit.any()) == reached
    np.testing.assert_allclose(r1.hindsight[hit], r1.proposed[hit])
    np.testing.assert_allclose(r1.hindsight[~hit], env.project_subgoal(jnp.asarray(r1.next_obs[~hit])), atol=1e-6)


def test_hindsight_goal_relabelling_rewards_and_terminals():
    env = Pendulum(max_actions=4, end_goal_thresholds=(0.1, 0.1))
    hac = structure.build(env, HacConfig(levels=1, horizon=4, her_goals=2, **TINY))
    R = hac.levels[0].max_rows
    assert R == 4
    achieved = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    rows = acting.Rows(
        obs=jnp.zeros((R, 3)),
        proposed=jnp.zeros((R, 1)),
        hindsight=jnp.zeros((R, 1)),
        next_obs=jnp.zeros((R, 3)),
        goal=jnp.full((R, 2), 9.0),
        achieved=achieved,
        penalty=jnp.zeros((R,), bool),
        seq=jnp.array([0, 0, 1, 1]),
        module=jnp.zeros((R,), jnp.int32),
    )
    for seed in range(5):
        trans, mask, _ = hindsight.expand(hac, 0, rows, jnp.int32(4), jax.random.PRNGKey(seed))
        trans, mask = jax.tree_util.tree_map(np.asarray, trans), np.asarray(mask)
        assert mask.sum() == 4 * 3  # 1 hindsight-action + 2 hindsight-goal copies per row
        hind = slice(0, 4)
        np.testing.assert_array_equal(trans.reward[hind], -1.0)  # goal (9, 0) never reached
        for copy in (1, 2):
            part = slice(4 * copy, 4 * copy + 4)
            g, r, term = trans.goal[part], trans.reward[part], trans.terminal[part]
            for s in (slice(0, 2), slice(2, 4)):
                # one goal per attempt sequence, taken from that sequence's achieved states
                assert np.all(g[s] == g[s][0]) and any(np.all(g[s][0] == a) for a in np.asarray(achieved)[s])
            # reward 0 and terminal exactly where the achieved state is within the thresholds of the goal
            hit = np.all(np.abs(np.asarray(achieved) - g) <= 0.1, axis=-1)
            np.testing.assert_array_equal(r, np.where(hit, 0.0, -1.0))
            np.testing.assert_array_equal(term, hit.astype(np.float32))
        # the last copy is always the sequence's final achieved state
        np.testing.assert_array_equal(trans.goal[8:12], np.asarray(achieved)[[1, 1, 3, 3]])


@pytest.mark.parametrize("thr, penalties", [((1e-6, 1e-6), 5), ((1e3, 1e3), 0)])
def test_subgoal_testing_penalty(thr, penalties):
    # every subgoal tested; missed ones (level 0 used all H = 5 attempts) give exactly one penalty each
    env = Pendulum(max_actions=50, subgoal_thresholds=thr, end_goal_thresholds=(1e-6, 1e-6))
    cfg = HacConfig(levels=2, horizon=5, subgoal_test_prob=1.0, **TINY)
    hac, _, core, rows = episode(env, cfg)
    n1 = int(core.n_rows[1])
    assert n1 == 5  # the top level's H attempts
    # missed subgoals use all 5 level-0 attempts; reached ones end each level-0 call after one step
    assert int(core.n_rows[0]) == (25 if penalties else 5)
    trans, mask, _ = hindsight.expand(hac, 1, rows[1], core.n_rows[1], jax.random.PRNGKey(0))
    pen = np.asarray(mask) & (np.asarray(trans.reward) == -5.0)
    assert pen.sum() == penalties
    if penalties:
        np.testing.assert_array_equal(np.asarray(trans.terminal)[pen], 1.0)
        np.testing.assert_allclose(np.asarray(trans.action)[pen], np.asarray(rows[1].proposed)[:n1])


def test_lower_levels_are_greedy_under_a_subgoal_test():
    env = Pendulum(max_actions=40)
    for prob, greedy in ((1.0, True), (0.0, False)):
        cfg = HacConfig(levels=2, horizon=5, subgoal_test_prob=prob, random_action_prob=1.0, **TINY)
        hac, agent, core, rows = episode(env, cfg)
        r0 = valid_rows(rows[0], int(core.n_rows[0]))
        actor = jax.tree_util.tree_map(lambda x: x[0], agent.levels[0].actor)
        pi = np.asarray(hac.levels[0].nets.act(actor, jnp.asarray(r0.obs), jnp.asarray(r0.goal)))
        assert np.allclose(r0.proposed, pi, atol=1e-5) == greedy
        # the top level is never under test: it explores (random actions here) in both cases
        r1 = valid_rows(rows[1], int(core.n_rows[1]))
        actor1 = jax.tree_util.tree_map(lambda x: x[0], agent.levels[1].actor)
        pi1 = np.asarray(hac.levels[1].nets.act(actor1, jnp.asarray(r1.obs), jnp.asarray(r1.goal)))
        assert not np.allclose(r1.proposed, pi1, atol=1e-3)


def test_action_budget_stops_episodes():
    env = Pendulum(max_actions=37, end_goal_thresholds=(1e-6, 1e-6))
    _, _, core, _ = episode(env, HacConfig(levels=2, horizon=10, **TINY))
    assert int(core.steps) == 37 and int(core.n_rows[0]) == 37 and not bool(core.success)
    # training: the top level stops after H attempts (3 x 3 = 9 actions) ...
    env = Pendulum(max_actions=50, end_goal_thresholds=(1e-6, 1e-6))
    _, _, core, _ = episode(env, HacConfig(levels=2, horizon=3, **TINY))
    assert int(core.steps) <= 9
    # ... a test episode's top level keeps proposing subgoals until the budget runs out
    _, _, core, _ = episode(env, HacConfig(levels=2, horizon=3, **TINY), train=False)
    assert int(core.steps) == 50


def test_critic_values_and_targets_stay_in_minus_h_to_zero():
    env = Pendulum(max_actions=50)
    cfg = HacConfig(levels=2, horizon=5, **TINY)
    hac = structure.build(env, cfg)
    nets = hac.levels[1].nets
    ac = nets.init(jax.random.PRNGKey(0))
    # huge inputs and weights push the pre-activation to both extremes
    big = jax.tree_util.tree_map(lambda x: x * 50.0, ac.critic)
    x = jax.random.normal(jax.random.PRNGKey(1), (256, 3)) * 100
    a = jax.random.normal(jax.random.PRNGKey(2), (256, 2)) * 100
    g = jax.random.normal(jax.random.PRNGKey(3), (256, 2)) * 100
    for params in (ac.critic, big):
        q = np.asarray(nets.q(params, x, a, g))
        assert q.min() >= -5.0 and q.max() <= 0.0
    q0 = np.asarray(nets.q(ac.critic, x[:4] * 0, a[:4] * 0, g[:4] * 0))
    np.testing.assert_allclose(q0, -0.067, atol=0.02)  # HAC's q_init
    from cohac_jax.hac.ddpg import Transition

    batch = Transition(x, a, jnp.full((256,), -1.0), x, g, jnp.zeros((256,)))
    y = np.asarray(nets.td_target(ac.replace(critic=big), batch, jnp.float32(cfg.gamma)))
    assert y.min() >= -5.0 and y.max() <= 0.0


def test_replay_rings_wrap_and_stay_separate():
    buf = replay.init({"x": jnp.zeros(())}, capacity=5, n_buffers=2)
    buf = replay.add(buf, {"x": jnp.arange(3.0)}, jnp.ones(3, bool))
    assert buf.ptr.tolist() == [3, 0] and buf.size.tolist() == [3, 0]
    rows = {"x": jnp.arange(10.0, 16.0)}
    buf = replay.add(buf, rows, jnp.array([1, 1, 0, 1, 1, 1], bool), jnp.array([0, 0, 0, 1, 0, 1]))
    # ring 0 got 10, 11, 14 after 0, 1, 2: wraps to [14, 1, 2, 10, 11]; ring 1 got 13, 15
    assert np.asarray(buf.data["x"][0]).tolist() == [14.0, 1.0, 2.0, 10.0, 11.0]
    assert np.asarray(buf.data["x"][1])[:2].tolist() == [13.0, 15.0]
    assert buf.ptr.tolist() == [1, 2] and buf.size.tolist() == [5, 2]
    batch = replay.sample(buf, jax.random.PRNGKey(0), 64, 1)
    assert set(np.asarray(batch["x"]).tolist()) == {13.0, 15.0}


def small_config(episodes=3, **hac):
    return TrainConfig(
        env=EnvConfig(modes="stationary", max_actions=100),
        hac=HacConfig(levels=2, horizon=10, **{**TINY, **hac}),
        episodes=episodes,
    )


def test_batch_runs_are_independent_and_deterministic():
    cfg = small_config()
    _, batch = H.train(cfg, [3, 4, 5, 6])
    # run 5 among other neighbours at another place in the batch (the same batch size: one compiled program)
    _, other = H.train(cfg, [5, 7, 8, 9])
    _, again = H.train(cfg, [3, 4, 5, 6])
    for k in ("length", "success", "rows_0", "rows_1", "critic_loss_0", "critic_loss_1"):
        np.testing.assert_allclose(np.asarray(batch[k])[:, 2], np.asarray(other[k])[:, 0], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(batch[k]), np.asarray(again[k]))
    assert not np.array_equal(np.asarray(batch["length"])[:, 0], np.asarray(batch["length"])[:, 1]) or not np.allclose(
        np.asarray(batch["critic_loss_0"])[:, 0], np.asarray(batch["critic_loss_0"])[:, 1]
    )


@pytest.mark.parametrize(
    "field, value",
    [
        ("levels", 0),
        ("horizon", 0),
        ("gamma", 1.5),
        ("hidden", (0,)),
        ("subgoal_test_prob", -0.1),
        ("batch_size", 0),
        ("double_q", "yes"),
        ("layer_norm", "actor"),
        ("lr_decay_updates", -1),
        ("lr_final", 1.5),
    ],
)
def test_bad_hac_config_is_rejected(field, value):
    with pytest.raises(ConfigError, match=field):
        HacConfig(**{field: value})


def test_bad_env_config_is_rejected():
    with pytest.raises(ConfigError, match="name"):
        EnvConfig(name="cartpole")
    with pytest.raises(ConfigError, match="switch_every"):
        EnvConfig(switch_every=0)
    with pytest.raises(ConfigError, match="modes"):
        EnvConfig(modes="heavy")


def test_short_training_makes_the_bottom_level_reach_nearby_subgoals_more_often():
    """A learning smoke test that can fail: 40 episodes of a 2-level agent must raise how often its greedy
    bottom level reaches a nearby subgoal within H = 10 actions (measured: 0.30 untrained -> 0.38)."""
    from cohac_jax.envs.pendulum import PendulumState

    cfg = TrainConfig(
        env=EnvConfig(modes="stationary", max_actions=100),
        hac=HacConfig(
            levels=2, horizon=10, hidden=(64, 64), batch_size=128, updates_per_episode=20, buffer_episodes=40
        ),
        episodes=40,
    )
    hac = H.setup(cfg)
    env = hac.env
    params = mode_params(env.mode_table("stationary"), 0)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(9), 3)
    n = 500
    start = PendulumState(
        jax.random.uniform(k1, (n,), minval=-np.pi, maxval=np.pi), jax.random.uniform(k2, (n,), minval=-3.0, maxval=3.0)
    )
    offset = jax.random.uniform(k3, (n, 2), minval=jnp.array([-0.4, -1.5]), maxval=jnp.array([0.4, 1.5]))
    goal = env.project_subgoal(jax.vmap(env.observe)(start)) + offset
    thr = jnp.asarray(env.subgoal_thresholds)

    @jax.jit
    def reach_rate(actor):
        s, hit = start, jnp.zeros(n, bool)
        for _ in range(10):
            a = hac.levels[0].nets.act(actor, jax.vmap(env.observe)(s), goal)
            s = jax.vmap(lambda st, ac: env.step(params, st, ac))(s, a)
            hit = hit | within(env.project_subgoal(jax.vmap(env.observe)(s)), goal, thr)
        return hit.mean()

    first = lambda st, i: jax.tree_util.tree_map(lambda x: x[i, 0], st.agent.levels[0].actor)
    init = jax.vmap(lambda k: structure.init_train_state(hac, jax.random.PRNGKey(k)))(jnp.arange(2))
    trained, _ = H.train(cfg, [0, 1])
    for i in range(2):
        before, after = float(reach_rate(first(init, i))), float(reach_rate(first(trained, i)))
        assert after >= before + 0.05, (i, before, after)


def test_learning_rate_decay_scales_each_modules_step_by_its_own_update_count():
    """hac.lr_decay_updates: a module's step at update count c uses lr x max(1 - c / decay, lr_final), so an
    update past the decay equals an undecayed update at lr x lr_final, and one before it at its fraction."""
    from cohac_jax.hac.ddpg import DdpgHyper, LevelNets, Transition

    kw = dict(obs_dim=3, goal_dim=2, action_dim=1, half_range=(2.0,), offset=(0.0,), hidden=(8,), q_bound=5.0)
    plain, decayed = LevelNets(**kw), LevelNets(**kw, lr_decay_updates=10, lr_final=0.25)
    ks = jax.random.split(jax.random.PRNGKey(0), 6)
    b = 16
    batch = Transition(
        obs=jax.random.normal(ks[0], (b, 3)),
        action=jax.random.normal(ks[1], (b, 1)),
        reward=-jnp.ones(b),
        next_obs=jax.random.normal(ks[2], (b, 3)),
        goal=jax.random.normal(ks[3], (b, 2)),
        terminal=jnp.zeros(b),
    )
    ac = plain.init(ks[4])
    hp = DdpgHyper.of(1e-3, 2e-3, 0.95, 0.05)
    for count, scale in ((0, 1.0), (4, 0.6), (10, 0.25), (50, 0.25)):
        at = ac.replace(
            actor_opt=ac.actor_opt._replace(count=jnp.asarray(count, jnp.int32)),
            critic_opt=ac.critic_opt._replace(count=jnp.asarray(count, jnp.int32)),
        )
        got, _ = decayed.update(at, batch, hp)
        want, _ = plain.update(at, batch, DdpgHyper.of(1e-3 * scale, 2e-3 * scale, 0.95, 0.05))
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-9)
    # past the decay the plain rates step elsewhere: the comparison above tells a decayed step from a plain one
    full, _ = plain.update(at, batch, hp)
    assert not all(
        np.allclose(np.asarray(f), np.asarray(g))
        for f, g in zip(jax.tree_util.tree_leaves(full.actor), jax.tree_util.tree_leaves(got.actor), strict=True)
    )


@pytest.mark.parametrize("layer_norm", ["critic", "both"])
def test_layer_norm_normalises_each_hidden_layer_of_the_chosen_networks(layer_norm):
    """hac.layer_norm: the chosen networks get one LayerNorm per hidden layer, and a layer's output then has zero
    mean and unit variance over its units before the ReLU, whatever the input's scale; "off" keeps HAC's MLPs."""
    from cohac_jax.hac.ddpg import LevelNets

    kw = dict(obs_dim=3, goal_dim=2, action_dim=1, half_range=(2.0,), offset=(0.0,), hidden=(8, 8), q_bound=5.0)
    ac = LevelNets(**kw, layer_norm=layer_norm).init(jax.random.PRNGKey(0))
    plain = LevelNets(**kw).init(jax.random.PRNGKey(0))
    norms = lambda p: sorted(k for k in p["params"]["MLP_0"] if k.startswith("LayerNorm"))
    assert norms(jax.tree_util.tree_map(lambda x: x[0], ac.critic)) == ["LayerNorm_0", "LayerNorm_1"]
    assert norms(ac.actor) == (["LayerNorm_0", "LayerNorm_1"] if layer_norm == "both" else [])
    assert norms(plain.actor) == [] and norms(jax.tree_util.tree_map(lambda x: x[0], plain.critic)) == []
    # normalised, the first hidden layer forgets its input's scale: a critic reads x and 10 x alike where x is large
    # (its bias negligible), while HAC's plain critic's output grows with the scale
    unbounded = dict(kw, q_bound=None)
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    x, a, g = (jax.random.normal(kk, (64, d)) * 1e4 for kk, d in zip(k, (3, 1, 2), strict=True))
    for norm, same in ((layer_norm, True), ("off", False)):
        nets = LevelNets(**unbounded, layer_norm=norm)
        c = nets.init(jax.random.PRNGKey(0)).critic
        q1, q10 = np.asarray(nets.q(c, x, a, g)), np.asarray(nets.q(c, 10 * x, 10 * a, 10 * g))
        assert np.allclose(q1, q10, rtol=1e-3, atol=1e-3) == same
