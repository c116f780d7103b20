"""Reliability: divergence stops a run cleanly, one directory has one writer, invalid configs never compile."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_protocol import tiny

from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import loop
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.experiment.programs import DivergenceError
from cohac_jax.results import load


def test_a_nan_stops_the_run_at_the_next_chunk_and_keeps_what_was_written(tmp_path, monkeypatch):
    cfg = tiny("hac", chunk=2)
    real, calls = protocol.train_chunk, []

    def poisoned(agent, mode_set, n_envs, state, modes):
        calls.append(1)
        if len(calls) == 3:  # the chunk of episodes 4..5: poison run 1's bottom critic
            lv = state.agent.levels[0]
            bad = jax.tree_util.tree_map(lambda x: x.at[1].set(jnp.nan), lv.critic)
            state = state.replace(agent=state.agent.replace(levels=(lv.replace(critic=bad), *state.agent.levels[1:])))
        return real(agent, mode_set, n_envs, state, modes)

    monkeypatch.setattr(protocol, "train_chunk", poisoned)
    with pytest.raises(DivergenceError, match=r"run 1 \(seed 1\), training episode 4"):
        loop.run(cfg, out=str(tmp_path), progress=False)
    res = load(str(tmp_path))  # everything written before the bad chunk is intact and loadable
    assert sorted(res["train"]["episode"].unique()) == [0, 1, 2, 3]
    monkeypatch.setattr(protocol, "train_chunk", real)
    done = loop.run(cfg, out=str(tmp_path), resume=True, progress=False)  # resumes from the last good one
    ref = loop.run(cfg, progress=False)
    pd.testing.assert_frame_equal(
        done["train"].drop(columns="chunk").reset_index(drop=True),
        ref["train"].drop(columns="chunk").reset_index(drop=True),
        check_dtype=False,
    )


def test_two_runs_cannot_share_an_output_directory(tmp_path):
    lock = loop._lock(str(tmp_path))  # as a live run holds it
    try:
        with pytest.raises(loop.RunDirError, match="in use by another run"):
            loop.run(tiny("hac"), out=str(tmp_path), progress=False)
    finally:
        loop.unlock(lock)
    assert not os.path.exists(tmp_path / "train.csv")


SECTIONS = {"env": EnvConfig, "hac": HacConfig, "detector": DetectorConfig, "protocol": ProtocolConfig}
# values no field of any section accepts: negative numbers, NaN, infinities, an unknown string, a list of
# non-positive sizes
BAD_VALUES = st.one_of(
    st.integers(-(10**6), -1),
    st.floats(max_value=-1e-9),
    st.just(float("nan")),
    st.just(float("inf")),
    st.just("x"),
    st.lists(st.integers(-3, 0), min_size=1, max_size=3),
)


@settings(max_examples=150, deadline=None)
@given(section=st.sampled_from(sorted(SECTIONS)), data=st.data(), value=BAD_VALUES)
def test_random_invalid_fields_are_rejected_with_the_field_named(section, data, value):
    cls = SECTIONS[section]
    field = data.draw(st.sampled_from([f.name for f in dataclasses.fields(cls)]))
    with pytest.raises(ConfigError, match=field):
        cls(**{field: value})


@settings(max_examples=40, deadline=None)
@given(
    episodes=st.integers(1, 5000),
    test_every=st.integers(1, 500),
    per_mode=st.integers(0, 300),
    levels=st.integers(1, 4),
    horizon=st.integers(1, 20),
    alpha=st.floats(0, 1),
    phi=st.floats(0, 1),
)
def test_random_valid_configs_construct(episodes, test_every, per_mode, levels, horizon, alpha, phi):
    cfg = ExperimentConfig(
        agent="cohac",
        hac=HacConfig(levels=levels, horizon=horizon),
        detector=DetectorConfig(alpha=alpha, phi=phi),
        protocol=ProtocolConfig(episodes=episodes, test_every=test_every, test_episodes_per_mode=per_mode),
    )
    assert protocol.plan(cfg.protocol)[-1].start <= episodes


@settings(max_examples=60, deadline=None)
@given(section=st.sampled_from(sorted(SECTIONS)), data=st.data(), value=BAD_VALUES)
def test_random_bad_command_line_overrides_are_rejected(section, data, value):
    import json

    from cohac_jax.experiment import presets

    field = data.draw(st.sampled_from([f.name for f in dataclasses.fields(SECTIONS[section])]))
    text = (
        json.dumps(value)
        if not isinstance(value, float) or value == value and abs(value) != float("inf")
        else str(value)
    )
    cfg = presets.get("quick-smoke").runs[0][1]
    with pytest.raises(ConfigError, match=field):
        presets.apply_overrides(cfg, [f"{section}.{field}={text}"])
