"""The ant's benchmark streams (ant_streams.py): MuJoCo's C engine on the env's model, modes as the env applies them."""

import mujoco
import numpy as np

from cohac_jax import ant_streams
from cohac_jax.detector_bench import StreamSpec, make_stream
from cohac_jax.envs import make_env


def test_ant_stream_is_the_env_model_with_the_modes_action_sign(tmp_path):
    env = make_env("ant_reacher", 6)
    d = ant_streams.rollouts(env, "torque_sign", np.array([1, 0]), seed=3)
    assert d["obs"].shape == (12, 29) and d["action"].shape == (12, 8) and d["end"].sum() == 2
    np.testing.assert_array_equal(d["mode"], [1] * 6 + [0] * 6)
    np.testing.assert_array_equal(d["obs"][1:6], d["next_obs"][:5])  # consecutive steps of one episode
    # mode 1's first step = mode 0's model driven by the negated action, from the same start
    model, (_, sign1) = env.mj_model, ant_streams.mode_models(env, "torque_sign")[1]
    np.testing.assert_array_equal(sign1, -np.ones(8))
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = d["obs"][0, :15], d["obs"][0, 15:]
    mujoco.mj_forward(model, data)
    data.ctrl[:] = -np.clip(d["action"][0], -1, 1)
    for _ in range(env.frame_skip):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.r_[data.qpos, data.qvel], d["next_obs"][0], atol=1e-5)
    # the benchmark caches it like the pendulum's streams
    spec = StreamSpec(env="ant_reacher", modes="torque_sign", policy="random", switch_every=1, blocks=2, max_actions=4)
    s = make_stream(spec, [0], str(tmp_path))
    assert s.obs.shape == (1, 8, 29) and list(s.mode[0]) == [0] * 4 + [1] * 4
    np.testing.assert_array_equal(make_stream(spec, [0], str(tmp_path)).obs, s.obs)  # from the cache
