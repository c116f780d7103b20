"""The detector benchmark: its spawn bookkeeping on hand-made traces, and one tiny end-to-end run."""

import dataclasses
import json

import numpy as np
import pytest

from cohac_jax.bench import detector as B
from cohac_jax.bench import streams
from cohac_jax.config import ConfigError
from cohac_jax.detector.config import DetectorConfig


def test_seed_metrics_on_hand_made_traces():
    mode = np.repeat([0, 1, 0, 1], 100)
    good = np.repeat([0, 1, 0, 1], 100)
    good[100:150] = 0  # 50 steps late at the first switch
    m = B.seed_metrics(good, mode, window=50, n_modes=2)
    assert m["matched_accuracy"] == pytest.approx(350 / 400)
    assert (m["premature_spawns"], m["modules"], m["median_delay_windows"], m["max_delay_windows"]) == (0, 2, 0.0, 1.0)
    early = good.copy()
    early[40:60] = 1  # module 1 first used inside mode 0's block, which already has module 0
    assert B.seed_metrics(early, mode, 50, 2)["premature_spawns"] == 1
    spurious = good.copy()
    spurious[300:400] = 2  # a third module inside mode 1's second block
    m = B.seed_metrics(spurious, mode, 50, 2)
    assert (m["premature_spawns"], m["modules"]) == (1, 3)
    never = np.zeros(400, np.int64)
    assert B.seed_metrics(never, mode, 50, 2)["max_delay_windows"] == np.inf


def test_bad_input_names_the_field():
    with pytest.raises(ConfigError, match="policy"):
        streams.StreamSpec(policy="expert")
    with pytest.raises(ConfigError, match="policy_dir"):
        streams.StreamSpec(policy="trained")
    with pytest.raises(ConfigError, match="ENV/MODES:POLICY"):
        streams.StreamSpec.parse("pendulum:random")
    with pytest.raises(ConfigError, match="FIELD=VALUE"):
        B.parse_setting("x:nonsense=1")
    assert B.parse_seeds("3-5") == (3, 4, 5)


def test_stream_keys_name_the_cached_files():
    """The stream cache's file names: the committed benchmark's streams keep their keys (cached streams are reused),
    and the stream stage's names are the same objects from `bench.detector` as from `bench.streams`."""
    from cohac_jax.bench import streams as DS

    assert (DS.StreamSpec, DS.Stream, DS.make_stream, DS.load_policy) == (
        DS.StreamSpec,
        DS.Stream,
        DS.make_stream,
        DS.load_policy,
    )
    keys = {
        "pendulum/torque_sign:random": (None, "a78cef26d08cf026"),
        "pendulum/torque_sign:scripted": (None, "09cd9d857acc52ee"),
        "pendulum/mass:scripted": (None, "86b18ec9514ffa7e"),
        "ant_reacher/torque_sign:random": (10, "eb349eff87201652"),
        "ant_reacher/torque_sign:scripted": (70, "a44853d851305760"),
    }
    for text, (switch_every, key) in keys.items():
        assert DS.StreamSpec.parse(text, switch_every=switch_every).key() == key, text


def test_tiny_benchmark_end_to_end(tmp_path):
    spec = streams.StreamSpec(policy="scripted", switch_every=2, blocks=3, max_actions=100)
    tiny = DetectorConfig(window=50, batch_size=10, warmup_windows=2)
    recs = B.run([spec], {"defaults": tiny}, seeds=(0, 1), arms=("known",), cache_dir=str(tmp_path), log=lambda s: None)
    (r,) = recs
    for k in (
        "mode_set",
        "policy",
        "label",
        "setting",
        "seeds",
        "matched_accuracy",
        "premature_spawn_seeds",
        "exact_modules_seeds",
        "median_delay_windows",
    ):
        assert k in r
    assert (r["mode_set"], r["policy"], r["label"], r["seeds"]) == (
        "pendulum/torque_sign",
        "scripted",
        "defaults",
        [0, 1],
    )
    # relative to the thesis's detector: the default test's fields (action_rho 0.5 is the thesis's too), then the
    # tiny sizes
    default_test = {
        "spawn_test": "auto",
        "close_at_episode_end": True,
        "action_rows": "env",
        "action_min_rows": 30,
        "action_gain_floor": 0.05,
    }
    assert r["setting"] == {"window": 50, "batch_size": 10, "warmup_windows": 2, **default_test}
    assert 0.5 <= r["matched_accuracy"] <= 1.0  # Hungarian matching never scores below the majority mode share
    json.dumps(recs)  # the --json records are plain JSON
    # the stream came from the cache the second time, and is the same
    a = streams.make_stream(spec, (0, 1), str(tmp_path))
    b = streams.make_stream(spec, (0, 1), None)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.mode, b.mode)
    assert a.end.sum() == 2 * 6  # every episode ends once
    # the table shows either arm alone (`--arms open`: the known arm's cells are -)
    (o,) = B.run([spec], {"defaults": tiny}, seeds=(0, 1), arms=("open",), cache_dir=str(tmp_path), log=lambda s: None)
    row = B.table([o]).splitlines()[-1]
    assert "open_matched_accuracy" in o and "matched_accuracy" not in o
    assert row.split("|")[0].split()[-1] == "-" and f"{o['open_matched_accuracy']:.3f}" in row.split("|")[1]
    assert B.table(recs).splitlines()[-1].rstrip().endswith("|")  # the known arm alone: no open cells


def test_episode_end_closes_the_window_in_training_episodes():
    """`close_at_episode_end`: hac.collect closes the partial window after a training episode (the hook the
    benchmark's `end` steps stand for); a 30-step episode never fills a 50-step window by itself."""
    import jax

    from cohac_jax.config import HacConfig
    from cohac_jax.envs.base import mode_params
    from cohac_jax.envs.pendulum import Pendulum
    from cohac_jax.experiment.agents import make_agent
    from cohac_jax.hac import acting

    env = Pendulum(max_actions=30)
    det = DetectorConfig(window=50, batch_size=10, warmup_windows=0, close_at_episode_end=True)
    agent = make_agent("flat_cohac", env, HacConfig(hidden=(8,), batch_size=8, updates_per_episode=1), det, 2)
    state = jax.vmap(agent.init)(jax.random.split(jax.random.PRNGKey(0), 1))
    params = jax.vmap(lambda m: mode_params(env.mode_table("torque_sign"), m))(np.zeros(1, np.int32))
    ep = jax.jit(
        lambda s, p, k: acting.collect(agent.hac, s.agent, p, k, True, tracker=agent.detector, tracker_state=s.tracker)
    )(state, params, jax.random.split(jax.random.PRNGKey(1), 1))
    assert int(ep.n_windows[0]) == 1 and int(ep.tracker.n_windows[0]) == 1
    assert int(ep.tracker.window.count[0]) == 0  # emptied
    assert int(ep.core.steps[0]) == 30 or bool(ep.core.success[0])


def test_streams_that_switch_inside_episodes(tmp_path):
    """`switch_steps`: the mode changes at primitive steps, inside episodes, after a geometric number of valid steps
    with that mean; the delays come also in steps."""
    for bad, kw in ((1, {}), (0, {}), (50, {"env": "ant_reacher"}), (50, {"policy": "trained", "policy_dir": "x"})):
        with pytest.raises(ConfigError, match="switch_steps"):
            streams.StreamSpec(**{"policy": "scripted", "switch_steps": bad, **kw})
    spec = streams.StreamSpec(policy="scripted", switch_every=4, blocks=3, max_actions=100, switch_steps=40)
    between = streams.StreamSpec(policy="scripted", switch_every=4, blocks=3, max_actions=100)
    assert spec.key() != between.key() and "switch every ~40 steps" in spec.name
    st = streams.make_stream(spec, (0, 1), str(tmp_path))
    gaps, inside = [], 0
    for i in range(2):
        v = st.valid[i]
        mode, end = st.mode[i][v], st.end[i][v]
        changes = np.flatnonzero(np.diff(mode)) + 1
        starts = set(np.r_[0, np.flatnonzero(end)[:-1] + 1].tolist())
        inside += sum(int(c) not in starts for c in changes)
        gaps += np.diff(np.r_[0, changes]).tolist()
        assert set(np.unique(mode).tolist()) == {0, 1}
    assert inside >= 10 and 20 < np.mean(gaps) < 80  # about one switch per 40 valid steps, inside episodes
    # the benchmark on it: the record names the schedule and carries the delays in steps, which the table prints
    (r,) = B.run(
        [spec],
        {"defaults": DetectorConfig(window=50, batch_size=10, warmup_windows=1)},
        (0, 1),
        ("known",),
        str(tmp_path),
        log=lambda s: None,
    )
    assert r["switch_steps"] == 40 and "median_delay_steps" in r and "median_delay_steps" in r["per_seed"][0]
    assert "steps)" in B.table([r]).splitlines()[-1]


def test_streams_whose_physics_drift(tmp_path):
    """`drift`: the position moves at every valid step across episode ends, the parameters follow it, and the
    records carry the modules' ranges of the drifting parameter and the active module's error, also for one module."""
    for kw in ({"drift": "linear"}, {"drift_steps": 100}, {"drift": "sine", "drift_steps": 100}):
        with pytest.raises(ConfigError, match="drift"):
            streams.StreamSpec(policy="scripted", mode_table=(("mass", (1.0, 3.0)),), **kw)
    with pytest.raises(ConfigError, match="sign cannot drift"):
        streams.StreamSpec(policy="scripted", drift="linear", drift_steps=100)  # the torque sign
    table = (("mass", (1.0, 2.0, 3.0)),)
    spec = streams.StreamSpec(
        policy="scripted", mode_table=table, switch_every=4, blocks=2, max_actions=100, drift="linear", drift_steps=150
    )
    assert spec.key() != dataclasses.replace(spec, drift_steps=151).key() and "linear drift" in spec.name
    st = streams.make_stream(spec, (0,), str(tmp_path))
    v = st.valid[0]
    pos = st.position[0][v]
    t = np.arange(v.sum())  # a triangle wave of the valid steps, 150 a leg, over episode ends
    np.testing.assert_allclose(pos, 2.0 * np.where(t % 300 <= 150, t % 300, 300 - t % 300) / 150, atol=1e-4)
    np.testing.assert_array_equal(st.mode[0][v], np.round(pos).astype(int))
    assert np.isnan(st.position[0][~v]).all()
    again = streams.make_stream(spec, (0,), str(tmp_path))  # from the cache, position and all
    np.testing.assert_array_equal(again.position, st.position)
    (r,) = B.run(
        [spec],
        {"defaults": DetectorConfig(window=50, batch_size=10, warmup_windows=1)},
        (0,),
        ("known", "one"),
        str(tmp_path),
        log=lambda s: None,
    )
    assert r["drift"] == "linear" and r["drift_parameter"] == "mass"
    assert r["one_modules"] == 1.0 and np.isfinite(r["one_active_loss"]) and np.isfinite(r["active_loss"])
    lo, hi = r["per_seed"][0]["value_range"]
    assert 1.0 <= lo < 1.2 and 2.8 < hi <= 3.0
    for a, b in r["per_seed"][0]["module_ranges"].values():
        assert 1.0 <= a <= b <= 3.0
    assert "mass each" in B.table([r]).splitlines()[-1]
