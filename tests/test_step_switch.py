"""Modes that switch inside episodes (`EnvConfig.switch_steps`): validated before compile, the mode process has the
intervals and order it promises, a switch that never comes changes nothing, and in training the env, the oracle's
module and the records follow the mode step by step, one episode carrying its mode over to the next."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from cohac_jax import plots as P
from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.envs.modes import switch_step
from cohac_jax.experiment import loop
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.hac.acting import EVENTS
from cohac_jax.plots.modes import mode_trace, trace_segments

TINY_HAC = HacConfig(levels=2, horizon=6, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3)


def tiny(agent: str, switch_steps: int, episodes: int = 6, **env) -> ExperimentConfig:
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(modes="torque_sign", max_actions=36, switch_steps=switch_steps, **env),
        hac=TINY_HAC,
        detector=DetectorConfig(max_modules=2, known_modes=2, window=12, batch_size=8, warmup_windows=1),
        protocol=ProtocolConfig(episodes=episodes, test_every=episodes, test_episodes_per_mode=1, chunk_episodes=3),
        seeds=(0, 1),
    )


@pytest.mark.parametrize("value", [1, -5, "often", True, 2.5])
def test_a_bad_interval_names_the_field(value):
    with pytest.raises(ConfigError, match=r"EnvConfig.switch_steps = .* is invalid: allowed an int in \[2, "):
        EnvConfig(switch_steps=value)


def test_switches_need_two_modes_and_one_episode_per_run():
    with pytest.raises(ConfigError, match=r"switch_steps = 100 is invalid: allowed 0 with one mode"):
        EnvConfig(modes="stationary", switch_steps=100)
    cfg = tiny("hac", 100)
    with pytest.raises(ConfigError, match=r"ProtocolConfig.envs_per_run = 2 is invalid: allowed 1 with env.switch"):
        cfg.replace(protocol=cfg.protocol.replace(envs_per_run=2))


def _chain(order: str, n_modes: int, every: int, steps: int = 20_000) -> np.ndarray:
    def body(m, k):
        nxt = switch_step(k, m, n_modes, every, order)
        return nxt, nxt

    _, modes = jax.lax.scan(body, jnp.zeros((), jnp.int32), jax.random.split(jax.random.PRNGKey(3), steps))
    return np.concatenate([[0], np.asarray(modes)])


def test_switch_intervals_are_geometric_with_the_given_mean_and_follow_the_order():
    cyc = _chain("cyclic", 3, 40)
    changed = np.flatnonzero(cyc[1:] != cyc[:-1])
    # 20,000 steps at 1/40: 500 switches expected, standard deviation about 22
    assert 400 < len(changed) < 600
    assert np.all(cyc[changed + 1] == (cyc[changed] + 1) % 3)  # cyclic: always the next mode
    assert abs(np.mean(np.diff(changed)) - 40) < 6
    rnd = _chain("random", 3, 40)
    changed = np.flatnonzero(rnd[1:] != rnd[:-1])
    steps = (rnd[changed + 1] - rnd[changed]) % 3
    assert 400 < len(changed) < 600 and set(steps.tolist()) == {1, 2}  # never to the same mode, both others


def test_a_switch_that_never_comes_changes_nothing():
    # one mode throughout either way: the episode schedule never reaches its first switch
    plain = loop.run(tiny("hac", 0, switch_every=100), progress=False)
    rare = loop.run(tiny("hac", 10**8, switch_every=100), progress=False)
    assert (rare["train"]["switches"] == 0).all()
    common = [c for c in plain["train"] if c in rare["train"]]
    pd.testing.assert_frame_equal(plain["train"][common], rare["train"][common])
    pd.testing.assert_frame_equal(plain["tests"], rare["tests"])


@pytest.mark.parametrize("agent", ["oracle", "cohac"])
def test_modes_switch_inside_episodes_and_carry_over(agent, tmp_path):
    out = loop.run(tiny(agent, 15), out=str(tmp_path / agent), progress=False, checkpoint=False)
    train = out["train"].sort_values(["run", "episode"])
    assert train["switches"].sum() > 10 and (train["switches"] > 0).mean() > 0.5
    for _, g in train.groupby("run"):
        # two modes, cyclic: an episode starts in the mode its predecessor ended in
        ends = (g["true_mode"].to_numpy() + g["switches"].to_numpy()) % 2
        np.testing.assert_array_equal(g["true_mode"].to_numpy()[1:], ends[:-1])
        # the steps of each mode add up to the episode
        per_mode = g[[c for c in g if "_mode_" in c]].to_numpy().sum(axis=1)
        np.testing.assert_array_equal(per_mode, g["length"].to_numpy())
    # the per-step trace from each episode's change points: its module x mode steps are the table's, step for step
    for run in (0, 1):
        seg, _ = trace_segments(str(tmp_path / agent), run=run)
        g = train[train["run"] == run]
        assert (g["n_events"] <= EVENTS).all() and seg["end"].iloc[-1] == g["length"].sum()
        steps = (seg["end"] - seg["start"]).groupby([seg["module"], seg["true_mode"]]).sum()
        for (k, j), n in steps.items():
            assert n == g[f"steps_module_{k}_mode_{j}"].sum(), (run, k, j)
        assert steps.sum() == g["length"].sum()
    if agent == "oracle":  # its module follows the true mode at every step
        assert train["steps_module_0_mode_1"].sum() == 0 and train["steps_module_1_mode_0"].sum() == 0
        assert out["summary"]["detector_matched_accuracy"]["mean"] == 1.0
    else:  # each window records the true mode at its close
        assert set(out["windows"]["true_mode"]) == {0, 1}
        # the preset's figure: success per mode of every agent; the mode trace of a run, switches and all
        assert os.path.getsize(P.FIGURES["per_mode"](str(tmp_path), tmp_path / "per_mode.png")) > 5_000
        per_seed = out["summary"]["detector_matched_accuracy"]["per_seed"]
        for run in (0, 1):
            fig = Figure()
            info = mode_trace(fig.subplots(), str(tmp_path / agent), run=run)
            assert info["accuracy"] == pytest.approx(per_seed[run], abs=1e-3)
        # a table written before the change points existed is refused, not drawn wrong
        with pytest.raises(ValueError, match="no per-step change points"):
            trace_segments(train.drop(columns=["events", "n_events"]))
