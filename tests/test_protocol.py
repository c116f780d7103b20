"""The protocol: chunking never changes results; kill -9 and resume equals an uninterrupted run."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from cohac_jax.checkpoint import CheckpointError
from cohac_jax.config import ConfigError, EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import loop, presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny(agent="cohac", chunk=5, episodes=10, test_every=5, **proto):
    """The main job's smoke agents (the shape-determining fields of `main-smoke`'s cohac, hac and oracle): their
    initial states, 2-episode training chunks and test phases are programs test_agents compiled before, on this
    worker (conftest.SHARED_WORKER)."""
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(modes="torque_sign", max_actions=40, switch_every=3),
        hac=HacConfig(levels=2, horizon=20, hidden=(16,), batch_size=16, updates_per_episode=2, buffer_episodes=4),
        detector=DetectorConfig(max_modules=2, known_modes=2, window=20),
        protocol=ProtocolConfig(
            episodes=episodes, test_every=test_every, test_episodes_per_mode=2, chunk_episodes=chunk, **proto
        ),
        seeds=(0, 1),
    )


def test_plan_cuts_chunks_at_test_phases():
    chunks = protocol.plan(ProtocolConfig(episodes=12, test_every=5, test_episodes_per_mode=1, chunk_episodes=3))
    assert [(c.kind, c.start, c.n) for c in chunks] == [
        ("train", 0, 3),
        ("train", 3, 2),
        ("test", 5, 0),
        ("train", 5, 3),
        ("train", 8, 2),
        ("test", 10, 1),
        ("train", 10, 2),
    ]


def test_training_modes_follow_the_schedule():
    cfg = tiny(episodes=12)
    modes = protocol.training_modes(cfg)
    assert modes.shape == (2, 12)
    assert modes[0].tolist() == [0, 0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 1]
    adv = protocol.training_modes(tiny(episodes=12, test_advances_schedule=True))
    # each test phase (2 modes x 2 episodes) shifts the schedule by 4: episode 5 sits at global index 9
    # (block 3, mode 1), episode 8 at 12 (block 4, mode 0), episode 10 at 18 (block 6, mode 0)
    assert adv[0].tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0]


def test_chunk_size_does_not_change_results():
    # 2-episode chunks (cut at 2, 4, 6, 8) against 5-episode ones (cut at 5), one test phase at the end: the
    # 2-episode chunk is main-smoke's (test_agents compiled it), the 5-episode one the tests below reuse
    one = loop.run(tiny(chunk=2, test_every=10), progress=False)
    five = loop.run(tiny(chunk=5, test_every=10), progress=False)
    for table in ("tests", "train", "windows"):
        a, b = one[table].drop(columns="chunk"), five[table].drop(columns="chunk")
        assert len(a) > 0
        pd.testing.assert_frame_equal(a, b)


def test_kill_at_random_moments_and_resume_equals_uninterrupted(tmp_path):
    """SIGKILL the training process at random moments (while compiling, mid-chunk, mid-write), resume each
    time; no results file is ever half-written, and the final results equal an uninterrupted run's."""
    import random

    ref = loop.run(tiny("hac", chunk=2), out=str(tmp_path / "ref"), progress=False)
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": os.path.join(ROOT, "src")}
    script = (
        "import sys; sys.path.insert(0, {!r}); from test_protocol import tiny; from cohac_jax.experiment import loop; "
        "loop.run(tiny('hac', chunk=2), out={!r}, resume=True, progress=False)"
    ).format(os.path.join(ROOT, "tests"), str(out))
    rng = random.Random(os.environ.get("COHAC_KILL_SEED", "0"))
    kills = 0
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", script], env=env)
        # wait until this attempt has written something new, then kill it a random moment later
        mark = len(list(out.glob("*.csv"))) and os.path.getmtime(out / "train.csv")
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if (out / "train.csv").exists() and os.path.getmtime(out / "train.csv") != mark:
                break
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 1.5))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
        for table in ("train", "tests"):
            f = out / f"{table}.csv"
            if f.exists() and f.stat().st_size > 1:  # (a table with no rows yet is an empty line)
                pd.read_csv(f)  # parses: never truncated
    res = loop.run(tiny("hac", chunk=2), out=str(out), resume=True, progress=False)
    assert kills >= 1
    for table in ("tests", "train"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "ref" / f"{table}.csv"), pd.read_csv(out / f"{table}.csv"))
        pd.testing.assert_frame_equal(
            ref[table].reset_index(drop=True), res[table].reset_index(drop=True), check_dtype=False
        )


def test_output_dir_is_protected(tmp_path):
    cfg = tiny("hac", episodes=2)  # the kill test's programs (2-episode chunks, 2 test episodes per mode)
    cfg = cfg.replace(protocol=cfg.protocol.replace(test_every=2, chunk_episodes=2))
    loop.run(cfg, out=str(tmp_path), progress=False)
    before = (tmp_path / "train.csv").read_text()
    mask = os.umask(0)
    os.umask(mask)
    for f in ("train.csv", "tests.csv", "config.json", "summary.json"):  # atomic writes keep the usual permissions
        assert os.stat(tmp_path / f).st_mode & 0o777 == 0o666 & ~mask, f
    with pytest.raises(loop.RunDirError, match="already holds results"):
        loop.run(cfg, out=str(tmp_path), progress=False)
    other = cfg.replace(hac=cfg.hac.replace(gamma=0.9))
    with pytest.raises(loop.RunDirError, match="different config"):
        loop.run(other, out=str(tmp_path), resume=True, progress=False)
    assert (tmp_path / "train.csv").read_text() == before
    # a tampered checkpoint is refused, not used
    steps = [d for d in (tmp_path / "checkpoints").iterdir() if d.name.isdigit()]
    for f in (steps[-1] / "meta").rglob("*"):
        if f.is_file():
            f.write_text("{not json")
    with pytest.raises(CheckpointError):
        loop.run(cfg, out=str(tmp_path), resume=True, progress=False)
    assert (tmp_path / "train.csv").read_text() == before
    # so is a truncated one (its array files cut in half)
    (tmp_path / "checkpoints").rename(tmp_path / "tampered")
    loop.run(cfg, out=str(tmp_path / "fresh"), progress=False)
    steps = [d for d in (tmp_path / "fresh" / "checkpoints").iterdir() if d.name.isdigit()]
    for f in (steps[-1] / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(CheckpointError):
        loop.run(cfg, out=str(tmp_path / "fresh"), resume=True, progress=False)


def test_every_preset_resolves_and_bad_presets_are_clear(tmp_path):
    for name in presets.names():
        p = presets.get(name)
        assert p.runs
    bad = tmp_path / "bad.toml"
    bad.write_text('agents = ["cohac"]\n[detector]\nalpah = 0.1\n')
    with pytest.raises(ConfigError, match="alpah"):
        presets.get(str(bad))
    bad.write_text('agents = ["cohac"]\nepisodes = 3\n')
    with pytest.raises(ConfigError, match="episodes"):
        presets.get(str(bad))
    with pytest.raises(ConfigError, match="unknown preset"):
        presets.get("fig9_9")
    cfg = presets.get("quick").runs[0][1]
    assert presets.apply_overrides(cfg, ["detector.alpha=0.1"]).detector.alpha == 0.1
    for bad_override, match in (
        ("detector.alpah=1", "alpah"),
        ("detector.alpha=2", "alpha"),
        ("alpha=1", "SECTION.FIELD"),
        ("net.x=1", "section"),
    ):
        with pytest.raises(ConfigError, match=match):
            presets.apply_overrides(cfg, [bad_override])


def test_experiment_config_validation():
    with pytest.raises(ConfigError, match="agent"):
        tiny("sac")
    with pytest.raises(ConfigError, match="moduled_level"):
        tiny().replace(moduled_level=2)
    with pytest.raises(ConfigError, match="seeds"):
        tiny().replace(seeds=())
    np.testing.assert_array_equal(protocol.training_modes(tiny()).shape, (2, 10))


def _phase(cfg, parallel, episodes):
    agent = protocol.build_agent(cfg)
    # committed to the device as protocol.run's state is (an uncommitted one is another executable, compiled anew)
    state = protocol.shard(protocol.init_state(agent, cfg), None)
    modes = protocol.training_modes(cfg)
    # a training program an earlier test compiled: tiny("hac", chunk=2)'s (the kill test), tiny(chunk=5)'s
    # (the chunk-size test)
    state, _ = protocol.run_chunk(agent, cfg, state, protocol.Chunk("train", 0, episodes), modes)
    m = protocol.test_phase(agent, cfg.env.modes, 2, 5, parallel, state, protocol.test_keys(cfg, 0))
    return {k: np.asarray(v) for k, v in m.items()}


def test_parallel_test_episodes_equal_sequential_ones_without_a_detector():
    """A mode's test episodes are independent for a detector-free agent: side by side == one after another."""
    cfg = tiny("hac")
    par, seq = _phase(cfg, True, 2), _phase(cfg, False, 2)
    assert par["success"].shape == (2, 5, 2)
    np.testing.assert_array_equal(par["length"], seq["length"])
    np.testing.assert_array_equal(par["success"], seq["success"])


def test_parallel_test_episodes_equal_sequential_ones_with_a_detector():
    """With a detector, every episode after a mode's first starts from the detector state the first leaves, in
    both executions: side by side == one after another."""
    cfg = tiny("cohac")
    par, seq = _phase(cfg, True, 5), _phase(cfg, False, 5)
    assert par["usage"].shape == seq["usage"].shape == (2, 5, 2, 2)
    for k in ("length", "success", "usage"):
        np.testing.assert_array_equal(par[k], seq[k])
    np.testing.assert_array_equal(par["usage"].sum(-1), par["length"])  # every test step acted with a module


def test_envs_per_run_collects_episodes_side_by_side():
    """envs_per_run = 2: every episode gets its row, the pair shares a mode, the detector follows the first of
    each pair, the rings get both episodes and the updates double."""
    cfg = tiny("cohac", chunk=4, episodes=8).replace(env=EnvConfig(modes="torque_sign", max_actions=40, switch_every=4))
    cfg = cfg.replace(protocol=cfg.protocol.replace(envs_per_run=2, test_every=4))
    r = loop.run(cfg, progress=False)
    tr = r["train"]
    assert sorted(tr["episode"].unique()) == list(range(8)) and len(tr) == 8 * 2
    assert tr.groupby(["run", "true_mode"]).size().tolist() == [4, 4, 4, 4]
    # the pair's episodes differ (own keys), but share the per-run losses
    pair = tr[(tr["run"] == 0) & tr["episode"].isin([2, 3])]
    assert pair["critic_loss_0"].nunique() == 1
    # windows are logged only with the first episode of each pair
    assert set(r["windows"]["episode"] % 2) <= {0} and len(r["windows"])
    # the rings hold both episodes' transitions
    last = tr[tr["episode"] == 7].set_index("run")["buffer_0"]
    rows = tr.groupby("run")["length"].sum()  # level-0 rows = primitive actions
    assert (last <= rows * (1 + cfg.hac.her_goals)).all() and (last > 0).all()
    # after the first step the level-0 ring holds at least one transition per action of both episodes
    first = tr[tr["episode"] == 0].set_index("run")["buffer_0"]
    assert (first >= tr[tr["episode"] < 2].groupby("run")["length"].sum()).all()


def test_envs_per_run_must_divide_the_protocol():
    # chunks are whole steps of N episodes (host slicing only)
    p = ProtocolConfig(episodes=24, test_every=12, test_episodes_per_mode=1, chunk_episodes=5, envs_per_run=4)
    assert [c.n for c in protocol.plan(p) if c.kind == "train"] == [4, 4, 4, 4, 4, 4]
    with pytest.raises(ConfigError, match="envs_per_run"):
        ProtocolConfig(episodes=10, test_every=5, envs_per_run=2)
    with pytest.raises(ConfigError, match="switch_every"):
        tiny(episodes=8, chunk=4).replace(
            protocol=ProtocolConfig(episodes=8, test_every=4, chunk_episodes=4, envs_per_run=2)
        )
