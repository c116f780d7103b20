"""Our envs under Brax's interface and wrappers; Brax's own SAC and PPO under our protocol.

Brax compiles its training loops slowly on a CPU: one module-level run of the `baselines-tiny` preset's two
pendulum Brax agents (through the command line, as a user runs them) feeds every test of the runs."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from brax.envs import training as brax_training
from brax.envs.base import Env as BraxEnv
from typer.testing import CliRunner

from cohac_jax import results as R
from cohac_jax.cli.main import app
from cohac_jax.config import ConfigError, EnvConfig
from cohac_jax.envs.brax_env import PhaseEnv, brax_env, training_wrap
from cohac_jax.envs.pendulum import PendulumState
from cohac_jax.experiment import brax_agents as B
from cohac_jax.experiment import config, loop, presets
from cohac_jax.experiment.config import ProtocolConfig

runner = CliRunner()


# ----------------------------------------------------------------------------------------------
# the env
@pytest.fixture(scope="module")
def wrapped():
    env = brax_env("pendulum", "torque_sign", switch_every=2, max_actions=5)
    # exactly Brax's own wrapping for a training env (VmapWrapper, EpisodeWrapper, AutoResetWrapper)
    w = brax_training.wrap(env, episode_length=5)
    return env, w, jax.jit(w.reset), jax.jit(w.step)


def test_env_speaks_brax(wrapped):
    env, w, reset, _ = wrapped
    assert isinstance(env, BraxEnv)
    assert (env.observation_size, env.action_size, env.backend) == (5, 1, "jax")
    s = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    assert s.obs.shape == (3, 5) and s.done.shape == (3,) and set(s.metrics) >= {"success"}
    assert type(training_wrap(env, 5)) is type(w)  # our wrap_env_fn is Brax's wrap for a training env
    with pytest.raises(ValueError, match="episode_length"):
        training_wrap(env, 7)


def test_modes_follow_each_envs_own_episodes_and_starts_are_fresh(wrapped):
    env, _, reset, step = wrapped
    s = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    first = np.asarray(s.obs)
    episodes, modes, starts = [], [], []
    for i in range(20):
        s = step(s, jnp.zeros((3, 1)))
        episodes.append(np.asarray(s.info["episode"]))
        modes.append(np.asarray(s.info["mode"]))
        if i % 5 == 4:  # the budget: a truncation (not a terminal) and a fresh start for the next episode
            assert (np.asarray(s.done) == 1).all() and (np.asarray(s.info["truncation"]) == 1).all()
            starts.append(np.asarray(s.obs))
    episodes, modes = np.stack(episodes), np.stack(modes)
    assert (episodes[:, 0] == np.arange(20) // 5 + (np.arange(20) % 5 == 4)).all()
    assert (modes == (episodes // 2) % 2).all()  # blocks of switch_every = 2 episodes, cyclic
    assert all(not np.allclose(x, first) for x in starts)  # each episode drew its own start and goal
    assert not np.allclose(starts[0], starts[1])


def test_success_is_terminal_and_the_mode_changes_the_physics():
    env = brax_env("pendulum", "torque_sign", switch_every=1, max_actions=50)
    step = jax.jit(env.step)
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    goal = s.obs[3:]
    at_goal = s.replace(pipeline_state=PendulumState(goal[0], goal[1]))
    n = step(at_goal, jnp.zeros((1,)))
    assert float(n.done) == 1.0 and float(n.metrics["success"]) == 1.0 and int(n.info["episode"]) == 1
    assert np.isclose(float(n.reward), float(env.env.dense_reward(n.obs[:3], jnp.zeros(1), goal)))
    away = s.replace(pipeline_state=PendulumState(jnp.float32(2.0), jnp.float32(0.0)))
    push = [step(away.replace(info={**away.info, "mode": jnp.int32(m)}), jnp.ones((1,))) for m in (0, 1)]
    dth = [float(p.obs[2]) for p in push]
    assert float(push[0].done) == 0.0 and dth[0] != dth[1]  # torque sign inverted in mode 1
    # actions in [-1, 1] span the env's torque box [-2, 2]
    full = step(away, jnp.full((1,), 5.0))
    assert np.isclose(float(full.obs[2]), dth[0])


def test_test_phase_env_fixes_modes_per_env_block():
    env = brax_env("pendulum", "torque_sign", max_actions=5, test=True)
    assert isinstance(env, PhaseEnv)
    w = training_wrap(env, 5)
    s = jax.jit(w.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    assert list(np.asarray(s.info["mode"])) == [0, 0, 1, 1]
    assert np.allclose(np.asarray(s.obs[:, 3:]), 0.0)  # the pendulum's test goal
    step = jax.jit(w.step)
    for _ in range(7):
        s = step(s, jnp.zeros((4, 1)))
    assert list(np.asarray(s.info["mode"])) == [0, 0, 1, 1]
    with pytest.raises(ValueError, match="multiple of 2"):
        w.reset(jax.random.split(jax.random.PRNGKey(0), 3))


# ----------------------------------------------------------------------------------------------
# configs: errors before anything compiles
def test_config_errors_name_the_field():
    small = dict(env=EnvConfig(max_actions=20, switch_every=4), protocol=ProtocolConfig(episodes=8, test_every=4))
    for kw, field in (
        (dict(brax=B.BraxConfig(num_envs=3, ppo_batch_size=3, ppo_num_minibatches=1)), "switch_every"),
        (dict(agent="brax_ppo", brax=B.BraxConfig(num_envs=4)), "ppo_unroll_length"),
        (dict(agent="brax_td3"), "agent"),
        (dict(brax=B.BraxConfig(num_envs=4, sac_min_replay_size=10_000)), "sac_min_replay_size"),
        (
            dict(env=EnvConfig(max_actions=20, switch_every=4, switch_steps=100), brax=B.BraxConfig(num_envs=4)),
            "steps = 100",
        ),
    ):
        with pytest.raises(ConfigError, match=field):
            B.BraxExperimentConfig(**{**small, **kw})
    for kw, field in ((dict(num_envs=0), "num_envs"), (dict(sac_hidden=[]), "sac_hidden"), (dict(sac_tau=0), "tau")):
        with pytest.raises(ConfigError, match=field):
            B.BraxConfig(**kw)
    with pytest.raises(ConfigError, match="num_envs"):
        B.BraxConfig(num_envs=3)  # must divide ppo_batch_size * ppo_num_minibatches


def test_preset_brax_section_is_validated_and_overrides_reach_only_brax_agents(tmp_path):
    p = presets.get("baselines")
    kinds = {label: type(cfg).__name__ for label, cfg in p.runs}
    assert kinds["brax_sac_ant"] == "BraxExperimentConfig" and kinds["cohac_ant"] == "ExperimentConfig"
    sac = dict(p.runs)["brax_sac_pendulum"]
    assert sac.brax.num_envs == 40 and sac.env.name == "pendulum" and sac.num_timesteps == 3_000_000
    assert presets.apply_overrides(sac, ["brax.num_envs=20"]).brax.num_envs == 20
    hac = dict(p.runs)["hac_pendulum"]
    assert presets.apply_overrides(hac, ["brax.num_envs=20"]) == hac
    bad = tmp_path / "bad.toml"
    bad.write_text('agents = ["hac"]\n[brax]\nnum_env = 4\n')
    with pytest.raises(ConfigError, match="num_env"):
        presets.get(str(bad))


# ----------------------------------------------------------------------------------------------
# Brax's agents end to end (one module-level run through the command line)
@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("baselines") / "baselines-tiny")
    res = runner.invoke(
        app,
        ["train", "--preset", "baselines-tiny", "--out", out, "--no-progress"]
        + ["--agent", "brax_sac_pendulum", "--agent", "brax_ppo_pendulum"],
    )
    assert res.exit_code == 0, res.output
    return out, res.output


def _protocol_columns() -> list[str]:
    m = {"success": np.zeros((2, 1, 1)), "length": np.zeros((2, 1, 1))}
    rows = R.test_rows(m, (0,), 0, 0, 0)
    return list(loop.with_setting(rows, config.ExperimentConfig(seeds=(0,))).columns)


@pytest.mark.slow
@pytest.mark.parametrize("label", ["brax_sac_pendulum", "brax_ppo_pendulum"])
def test_brax_agent_writes_the_protocols_tests_table(smoke, label):
    out, text = smoke
    assert f"{label}: test success over training" in text
    d = os.path.join(out, label)
    tests = pd.read_csv(os.path.join(d, "tests.csv"))
    assert list(tests.columns) == _protocol_columns() + ["env_steps"]
    cfg = dict(presets.get("baselines-tiny").runs)[label]
    assert len(tests) == cfg.runs * cfg.n_phases * 2
    assert sorted(tests["after_episodes"].unique()) == [2, 4]  # every test_every = 2 episodes' worth
    assert sorted(tests["seed"].unique()) == [0, 1] and sorted(tests["mode"].unique()) == [0, 1]
    assert tests["success"].between(0, 1).all() and tests["mean_length"].between(1, 20).all()
    steps = tests.groupby("phase")["env_steps"].first().to_list()
    assert steps[-1] >= cfg.num_timesteps and steps[0] >= cfg.steps_per_test
    summary = json.load(open(os.path.join(d, "summary.json")))
    assert summary["agent"] == cfg.agent and "final_success_per_mode" in summary
    loaded = R.load(d)  # what report_runs and the figures read
    assert loaded["config"]["brax"]["num_envs"] == 2


@pytest.mark.slow
def test_baselines_figure_and_report_take_the_runs(smoke):
    out, _ = smoke
    from cohac_jax import plots

    paths = plots.draw_all(out, os.path.join(out, "figures"))
    assert [os.path.basename(p) for p in paths] == ["fig_baselines.png"] and os.path.getsize(paths[0]) > 10_000
    from cohac_jax.grid import report as rr

    rows = rr.rows(out)
    assert {r["agent"] for r in rows} == {"brax_sac", "brax_ppo"} and all("final_success" in r for r in rows)


@pytest.mark.slow
def test_a_resumed_run_keeps_finished_seeds_and_retrains_the_rest_identically(smoke):
    out, _ = smoke
    d = os.path.join(out, "brax_sac_pendulum")
    full = pd.read_csv(os.path.join(d, "tests.csv"))
    R.atomic_write_text(os.path.join(d, "tests.csv"), full[full["run"] == 0].to_csv(index=False))  # seed 1 lost
    cfg = dict(presets.get("baselines-tiny").runs)["brax_sac_pendulum"]
    with pytest.raises(loop.RunDirError):
        B.run(cfg, out=d, progress=False)
    res = B.run(cfg, out=d, resume=True, progress=False)  # seed 0 kept, seed 1 trained again
    pd.testing.assert_frame_equal(res["tests"].reset_index(drop=True), full, check_dtype=False)


def test_episode_counted_runs_get_env_steps_from_their_training_lengths():
    from cohac_jax.plots.step_figure import env_steps_of

    train = pd.DataFrame({"run": [0] * 4 + [1] * 4, "episode": [0, 1, 2, 3] * 2, "length": [3, 5, 2, 4, 1, 1, 1, 1]})
    tests = pd.DataFrame({"run": [0, 0, 1, 1], "after_episodes": [2, 4, 2, 4], "mode": 0, "success": 0.5})
    got = env_steps_of({"tests": tests, "train": train})
    assert got.sort_values(["run", "after_episodes"])["env_steps"].to_list() == [8, 14, 2, 4]


def test_the_ant_traces_under_brax_wrappers_and_pmaps_with_other_axis_names():
    """Brax's SAC and PPO `pmap(env.reset)` (no axis name), then step the envs inside `pmap(..., axis_name='i')`.
    The ant's MJX model, cached on its first use inside the first pmap, must not carry that pmap's mesh into the
    second (Brax: "context mesh AbstractMesh('i': 1) should match the aval mesh ..."). Tracing shows it:
    nothing here compiles."""
    from cohac_jax.envs import ant_reacher

    ant_reacher.build_mjx_model.cache_clear()  # first use inside the pmap trace, as in Brax's train
    env = brax_env("ant_reacher", "torque_sign", switch_every=2, max_actions=3)
    w = brax_training.wrap(env, episode_length=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 2).reshape(1, 2, -1)
    s = jax.eval_shape(jax.pmap(w.reset), keys)
    act = jax.ShapeDtypeStruct((1, 2, env.action_size), jnp.float32)
    n = jax.eval_shape(jax.pmap(w.step, axis_name="i"), s, act)
    assert n.obs.shape == (1, 2, env.observation_size) and n.metrics["success"].shape == (1, 2)
