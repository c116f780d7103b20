"""`physics="fast"` of the ant reacher: the same task as the thesis model, simulated more cheaply (docs/results/
ant_fidelity.md). Tiny versions of experiments/ant_fidelity.py's checks: the thesis model in MuJoCo C, the fast one
as the env runs it (MJX; one compile of a batched step)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cohac_jax.bench import ant_streams as S
from cohac_jax.checkpoint import fingerprint
from cohac_jax.config import ConfigError, EnvConfig
from cohac_jax.envs import make_env
from cohac_jax.envs.ant_reacher import CONTROL_PERIOD, PHYSICS


@pytest.fixture(scope="module")
def envs():
    return make_env("ant_reacher", physics="thesis"), make_env("ant_reacher", physics="fast")


def test_config_field():
    assert EnvConfig().physics == "thesis"
    assert EnvConfig(name="ant_reacher", physics="fast").physics == "fast"
    with pytest.raises(ConfigError, match="physics"):
        EnvConfig(name="ant_reacher", physics="quick")
    with pytest.raises(ConfigError, match="physics"):
        EnvConfig(name="pendulum", physics="fast")
    with pytest.raises(ValueError, match="physics"):
        make_env("pendulum", physics="fast")
    # the default is not hashed: configs from before the field keep their fingerprints
    d = EnvConfig(name="ant_reacher").to_dict()
    old = {k: v for k, v in d.items() if k != "physics"}
    assert fingerprint({"env": d}) == fingerprint({"env": old})
    assert fingerprint({"env": {**d, "physics": "fast"}}) != fingerprint({"env": old})


@pytest.mark.parametrize("name", ["fig5_4", "fig5_8"])
def test_the_ants_cpu_presets_differ_from_the_thesis_only_as_their_comment_says(name):
    from cohac_jax.detector.config import DEFAULT_TEST_FIELDS, DetectorConfig
    from cohac_jax.experiment import presets
    from cohac_jax.grid import cpu_sweep

    thesis, cpu = dict(presets.get(name).runs), dict(presets.get(f"{name}-cpu").runs)
    assert set(cpu) == set(thesis)
    d0 = DetectorConfig()
    default_test = DEFAULT_TEST_FIELDS
    for label, cfg in cpu.items():
        t = thesis[label]
        assert cfg.env == t.env.replace(physics="fast") and cfg.seeds == t.seeds
        # the default detector's test over the thesis's pinned one (which never spawns on the ant)
        assert cfg.detector == t.detector.replace(**{f: getattr(d0, f) for f in default_test})
        assert cfg.hac == t.hac.replace(hidden=(64, 64), batch_size=256)
        assert cfg.protocol == t.protocol.replace(test_episodes_per_mode=50, chunk_episodes=40, envs_per_run=8)
    # a run of days: trained on its own, not in the pendulum's CPU grid
    assert f"{name}-cpu" not in cpu_sweep.cpu_presets()


def test_fast_keeps_the_task(envs):
    thesis, fast = envs
    a, b = thesis.mj_model, fast.mj_model
    assert fast.frame_skip * fast.timestep == pytest.approx(CONTROL_PERIOD)
    assert thesis.frame_skip * thesis.timestep == pytest.approx(CONTROL_PERIOD)
    ant = lambda m: m.body_rootid == m.body("torso").id  # noqa: E731
    for f in ("body_mass", "body_inertia", "body_pos", "body_quat"):
        np.testing.assert_array_equal(getattr(a, f)[ant(a)], getattr(b, f)[ant(b)], err_msg=f)
    for f in ("jnt_range", "dof_damping", "dof_armature", "actuator_gear", "actuator_ctrlrange", "opt.gravity"):
        get = (lambda m: m.opt.gravity) if f == "opt.gravity" else (lambda m, f=f: getattr(m, f))
        np.testing.assert_array_equal(get(a), get(b), err_msg=f)
    for f in ("subgoal_space", "end_goal_space", "end_goal_thresholds", "subgoal_thresholds", "max_actions"):
        assert getattr(thesis, f) == getattr(fast, f), f
    # the walls' inner faces stay at +-11.75 m: a torso pushed toward a wall stops there in both models
    for env in (thesis, fast):
        m = env.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = np.r_[11.0, 0.0, 0.3, 1.0, 0, 0, 0, *([0.0] * 8)]
        d.qvel[0] = 5.0
        for _ in range(100):
            mujoco.mj_step(m, d)
        assert 10.0 < d.qpos[0] < 11.75, env.physics
    assert PHYSICS["thesis"].integrator == "rk4" and PHYSICS["thesis"].iterations == 100


def _thesis_states(thesis, n_ep: int, T: int):
    """States (with warm start) before each action of thesis-C scripted trots in both modes, the command and mode."""
    m = thesis.mj_model
    d = mujoco.MjData(m)
    joints = S.joint_index(m)
    rng = np.random.default_rng(3)
    rows = []
    for ep in range(n_ep):
        mode = ep % 2
        sign = -1.0 if mode else 1.0
        goal, q0 = S.episode_start(thesis, rng)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0
        mujoco.mj_forward(m, d)
        for t in range(T):
            a = sign * S.gait_action(np.r_[d.qpos, d.qvel], goal, t, joints) + 0.1 * rng.normal(size=8)
            a = np.clip(a, -1.0, 1.0)
            rows.append((d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy(), a, mode))
            d.ctrl[:] = sign * a
            for _ in range(thesis.frame_skip):
                mujoco.mj_step(m, d)
            rows[-1] += (d.qpos.copy(),)
    return [np.asarray(x) for x in zip(*rows, strict=True)]


def test_fast_tracks_the_thesis_model_over_one_action(envs):
    """From thesis states (after the trot's first second), one action of the fast env moves the torso as the thesis
    model does (experiments/ant_fidelity.py: the full-size check), and 40 random actions never blow it up."""
    import jax
    import jax.numpy as jnp

    from cohac_jax.envs import mode_params

    thesis, fast = envs
    qpos, qvel, warm, act, mode, nxt = _thesis_states(thesis, n_ep=4, T=20)
    keep = np.tile(np.arange(20) >= 4, 4)  # past the start transient
    table = fast.mode_table("torque_sign")
    params = jax.vmap(lambda m: mode_params(table, m))(jnp.asarray(mode, jnp.int32))

    @jax.jit
    def step(params, q, v, w, a):  # one program for both checks (a CPU compile of MJX takes a while)
        def one(p, q, v, w, a):
            d = fast.step(p, fast.make_state(q, v, p).replace(qacc_warmstart=w), a)
            return d.qpos, d.qvel, d.qacc_warmstart

        return jax.vmap(one)(params, q, v, w, a)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    q, v, w = step(params, f32(qpos), f32(qvel), f32(warm), f32(act))
    out = np.asarray(q, np.float64)
    d_t, d_f = (nxt - qpos)[:, :2], (out - qpos)[:, :2]
    rel = np.linalg.norm(d_f - d_t, axis=1) / np.linalg.norm(d_t, axis=1)
    assert np.isfinite(out).all()
    assert np.median(rel[keep]) < 0.35, np.median(rel[keep])
    assert np.median(np.abs(out[keep, 2] - nxt[keep, 2])) < 0.03

    # random actions on from there: no NaN, no runaway (80 states x 40 actions; the state carried as qpos, qvel and
    # the solver's warm start, which is all of it here)
    acts = jax.random.uniform(jax.random.PRNGKey(0), (40, len(qpos), 8), minval=-1.0, maxval=1.0)
    for t in range(40):
        q, v, w = step(params, q, v, w, acts[t])
    q, v = np.asarray(q), np.asarray(v)
    assert np.isfinite(q).all() and np.isfinite(v).all()
    assert np.abs(v).max() < 100 and 0.0 < q[:, 2].min() and q[:, 2].max() < 3.0
