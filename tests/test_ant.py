"""Ant Reacher (MJX) against its spec and against MuJoCo's C simulator.

MJX on a CPU compiles slowly, so every test shares one jitted `reset` and one jitted `step` (params are
a traced argument, so both torque-sign modes reuse the same compile).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cohac_jax.envs import make_env
from cohac_jax.envs.ant_reacher import INIT_JOINTS, MIN_START_GOAL_DIST, WALLS, AntReacher
from cohac_jax.envs.base import mode_params


@pytest.fixture(scope="module")
def env() -> AntReacher:
    env = make_env("ant_reacher")
    assert isinstance(env, AntReacher)
    return env


@pytest.fixture(scope="module")
def table(env):
    return env.mode_table("torque_sign")


@functools.cache
def _jitted(env: AntReacher):
    return jax.jit(env.reset), jax.jit(env.step)


def _start(env, table, goal=(0.0, 0.0, 0.5), seed=0):
    reset, _ = _jitted(env)
    return reset(mode_params(table, 0), jax.random.key(seed), jnp.asarray(goal, jnp.float32))


def _c_rollout(env, qpos, qvel, actions):
    """MuJoCo C on the same MjModel (float64): `frame_skip` mj_step calls per action."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    out = []
    for a in actions:
        d.ctrl[:] = a
        for _ in range(env.frame_skip):
            mujoco.mj_step(m, d)
        out.append((d.qpos.copy(), d.qvel.copy()))
    return out


def _mjx_rollout(env, table, state, actions, mode=0):
    _, step = _jitted(env)
    out = []
    for a in actions:
        state = step(mode_params(table, mode), state, jnp.asarray(a, jnp.float32))
        out.append((np.asarray(state.qpos, np.float64), np.asarray(state.qvel, np.float64)))
    return out


def test_dims_and_projections(env, table):
    assert (env.obs_dim, env.action_dim, env.end_goal_dim, env.subgoal_dim) == (29, 8, 3, 5)
    assert env.action_space.low == (-1.0,) * 8 and env.action_space.high == (1.0,) * 8
    assert jax.tree_util.tree_leaves(table)[0].shape == (2, 8) and env.n_modes("torque_sign") == 2
    assert env.n_modes("stationary") == 1
    obs = jnp.zeros(29).at[:3].set(jnp.array([1.0, -2.0, 1.7])).at[15:17].set(jnp.array([5.0, -0.5]))
    np.testing.assert_allclose(env.project_end_goal(obs), [1.0, -2.0, 1.7])
    np.testing.assert_allclose(env.project_subgoal(obs), [1.0, -2.0, 1.0, 3.0, -0.5])  # min(z,1), clip(vx)
    np.testing.assert_allclose(env.dense_reward(obs, jnp.zeros(8), jnp.array([1.0, 1.0, 1.7])), -3.0)
    assert env.test_end_goal(jax.random.key(0)).shape == (3,)

    s = _start(env, table)
    o = env.observe(s)
    assert o.shape == (29,) and o.dtype == jnp.float32
    np.testing.assert_allclose(o[2:15], [0.55, 1, 0, 0, 0, *INIT_JOINTS])
    np.testing.assert_array_equal(o[15:], 0.0)


def test_reset_keeps_start_far_from_goal(env, table):
    goals = [(0.0, 0.0, 0.5), (9.5, 9.5, 0.5), (-9.5, 3.0, 0.45), (2.0, -7.0, 0.55), (-4.0, -4.0, 0.5)]
    for i, g in enumerate(goals):
        for seed in range(3):
            xy = np.asarray(_start(env, table, g, seed=10 * i + seed).qpos[:2])
            assert np.all(np.abs(xy) <= 9.5)
            assert np.linalg.norm(xy - np.asarray(g[:2])) > MIN_START_GOAL_DIST, (g, xy)


def test_mjx_matches_mujoco_c(env, table):
    # Tolerances. Both sims run the same MjModel; MJX in float32, C in float64, so agreement is bounded by
    # float32 rounding (eps 1.2e-7 on values of size ~1-6, over 15-30 RK4 substeps of 4 stages): measured
    # gaps below 2e-5, checked at 1e-4. Contacts add one real difference: MJX's plane-contact tangent
    # frame is world-fixed while C aligns it with the capsule, so the 4-edge friction pyramid is rotated
    # and *sliding* feet feel different friction (elliptic cones in both sims shrink the gap to ~1e-5,
    # which confirms the cause). Hence three cases:
    s0 = _start(env, table)
    q0, v0 = np.asarray(s0.qpos, np.float64), np.zeros(14)
    rng = np.random.default_rng(0)

    # 1) in the air (torso at 2.5 m, falls ~0.9 m in 2 actions, no contacts): actuators, gear, joint
    #    dynamics and RK4 only, so float32-tight.
    q_air = q0.copy()
    q_air[2] = 2.5
    acts = rng.uniform(-1, 1, (2, 8)).astype(np.float32)
    s_air = s0.replace(qpos=jnp.asarray(q_air, jnp.float32))
    for (qm, vm), (qc, vc) in zip(_mjx_rollout(env, table, s_air, acts), _c_rollout(env, q_air, v0, acts), strict=True):
        np.testing.assert_allclose(qm, qc, atol=1e-4)
        np.testing.assert_allclose(vm, vc, atol=1e-4)

    # 2) landing from the start pose with zero torque: contacts but no sliding (measured gap ~1e-7).
    acts = np.zeros((2, 8), np.float32)
    for (qm, vm), (qc, vc) in zip(_mjx_rollout(env, table, s0, acts), _c_rollout(env, q0, v0, acts), strict=True):
        np.testing.assert_allclose(qm, qc, atol=1e-4)
        np.testing.assert_allclose(vm, vc, atol=1e-3)

    # 3) random torques on the ground: feet slide, so the pyramid orientation shows. Over 16 random
    #    sequences the gap after 1-2 actions stayed below 0.07 in qpos and 1.2 in qvel (speeds reach
    #    ~4); checked at 0.1 / 1.5, which still catches any modelling error (gear 150 instead of 16,
    #    wrong frame skip, wrong sign) by orders of magnitude.
    acts = rng.uniform(-1, 1, (2, 8)).astype(np.float32)
    for (qm, vm), (qc, vc) in zip(_mjx_rollout(env, table, s0, acts), _c_rollout(env, q0, v0, acts), strict=True):
        np.testing.assert_allclose(qm, qc, atol=0.1)
        np.testing.assert_allclose(vm, vc, atol=1.5)


def test_inverted_mode_negates_action(env, table):
    s0 = _start(env, table, seed=3)
    a = np.random.default_rng(1).uniform(-1, 1, (1, 8)).astype(np.float32)
    ((q_inv, v_inv),) = _mjx_rollout(env, table, s0, a, mode=1)
    ((q_neg, v_neg),) = _mjx_rollout(env, table, s0, -a, mode=0)
    ((q_pos, _),) = _mjx_rollout(env, table, s0, a, mode=0)
    np.testing.assert_array_equal(q_inv, q_neg)  # sign * clip(a) == clip(-a) exactly
    np.testing.assert_array_equal(v_inv, v_neg)
    assert np.abs(q_inv - q_pos).max() > 1e-2  # and the mode does change the motion


def test_walls(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    boxes = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(boxes) == 4 == len(WALLS)
    centres = sorted(tuple(np.round(d.geom_xpos[g], 6)) for g in boxes)
    assert centres == sorted([(12.0, 0.0, 0.4), (-12.0, 0.0, 0.4), (0.0, 12.0, 0.4), (0.0, -12.0, 0.4)])
    for g in boxes:
        assert m.geom_contype[g] == 1 and m.geom_conaffinity[g] == 1
        assert sorted(m.geom_size[g])[:2] == pytest.approx([0.25, 0.4])
    # the ant actually hits a wall: torso next to the east wall touches it
    d.qpos[:] = [11.5, 0.0, 0.55, 1, 0, 0, 0, *INIT_JOINTS]
    mujoco.mj_forward(m, d)
    east = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "east_wall_geom")
    assert d.ncon > 0 and np.any(d.contact.geom == east)
    assert env.mjx_model.ngeom == m.ngeom  # the MJX model compiled from the same MjModel
