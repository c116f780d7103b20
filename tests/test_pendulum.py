"""The JAX pendulum against real MuJoCo, its spaces, and its modes."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import cohac_jax
from cohac_jax.envs import make_env
from cohac_jax.envs.base import mode_params
from cohac_jax.envs.modes import mode_schedule
from cohac_jax.envs.pendulum import Pendulum, PendulumState, wrap_angle

XML = os.path.join(os.path.dirname(cohac_jax.__file__), "assets", "pendulum.xml")


def test_matches_mujoco_from_random_states_and_torques():
    model = mujoco.MjModel.from_xml_path(XML)
    data = mujoco.MjData(model)
    env = Pendulum()
    params = mode_params(env.mode_table("stationary"), 0)
    step = jax.jit(env.step)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(10):
        th, w = rng.uniform(-np.pi, np.pi), rng.uniform(-8, 8)
        data.qpos[:] = th
        data.qvel[:] = w
        s = PendulumState(jnp.float32(th), jnp.float32(w))
        for _ in range(50):  # 1 s of simulated time
            u = rng.uniform(-2, 2)
            data.ctrl[:] = u
            for _ in range(env.substeps):
                mujoco.mj_step(model, data)
            s = step(params, s, jnp.array([u], jnp.float32))
            worst = max(worst, abs(float(s.theta) - data.qpos[0]), abs(float(s.theta_dot) - data.qvel[0]))
    # Same integrator (Euler, implicit damping); the gap is float32 rounding accumulated over 500
    # substeps vs MuJoCo's float64 (measured ~1e-5); a wrong sign, mass or damping gives > 1e-2.
    assert worst < 1e-4, worst


def test_spaces_and_projections():
    env = make_env("pendulum")
    assert (env.obs_dim, env.action_dim, env.end_goal_dim, env.subgoal_dim) == (3, 1, 2, 2)
    obs = env.observe(PendulumState(jnp.float32(2 * np.pi + 0.1), jnp.float32(20.0)))
    np.testing.assert_allclose(env.project_end_goal(obs), [0.1, 15.0], atol=1e-5)
    assert float(wrap_angle(jnp.float32(np.pi))) == pytest.approx(np.pi)
    states = jax.vmap(lambda k: env.reset(None, k))(jax.random.split(jax.random.PRNGKey(0), 500))
    assert float(states.theta.min()) >= np.pi / 4 and float(states.theta.max()) <= 7 * np.pi / 4
    assert float(jnp.abs(states.theta_dot).max()) <= 0.05
    goals = jax.vmap(env.sample_end_goal)(jax.random.split(jax.random.PRNGKey(1), 500))
    assert float(jnp.abs(goals[:, 0]).max()) <= 0.2793 and float(jnp.abs(goals[:, 1]).max()) <= 0.6
    np.testing.assert_array_equal(env.test_end_goal(jax.random.PRNGKey(0)), [0.0, 0.0])


def test_torque_sign_mode_inverts_actions():
    env = Pendulum()
    table = env.mode_table("torque_sign")
    s = PendulumState(jnp.float32(0.3), jnp.float32(0.0))
    a = jnp.array([1.5])
    inv = env.step(mode_params(table, 1), s, a)
    ref = env.step(mode_params(table, 0), s, -a)
    np.testing.assert_allclose([inv.theta, inv.theta_dot], [ref.theta, ref.theta_dot], rtol=1e-6)


def test_mode_swap_is_traced_no_recompile_and_per_run():
    env = Pendulum()
    table = env.mode_table("mass")
    traces = []

    @jax.jit
    def batched_step(modes, state, action):
        traces.append(1)  # runs once per compilation
        params = jax.vmap(lambda m: mode_params(table, m))(modes)
        return jax.vmap(env.step)(params, state, action)

    s = PendulumState(jnp.full((3,), 1.0), jnp.zeros((3,)))
    a = jnp.ones((3, 1))
    out1 = batched_step(jnp.array([0, 1, 2]), s, a)
    out2 = batched_step(jnp.array([2, 2, 0]), s, a)
    assert len(traces) == 1
    # each run follows its own mode: runs with the same mode agree, different masses differ
    assert float(out1.theta_dot[2]) == pytest.approx(float(out2.theta_dot[0]))
    assert float(out1.theta_dot[0]) == pytest.approx(float(out2.theta_dot[2]))
    assert abs(float(out1.theta_dot[1]) - float(out1.theta_dot[0])) > 1e-3


def test_mode_schedules():
    key = jax.random.PRNGKey(0)
    cyc = np.asarray(mode_schedule(key, 1000, 200, 2))
    assert cyc.tolist() == ([0] * 200 + [1] * 200) * 2 + [0] * 200
    rnd = np.asarray(mode_schedule(key, 3000, 200, 3, "random"))
    blocks = rnd[::200]
    assert np.all(blocks[1:] != blocks[:-1]) and set(blocks.tolist()) == {0, 1, 2}
    assert np.all(rnd.reshape(15, 200) == blocks[:, None])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: make_env("cartpole"), "allowed"),
        (lambda: make_env("pendulum", max_actions=0), "max_actions"),
        (lambda: Pendulum().mode_table("heavy"), "unknown mode set"),
        (lambda: mode_schedule(jax.random.PRNGKey(0), 10, 0, 2), "switch_every"),
        (lambda: mode_schedule(jax.random.PRNGKey(0), 10, -5, 2), "switch_every"),
        (lambda: mode_schedule(jax.random.PRNGKey(0), 10, 5, 2, "shuffled"), "allowed"),
        (lambda: Pendulum().check_action(np.zeros((4, 2))), "shape"),
        (lambda: Pendulum(subgoal_thresholds=(0.1,)), "one per goal dimension"),
        (lambda: Pendulum(end_goal_thresholds=(0.1, -1.0)), "end_goal_thresholds"),
        (lambda: Pendulum(max_actions=0), "max_actions"),
    ],
)
def test_bad_input_is_a_clear_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()
