"""Every agent trains inside the same compiled protocol; CoHAC's detector finds the hidden modes."""

import jax
import numpy as np
import pytest

from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.envs import make_env
from cohac_jax.experiment import loop, presets
from cohac_jax.experiment.agents import AGENTS, make_agent
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

TINY_HAC = HacConfig(levels=2, horizon=6, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3)
# the main job's smoke config (4 episodes of 40 actions, 2 seeds, a test phase every 2 episodes): its cohac, hac and
# oracle are the programs `cohac run --smoke` (test_main_job, the same worker: conftest.SHARED_WORKER) then finds
# in the disk cache
MAIN_SMOKE = dict(presets.get("main-smoke").runs)


def tiny(agent: str, **kw) -> ExperimentConfig:
    return MAIN_SMOKE.get(agent, MAIN_SMOKE["cohac"]).replace(agent=agent, **kw)


@pytest.mark.parametrize("agent", AGENTS)
def test_every_agent_trains_tests_and_checkpoints(agent, tmp_path):
    res = loop.run(tiny(agent), out=str(tmp_path), progress=False)
    train, tests = res["train"], res["tests"]
    assert len(train) == 4 * 2 and len(tests) == 2 * 2 * 2  # episodes x seeds; phases x modes x seeds
    losses = train[[c for c in train if c.startswith("critic_loss_")]].to_numpy()
    assert np.isfinite(losses).all() and (losses > 0).any()  # the critics actually trained
    assert train["true_mode"].tolist()[:4] == [0, 0, 0, 0] and set(train["true_mode"]) == {0, 1}
    if agent in ("cohac", "flat_cohac", "cohac_buffer"):
        assert len(res["windows"]) > 0 and {"active", "loss", "n_live"} <= set(res["windows"])
    # its whole state round-trips through a checkpoint
    from cohac_jax.checkpoint import Checkpointer, fingerprint

    ckpt = Checkpointer(str(tmp_path / "checkpoints"))
    back, meta = ckpt.restore(ckpt.latest(), res["state"], fingerprint(tiny(agent).to_dict()))
    ckpt.close()
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), back, res["state"])
    assert all(jax.tree_util.tree_leaves(same))


def test_agent_structure():
    env = make_env("pendulum")
    det = DetectorConfig(max_modules=3)
    cfg = HacConfig(levels=3)
    cohac = make_agent("cohac", env, cfg, det, n_modes=2)
    assert [lv.n_modules for lv in cohac.hac.levels] == [3, 1, 1] and cohac.detector is not None
    middle = make_agent("cohac", env, cfg, det, n_modes=2, moduled_level=1)
    assert [lv.n_modules for lv in middle.hac.levels] == [1, 3, 1] and middle.wiring.moduled_level == 1
    oracle = make_agent("oracle", env, cfg, det, n_modes=2)
    assert [lv.n_modules for lv in oracle.hac.levels] == [2, 1, 1] and oracle.wiring.oracle
    onehot = make_agent("onehot", env, cfg, det, n_modes=2)
    assert onehot.hac.levels[0].nets.obs_dim == env.obs_dim + 2 and onehot.hac.levels[1].nets.obs_dim == env.obs_dim
    ddpg = make_agent("ddpg", env, cfg, det, n_modes=2)
    lv = ddpg.hac.levels[0]
    assert ddpg.hac.L == 1 and lv.dense and lv.nets.goal_dim == 0 and lv.nets.q_bound is None
    flat = make_agent("flat_cohac", env, cfg, det, n_modes=2)
    assert flat.hac.L == 1 and flat.hac.levels[0].n_modules == 3
    buf = make_agent("cohac_buffer", env, cfg, det, n_modes=2)
    assert buf.detector.cfg.persistent_buffer
    with pytest.raises(ConfigError, match="max_modules"):
        make_agent("cohac", env, cfg, DetectorConfig(max_modules=1), n_modes=2)
    with pytest.raises(ConfigError, match="agent"):
        make_agent("sac", env, cfg, det, n_modes=2)


def test_cohac_detector_finds_the_two_pendulum_modes():
    # Mode blocks of 3 episodes x 144 steps. The bottom level acts at random (uniform torques): an untrained
    # actor's near-zero torques make the two torque signs indistinguishable, which is not what this tests.
    # Matched accuracy over every step (warm-up included) must be far above chance (0.5).
    cfg = ExperimentConfig(
        agent="cohac",
        env=EnvConfig(modes="torque_sign", max_actions=144, switch_every=3),
        hac=TINY_HAC.replace(horizon=12, updates_per_episode=1, random_action_prob=1.0),
        detector=DetectorConfig(max_modules=2, known_modes=2, window=72, batch_size=4, warmup_windows=4),
        protocol=ProtocolConfig(episodes=24, test_every=24, test_episodes_per_mode=0, chunk_episodes=24),
        seeds=(0, 1),
    )
    res = loop.run(cfg, progress=False)
    acc = res["summary"]["detector_matched_accuracy"]["per_seed"]
    assert min(acc) >= 0.75 and np.mean(acc) >= 0.8, acc
    assert res["summary"]["modules_used"] == [2, 2]
    assert all(d is not None and d <= 3 for d in res["summary"]["switch_delay_windows_median"])
    # after warm-up the windows' active module follows the true mode
    w = res["windows"]
    late = w[w["episode"] >= 12]
    agree = max((late["active"] == late["true_mode"]).mean(), (late["active"] != late["true_mode"]).mean())
    assert agree >= 0.8, agree
