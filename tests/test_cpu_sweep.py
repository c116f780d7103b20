"""The CPU-size grid: the -cpu presets, shared agents trained once, a resumable sweep that collects
tables and figures."""

import dataclasses
import json
import os
import shutil
import tomllib

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from cohac_jax.cli.main import app
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import loop, presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.grid import claims, cpu_sweep

CPU = [f"{n}-cpu" for n in ("fig5_3", "fig5_5", "fig5_6", "fig5_9", "fig5_11", "fig5_12", "fig5_13", "fig5_14")]


def test_cpu_presets_run_the_thesis_protocol_with_the_detector_spelled_out():
    assert cpu_sweep.cpu_presets() == [*CPU, "beyond-cpu"]
    assert set(cpu_sweep.cpu_presets()) <= set(presets.names())
    # every detector field but the per-figure module counts is written in the preset, so new library defaults
    # (or a new field) cannot change a resumed grid without an explicit edit here
    explicit = {f.name for f in dataclasses.fields(DetectorConfig)} - {"max_modules", "known_modes"}
    for name in cpu_sweep.cpu_presets():
        raw = tomllib.loads((presets.preset_dir() / f"{name.removesuffix('-cpu')}.toml").read_text())
        assert set(raw["cpu"]["detector"]) == explicit, name
        for label, cfg in presets.get(name).runs:
            h, p = cfg.hac, cfg.protocol
            assert (cfg.env.name, cfg.env.switch_every, cfg.seeds) == ("pendulum", 200, (0, 1, 2, 3, 4)), label
            assert (p.episodes, p.test_every, p.test_episodes_per_mode) == (3000, 200, 200), label
            assert (h.levels, h.horizon, h.hidden, h.batch_size, h.updates_per_episode, h.gamma) == (
                2,
                20,
                (64, 64),
                100,
                100,
                0.95,
            ), label
    jobs = cpu_sweep.make_jobs()
    assert len(jobs) == 16  # 13 of the thesis's detector, 3 of the default detector (cohac_action)
    assert [j.uses_detector for j in jobs] == sorted(j.uses_detector for j in jobs)  # detector-free first
    uses = {j.uses[0]: set(j.uses) for j in jobs}
    assert uses[("fig5_3-cpu", "cohac")] == {
        ("fig5_3-cpu", "cohac"),
        ("fig5_6-cpu", "cohac"),
        ("fig5_12-cpu", "cohac_linear"),
        ("fig5_13-cpu", "cohac"),
        ("beyond-cpu", "cohac"),
    }
    # the default detector's run: one job for the figures that share fig5_3-cpu's cohac, one each for 3 and 5 modules
    action = {("fig5_3-cpu", "cohac_action"), ("fig5_6-cpu", "cohac_action"), ("fig5_13-cpu", "cohac_action")}
    assert uses[("fig5_3-cpu", "cohac_action")] == action
    assert uses[("fig5_9-cpu", "cohac_action")] == {("fig5_9-cpu", "cohac_action")}
    assert uses[("fig5_11-cpu", "cohac_action")] == {("fig5_11-cpu", "cohac_action")}
    assert uses[("fig5_3-cpu", "hac")] == {("fig5_3-cpu", "hac"), ("fig5_5-cpu", "hac")}
    oracle = {("fig5_6-cpu", "oracle"), ("fig5_11-cpu", "oracle"), ("fig5_14-cpu", "oracle")}
    assert uses[("fig5_6-cpu", "oracle")] == oracle


def test_a_detector_free_run_does_not_read_the_detector_section():
    # quick-smoke's hac as the preset has it (2 seeds): test_api's programs, compiled on this worker before
    # (conftest.SHARED_WORKER), so the two runs below compile nothing
    cfg = presets.get("quick-smoke").runs[1][1]  # hac
    assert cfg.agent == "hac" and len(cfg.seeds) == 2
    other = cfg.replace(detector=cfg.detector.replace(max_modules=3, window=60, lr=0.1))
    assert cpu_sweep.job_key(cfg) == cpu_sweep.job_key(other)
    a, b = loop.run(cfg, progress=False), loop.run(other, progress=False)
    for t in ("train", "tests"):
        pd.testing.assert_frame_equal(a[t], b[t])
    cohac = cfg.replace(agent="cohac")  # a detector agent's key does see its detector
    assert cpu_sweep.job_key(cohac) != cpu_sweep.job_key(cohac.replace(detector=other.detector))


TINY = """
figure = "{figure}"
agents = ["hac"]
[env]
modes = "torque_sign"
[detector]
max_modules = {modules}
[cpu]
seeds = [0, 1]
protocol = {{ episodes = 4, test_every = 2, test_episodes_per_mode = 1, chunk_episodes = 2 }}
env = {{ max_actions = 40, switch_every = 2 }}
hac = {{ levels = 2, horizon = 5, hidden = [16], batch_size = 16, updates_per_episode = 2, buffer_episodes = 4 }}
"""


def test_sweep_trains_a_shared_agent_once_collects_and_resumes(tmp_path, monkeypatch):
    pdir = tmp_path / "presets"
    pdir.mkdir()
    (pdir / "fig5_5.toml").write_text(TINY.format(figure="5.5", modules=2))
    (pdir / "other.toml").write_text(TINY.format(figure="", modules=3))  # hac: the detector section is irrelevant
    monkeypatch.setenv("COHAC_PRESETS", str(pdir))  # read by the job processes too
    out, res_dir, fig_dir = tmp_path / "grid", tmp_path / "results", tmp_path / "figures"
    args = ["sweep", "--cpu", "--out", str(out), "--collect", str(res_dir), "--figures", str(fig_dir)]
    runner = CliRunner()
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    (job,) = cpu_sweep.make_jobs()
    run_dir = out / "agents" / job.dirname
    assert os.path.realpath(out / "fig5_5-cpu" / "hac") == os.path.realpath(out / "other-cpu" / "hac") == str(run_dir)
    for f in ("tests.csv", "train.csv", "windows.csv", "summary.json"):  # copied once, linked from the other use
        assert (res_dir / "fig5_5" / "hac" / f).read_bytes() == (run_dir / f).read_bytes()
        assert not (res_dir / "fig5_5" / "hac" / f).is_symlink()
        assert os.readlink(res_dir / "other" / "hac" / f) == os.path.join("..", "..", "fig5_5", "hac", f)
    assert len(pd.read_csv(res_dir / "fig5_5" / "hac" / "train.csv")) == 4 * 2  # episodes x seeds
    assert (fig_dir / "fig5_5" / "fig_5_5.png").exists() and list((fig_dir / "other").glob("*.png"))
    (row,) = json.loads((out / "grid.json").read_text())["jobs"]
    assert row["state"] == "done" and row["episodes"] == 4 and row["test_phases"] == 2 and row["wall_s"] > 0
    assert len(cpu_sweep.chunk_walls(str(run_dir))) == len(protocol.plan(job.cfg.protocol))
    # the same command again: nothing left to train, tables untouched
    before = (run_dir / "train.csv").read_bytes()
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "0 to train" in res.output
    assert (run_dir / "train.csv").read_bytes() == before
    # a new machine: runs/ is gone, the collected (committed) tables are not; the job counts as done from them
    shutil.rmtree(out)
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "adopted 1 jobs" in res.output and "0 to train" in res.output, res.output
    assert (run_dir / "train.csv").read_bytes() == before == (res_dir / "fig5_5" / "hac" / "train.csv").read_bytes()
    (row,) = json.loads((out / "grid.json").read_text())["jobs"]
    assert row["state"] == "done" and row["wall_s"] > 0  # its timing came back with the tables
    per_preset = cpu_sweep.preset_table([row]).splitlines()
    cells = [[c.strip() for c in r.strip("|").split("|")] for r in per_preset[2:]]
    assert [c[0] for c in cells] == ["fig5_5-cpu", "other-cpu"]  # the shared job counts in both presets
    assert all(c[1:3] == ["1", "1"] and c[3] != "-" and c[5] == "0" for c in cells)
    # a preset whose config changed since its tables were collected is not adopted: it trains again
    (pdir / "fig5_5.toml").write_text(TINY.format(figure="5.5", modules=2).replace("seeds = [0, 1]", "seeds = [0]"))
    (pdir / "other.toml").unlink()
    assert cpu_sweep.adopt_collected(cpu_sweep.make_jobs(), str(tmp_path / "new"), str(res_dir)) == []
    (pdir / "other.toml").write_text(TINY.format(figure="", modules=3))
    (pdir / "fig5_5.toml").write_text(TINY.format(figure="5.5", modules=2))
    # a second sweep of the same directory is refused while one runs
    lock = loop._lock(str(out))
    res = runner.invoke(app, args)
    lock.close()
    assert res.exit_code == 2 and "locked" in res.output
    res = runner.invoke(app, ["sweep", "--cpu", "--only", "fig9_9", "--out", str(out)])
    assert res.exit_code == 2 and "unknown presets" in res.output


def test_the_forgetting_measure_sees_a_jump_at_the_mode_changes_and_none_without():
    episodes, runs, every = 400, 3, 100
    ep = np.tile(np.arange(episodes), runs)
    flat = pd.DataFrame({"run": np.repeat(np.arange(runs), episodes), "episode": ep, "length": 50.0 + 0 * ep})
    forgets = flat.assign(length=np.where(ep % every < 10, 300.0, 50.0))  # longer right after each change
    np.testing.assert_allclose(claims.switch_jumps(flat, every), 0.0)
    np.testing.assert_allclose(claims.switch_jumps(forgets, every), (10 * 300 + 10 * 50) / 20 - 50)


def test_large_collected_tables_are_gzipped_and_adopted_from_there(tmp_path, monkeypatch):
    pdir = tmp_path / "presets"
    pdir.mkdir()
    (pdir / "fig5_5.toml").write_text(TINY.format(figure="5.5", modules=2))
    monkeypatch.setenv("COHAC_PRESETS", str(pdir))
    monkeypatch.setattr(cpu_sweep, "GZIP_ABOVE", 0)  # every table counts as large
    out, res_dir = tmp_path / "grid", tmp_path / "results"
    args = ["sweep", "--cpu", "--out", str(out), "--collect", str(res_dir)]
    runner = CliRunner()
    assert runner.invoke(app, args).exit_code == 0
    (job,) = cpu_sweep.make_jobs()
    got = res_dir / "fig5_5" / "hac"
    for t in ("tests", "train"):
        assert (got / f"{t}.csv.gz").exists() and not (got / f"{t}.csv").exists()
        pd.testing.assert_frame_equal(
            pd.read_csv(got / f"{t}.csv.gz"), pd.read_csv(out / "agents" / job.dirname / f"{t}.csv")
        )
    first = (got / "train.csv.gz").read_bytes()
    # a new machine adopts the job from the gzipped tables; collecting again keeps one form, the same bytes
    shutil.rmtree(out)
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "adopted 1 jobs" in res.output, res.output
    assert (got / "train.csv.gz").read_bytes() == first and not (got / "train.csv").exists()
