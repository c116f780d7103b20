"""The ant's benchmark streams (ant_streams.py): MuJoCo's C engine on the env's model, modes as the env applies them."""

import dataclasses

import mujoco
import numpy as np
import pytest

from cohac_jax.bench import ant_streams
from cohac_jax.bench.streams import StreamSpec, make_stream
from cohac_jax.envs import make_env


def _loop_rollouts(env, modes, episode_modes, seed):
    """The random stream step by step (the earlier generator): the reference the one-rollout episodes must equal."""
    rng = np.random.default_rng(seed)
    models = ant_streams.mode_models(env, modes)
    a_lo, a_hi = np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    out = {k: [] for k in ("obs", "action", "next_obs", "end", "mode")}
    for m in episode_modes:
        model, sign = models[int(m)]
        d = mujoco.MjData(model)
        goal, qpos0 = ant_streams.episode_start(env, rng)
        d.qpos[:] = qpos0
        mujoco.mj_forward(model, d)
        o = np.r_[d.qpos, d.qvel].astype(np.float32)
        for t in range(env.max_actions):
            a = rng.uniform(a_lo, a_hi).astype(np.float32)
            d.ctrl[:] = sign * np.clip(a, -1.0, 1.0)
            for _ in range(env.frame_skip):
                mujoco.mj_step(model, d)
            o2 = np.r_[d.qpos, d.qvel].astype(np.float32)
            hit = bool(np.all(np.abs(o2[:3] - goal) <= np.asarray(env.end_goal_thresholds)))
            for k, v in zip(out, (o, a, o2, hit or t == env.max_actions - 1, int(m)), strict=True):
                out[k].append(v)
            o = o2
            if hit:
                break
    return {k: np.asarray(v, np.int32 if k == "mode" else None) for k, v in out.items()}


@pytest.mark.parametrize("thresholds", [None, (30.0, 30.0, 0.01), (30.0, 30.0, 30.0)])
def test_random_stream_equals_the_step_loop_bit_for_bit(thresholds):
    env = make_env("ant_reacher", 12)
    if thresholds:  # goal hits mid-episode and at the first action: the cut and the generator's rewind
        env = dataclasses.replace(env, end_goal_thresholds=thresholds)
    d = ant_streams.rollouts(env, "torque_sign", np.array([0, 1, 1, 0]), seed=5)
    ref = _loop_rollouts(env, "torque_sign", np.array([0, 1, 1, 0]), seed=5)
    for k in ref:
        assert d[k].dtype == ref[k].dtype and d[k].tobytes() == ref[k].tobytes(), k


def test_ant_stream_is_the_env_model_with_the_modes_action_sign(tmp_path):
    env = make_env("ant_reacher", 6)
    d = ant_streams.rollouts(env, "torque_sign", np.array([1, 0]), seed=3)
    assert d["obs"].shape == (12, 29) and d["action"].shape == (12, 8) and d["end"].sum() == 2
    np.testing.assert_array_equal(d["mode"], [1] * 6 + [0] * 6)
    np.testing.assert_array_equal(d["obs"][1:6], d["next_obs"][:5])  # consecutive steps of one episode
    # mode 1's first step = mode 0's model driven by the negated action, from the same start
    _first_step_is_negated(env, d)
    # the benchmark caches it like the pendulum's streams
    spec = StreamSpec(env="ant_reacher", modes="torque_sign", policy="random", switch_every=1, blocks=2, max_actions=4)
    s = make_stream(spec, [0], str(tmp_path))
    assert s.obs.shape == (1, 8, 29) and list(s.mode[0]) == [0] * 4 + [1] * 4
    np.testing.assert_array_equal(make_stream(spec, [0], str(tmp_path)).obs, s.obs)  # from the cache


def _first_step_is_negated(env, d):
    model, (_, sign1) = env.mj_model, ant_streams.mode_models(env, "torque_sign")[1]
    np.testing.assert_array_equal(sign1, -np.ones(8))
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = d["obs"][0, :15], d["obs"][0, 15:]
    mujoco.mj_forward(model, data)
    data.ctrl[:] = -np.clip(d["action"][0], -1, 1)
    for _ in range(env.frame_skip):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.r_[data.qpos, data.qvel], d["next_obs"][0], atol=1e-5)


def _progress(d):
    """Per episode: metres of xy distance to the goal gained from its first to its last step."""
    starts, ends = np.r_[0, np.flatnonzero(d["end"])[:-1] + 1], np.flatnonzero(d["end"])
    dist = lambda o, g: np.linalg.norm(o[:2] - g[:2])
    rows = zip(starts, ends, d["goal"], strict=True)
    return np.array([dist(d["obs"][a], g) - dist(d["next_obs"][b], g) for a, b, g in rows])


def test_scripted_ant_knows_its_mode_and_travels_to_its_goal_in_both():
    env = make_env("ant_reacher", 100)
    d = ant_streams.rollouts(env, "torque_sign", np.array([1, 0, 0, 1]), seed=7, policy="scripted")
    _first_step_is_negated(env, d)  # the env's sign applied to the command, as AntReacher.step applies it
    rand = _progress(ant_streams.rollouts(env, "torque_sign", np.array([0, 0]), seed=7))
    prog = _progress(d)
    # metres toward the goal in at most 100 actions (0.3 s each), in both modes: the flipped mode's command is
    # -1 x the gait, so its motors get the gait (a mode-blind gait gains < 2 m there); random actions wander ~1 m
    assert np.all(prog > 4.0) and np.max(np.abs(rand)) < 2.0, (prog, rand)
    # the command itself: the gait's regression coefficient in the actions is the mode's sign (~0.8 x it: one
    # action in five is uniform), so a policy that ignores the mode fails here even if the env's sign is right
    joints, starts = ant_streams.joint_index(env.mj_model), np.r_[0, np.flatnonzero(d["end"])[:-1] + 1]
    for ep, (a, b) in enumerate(zip(starts, np.flatnonzero(d["end"]) + 1, strict=True)):
        g = np.stack([ant_streams.gait_action(d["obs"][i], d["goal"][ep], i - a, joints) for i in range(a, b)])
        coef = np.sum(g * d["action"][a:b]) / np.sum(g * g)
        assert abs(coef - (-1.0 if d["mode"][a] else 1.0)) < 0.5, (ep, coef)


def test_scripted_ant_stream_is_a_benchmark_stream(tmp_path):
    spec = StreamSpec("ant_reacher", "torque_sign", "scripted", switch_every=1, blocks=2, max_actions=3)
    s = make_stream(spec, [0], str(tmp_path))
    assert s.obs.shape == (1, 6, 29) and list(s.mode[0]) == [0] * 3 + [1] * 3 and s.end[0].sum() == 2
    assert spec.key() != dataclasses.replace(spec, policy="random").key()
    assert spec.key() != "9ac248e128114dff"  # the earlier mode-blind gait ("trot-1"): its cache files are not reused
    assert sorted(np.load(tmp_path / f"{spec.key()}_0.npz").files) == ["action", "end", "mode", "next_obs", "obs"]


def test_fast_physics_streams_step_the_fast_model(tmp_path):
    """`physics="fast"` (`cohac detector-bench --physics fast`): the stream is the fast model stepped 25 times per
    action, cached under its own key; the thesis model's keys stay as they were; a pendulum has no fast model."""
    from cohac_jax.config import ConfigError

    spec = StreamSpec("ant_reacher", "torque_sign", "scripted", switch_every=1, blocks=2, max_actions=3)
    fast = dataclasses.replace(spec, physics="fast")
    assert fast.key() != spec.key() and fast.name.endswith("(fast physics)")
    s = make_stream(fast, [0], str(tmp_path))
    env = make_env("ant_reacher", 3, physics="fast")
    assert env.frame_skip == 25 and s.obs.shape == (1, 6, 29)
    d = {k: v[0] for k, v in (("obs", s.obs), ("action", s.action), ("next_obs", s.next_obs))}
    model = env.mj_model
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = d["obs"][0, :15], d["obs"][0, 15:]
    mujoco.mj_forward(model, data)
    data.ctrl[:] = np.clip(d["action"][0], -1, 1)  # mode 0: the action as it is
    for _ in range(env.frame_skip):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.r_[data.qpos, data.qvel], d["next_obs"][0], atol=1e-5)
    with pytest.raises(ConfigError, match="physics"):
        StreamSpec("pendulum", "torque_sign", "scripted", physics="fast")
