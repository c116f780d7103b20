"""`cohac grid`: jobs resolved once per distinct agent, trained side by side, tables per preset.

The end-to-end grid is tiny: fig5_3-smoke's hac and ddpg and fig5_5-smoke's hac (the same program as
fig5_3's: its detector section is unused), 2 seeds, 4 episodes of 40 actions, two worker processes. Its agents
have main-smoke's shapes (2 levels, H = 20, 16 units), so the runs this module trains in its own process reuse
test_agents' programs (the same worker: conftest.SHARED_WORKER).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tarfile

import pandas as pd
import pytest

from cohac_jax.config import ConfigError
from cohac_jax.experiment import agents, config, loop, presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.loop import RunDirError
from cohac_jax.grid import driver as grid
from cohac_jax.grid import plan, status
from cohac_jax.grid import worker as grid_worker

TINY = (
    "protocol.episodes=4",
    "protocol.test_every=2",
    "protocol.chunk_episodes=2",
    "protocol.test_episodes_per_mode=2",
    "env.max_actions=40",
    "env.switch_every=2",
    # main-smoke's agent (test_agents' hac and ddpg)
    "hac.levels=2",
    "hac.horizon=20",
    "hac.hidden=[16]",
    "hac.batch_size=16",
    "hac.updates_per_episode=2",
    "hac.buffer_episodes=4",
)
SPEC = plan.Spec(("fig5_3-smoke", "fig5_5-smoke"), 2, None, TINY, ("hac", "ddpg"))


def test_resolve_trains_a_shared_agent_once():
    jobs = plan.resolve(plan.Spec(("fig5_3-smoke", "fig5_5-smoke", "fig5_6-smoke", "fig5_11-smoke", "beyond-smoke")))
    uses = {j.name: sorted(f"{m.preset}/{m.label}" for m in j.members) for j in jobs}
    assert uses["fig5_3-smoke-cohac"] == ["beyond-smoke/cohac", "fig5_3-smoke/cohac", "fig5_6-smoke/cohac"]
    assert uses["fig5_3-smoke-hac"] == ["fig5_3-smoke/hac", "fig5_5-smoke/hac"]  # detector section ignored
    assert uses["fig5_6-smoke-oracle"] == ["fig5_11-smoke/oracle", "fig5_6-smoke/oracle"]
    # fig5_3 and fig5_6 share their cohac_action (the default detector), fig5_11's has 5 modules
    assert uses["fig5_3-smoke-cohac_action"] == ["fig5_3-smoke/cohac_action", "fig5_6-smoke/cohac_action"]
    assert len(jobs) == 10  # 5 + 1 + 3 + 3 + 3 = 15 preset agents, 5 of them repeats
    # each member keeps its preset's own config (fig5_5 has no detector section)
    hac = next(j for j in jobs if j.name == "fig5_3-smoke-hac")
    assert hac.members[0].config != hac.members[1].config


def test_an_agent_can_be_picked_in_one_preset_only():
    jobs = plan.resolve(plan.Spec(("fig5_3-smoke", "fig5_6-smoke"), agents=("fig5_6-smoke/cohac_action", "oracle")))
    uses = sorted(f"{m.preset}/{m.label}" for j in jobs for m in j.members)
    assert uses == ["fig5_6-smoke/cohac_action", "fig5_6-smoke/oracle"]
    with pytest.raises(ConfigError, match="fig5_3-smoke/oracle"):
        plan.resolve(plan.Spec(("fig5_3-smoke",), agents=("fig5_3-smoke/oracle",)))


def test_detector_free_agents_ignore_the_detector_section():
    """What `canonical` relies on: the built agent (the compiled programs' key, with everything a run's state
    is made from) does not depend on the detector section for agents without a detector. That the tables are
    identical is checked end to end below (fig5_5's hac alone vs the grid's job, fig5_3's config)."""
    base = config.ExperimentConfig(agent="hac")
    for agent in agents.DETECTORLESS:
        a = base.replace(agent=agent)
        b = a.replace(detector=a.detector.replace(max_modules=5, window=77, hidden=(9,), phi=0.9))
        assert protocol.build_agent(a) == protocol.build_agent(b), agent
        assert agents.canonical(a) == agents.canonical(b)
    a = base.replace(agent="cohac")
    assert agents.canonical(a) == a


@pytest.mark.parametrize(
    "spec, where",
    [
        (plan.Spec(()), "at least one preset"),
        (plan.Spec(("fig5_3-smoke", "fig5_3-smoke")), "twice"),
        (plan.Spec(("nope",)), "unknown preset"),
        (plan.Spec(("fig5_3-smoke",), agents=("zzz",)), "--agent"),
        (plan.Spec(("fig5_3-smoke",), seeds=0), "--seeds"),
        (plan.Spec(("fig5_3-smoke",), overrides=("hac.hidden=-1",)), "fig5_3-smoke"),
    ],
)
def test_bad_grid_input_fails_before_anything_runs(spec, where):
    with pytest.raises(ConfigError, match=where):
        plan.resolve(spec)


def test_costs_and_projection():
    recs = [
        {"kind": "train", "n": 2, "dur": 30.0},  # the first pays the compile
        {"kind": "train", "n": 2, "dur": 2.0},
        {"kind": "test", "n": 0, "dur": 9.0},
        {"kind": "train", "n": 2, "dur": 4.0},
    ]
    costs = status.chunk_costs(recs)
    assert costs == {"train": 1.5, "test": 9.0}
    chunks = protocol.plan(config.ProtocolConfig(episodes=8, test_every=4, chunk_episodes=2))
    assert [c.kind for c in chunks] == ["train", "train", "test", "train", "train", "test"]
    assert status.remaining_s(chunks, 3, costs) == (1.5 * 4 + 9.0, True)
    assert status.remaining_s(chunks, 3, {"train": 1.0, "test": None}) == (4.0, False)


def test_progress_line_and_bar_tell_the_same_facts(tmp_path):
    """Both views are built from one `_facts`: done / slowest / projection / failed / cut agree (the bar once
    lacked the jobs cut at the budget)."""
    jobs = plan.resolve(SPEC)
    states = [status.JobState(j, str(tmp_path)) for j in jobs]
    for i, s in enumerate(states):
        os.makedirs(s.dir, exist_ok=True)
        recs = [{"event": "start", "t": 100.0}]
        recs += [
            {"event": "chunk", "k": k, "kind": c.kind, "n": c.n, "start": c.start, "t": 101.0 + k, "dur": 1.0}
            for k, c in enumerate(s.chunks[: 1 + i])
        ]
        recs += [{"event": "done", "t": 110.0}] if i else []
        with open(s.log, "w") as f:
            f.write("".join(json.dumps(r) + "\n" for r in recs))
        s.poll()
    states[0].status = "cut"  # as run_grid marks a job it terminated at the budget
    line = status.progress_line(states, 100.0, 500.0)
    done, parts, finish_t = status.progress_bar(states, 500.0)
    cut = f"cut at the budget: {[states[0].job.name]}"
    assert cut in line and cut in parts
    assert "jobs done 1/2" in line and "jobs done 1/2" in parts
    slowest = f"slowest {states[0].job.name} {states[0].episodes_done}/4"
    assert slowest in line and slowest in parts
    assert "budget 500 s" in line and "budget 500 s" in parts
    assert done == sum(s.episodes_done for s in states)
    assert finish_t is not None and f"projected finish {finish_t - 100.0:.0f} s" in line.replace(">= ", "")


def test_grid_dir_refuses_another_grid(tmp_path):
    jobs = plan.resolve(SPEC)
    grid._prepare(SPEC, jobs, str(tmp_path), resume=False)
    with pytest.raises(RunDirError, match="--resume"):
        grid._prepare(SPEC, jobs, str(tmp_path), resume=False)
    other = plan.Spec(SPEC.presets, 3, None, SPEC.overrides, SPEC.agents)
    with pytest.raises(RunDirError, match="different grid"):
        grid._prepare(other, plan.resolve(other), str(tmp_path), resume=True)
    grid._prepare(SPEC, jobs, str(tmp_path), resume=True)


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid") / "g"
    archive = str(out) + ".tar.gz"
    lines: list[str] = []
    cache = str(out) + "-jit-cache"  # a fresh disk cache: what the precompile wrote is all that is in it
    saved = {k: os.environ.get(k) for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    os.environ.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    try:
        rec = grid.run_grid(
            SPEC, str(out), checkpoint=False, archive=archive, echo=lines.append, poll_s=0.2, precompile=True
        )
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return str(out), archive, rec, lines, cache


def test_grid_end_to_end(tiny_grid):
    out, archive, rec, lines, _ = tiny_grid
    assert rec["finished"] and not rec["failed"] and rec["device"] == ["cpu"]
    assert rec["presets"] == ["fig5_3-smoke", "fig5_5-smoke"]
    assert rec["seeds"] == {"fig5_3-smoke": [0, 1], "fig5_5-smoke": [0, 1]}
    assert rec["episodes"] == {"fig5_3-smoke": 4, "fig5_5-smoke": 4}
    assert rec["wall_s"] > 0 and rec["compile_s"] > 0 and rec["procs"] == 1  # both programs in one process
    assert json.load(open(os.path.join(out, "grid.json")))["finished"]
    assert any("projected finish" in ln for ln in lines)
    for preset, label in (("fig5_3-smoke", "hac"), ("fig5_3-smoke", "ddpg"), ("fig5_5-smoke", "hac")):
        d = os.path.join(out, preset, label)
        tests = pd.read_csv(os.path.join(d, "tests.csv"))
        assert sorted(tests["after_episodes"].unique()) == [2, 4] and len(tests) == 2 * 2 * 2
        assert pd.read_csv(os.path.join(d, "train.csv"))["episode"].max() == 3
        assert json.load(open(os.path.join(d, "summary.json")))["final_success"]["per_seed"]
    # one program served both presets; each folder keeps its own preset's config
    a, b = (open(os.path.join(out, p, "hac", "train.csv")).read() for p in ("fig5_3-smoke", "fig5_5-smoke"))
    assert a == b
    cfg3 = json.load(open(os.path.join(out, "fig5_3-smoke", "hac", "config.json")))
    cfg5 = json.load(open(os.path.join(out, "fig5_5-smoke", "hac", "config.json")))
    assert cfg3["detector"]["known_modes"] == 2 and cfg5["detector"]["known_modes"] != 2
    claims = open(os.path.join(out, "claims.md")).read()
    assert "fig5_5-smoke/hac" in claims and "fig5_3-smoke/ddpg" in claims
    assert os.listdir(os.path.join(out, "figures", "fig5_3-smoke"))
    with tarfile.open(archive) as tar:
        names = tar.getnames()
    assert "g/fig5_5-smoke/hac/tests.csv" in names and "g/grid.json" in names
    assert not any("checkpoints" in n for n in names)


def test_precompiled_programs_are_the_ones_the_workers_run(tiny_grid):
    """`--precompile` compiled each job's training chunk and test phase in a process of its own; the workers then
    found them in the disk cache: had a worker's program differed (another cache key), it would have written
    a second entry of that program."""
    out, _, rec, lines, cache = tiny_grid
    pre = rec["precompile"]
    assert pre["wall_s"] > 0 and any("precompiled in" in ln for ln in lines)
    assert sorted(pre["jobs"]) == ["fig5_3-smoke-ddpg", "fig5_3-smoke-hac"]
    for r in pre["jobs"].values():
        assert sorted(r["programs"]) == ["init", "test", "train_2"]
    entries = os.listdir(cache)
    for prog in ("jit_train_chunk", "jit_test_phase"):
        assert len([e for e in entries if e.startswith(prog + "-")]) == 2, (prog, entries)  # one per job


def test_grid_tables_equal_a_preset_trained_alone(tiny_grid, tmp_path):
    """The grid changes only where and when a program runs: fig5_5's hac trained by itself writes the same."""
    out = tiny_grid[0]
    cfg = next(m.config for j in plan.resolve(SPEC) for m in j.members if m.preset == "fig5_5-smoke")
    loop.run(cfg, out=str(tmp_path / "alone"), progress=False, checkpoint=False)
    for name in status.TABLE_FILES:
        assert open(tmp_path / "alone" / name).read() == open(os.path.join(out, "fig5_5-smoke", "hac", name)).read()


def test_deadline_stops_cleanly_and_resume_finishes(tiny_grid, tmp_path):
    """A job past its deadline stops after a whole chunk (tables = that prefix); --resume then finishes it with
    the tables of an uninterrupted run."""
    import time

    out = str(tmp_path / "g")
    job = next(j for j in plan.resolve(SPEC) if j.config.agent == "hac")
    grid._prepare(SPEC, plan.resolve(SPEC), out, resume=False)
    assert grid_worker.run_job(job, out, time.time(), resume=False, checkpoint=True) == "stopped"
    d = os.path.join(out, "_jobs", job.name)
    train = pd.read_csv(os.path.join(d, "train.csv"))
    assert train["episode"].max() == 1  # the first chunk only
    events = [json.loads(ln)["event"] for ln in open(os.path.join(d, "progress.jsonl"))]
    assert events == ["start", "chunk", "stopped"]
    assert grid_worker.run_job(job, out, None, resume=True, checkpoint=True) == "done"
    full = os.path.join(tiny_grid[0], "_jobs", job.name)
    for name in ("tests.csv", "train.csv"):  # hac has no windows
        # the same float32 values; the resumed file prints them as float64 (rows reloaded from the CSV are
        # float64, so pandas upcasts the new ones), hence a comparison in float32
        a, b = (pd.read_csv(os.path.join(x, name)) for x in (d, full))
        f = a.select_dtypes("float").columns
        pd.testing.assert_frame_equal(a.astype(dict.fromkeys(f, "float32")), b.astype(dict.fromkeys(f, "float32")))


def test_a_packed_grid_gives_each_variant_the_tables_it_gives_alone(tmp_path):
    """`--pack`: fig5_3-smoke's cohac (the thesis's window test) and cohac_action (the action test) differ only in
    what a population carries per run, so they train as one program of 4 runs; each variant's folder gets its own
    tables and summary, equal to the variant trained alone, but the windows' reported loss (both tests run at every
    window step, and XLA may fuse that mean differently: 1 ulp seen)."""
    import numpy as np

    spec = plan.Spec(("fig5_3-smoke",), 2, None, TINY, ("cohac", "cohac_action"), pack=True)
    jobs = plan.resolve(spec)
    assert [j.name for j in jobs] == ["fig5_3-smoke-cohac+fig5_3-smoke-cohac_action"]
    assert [(m.label, m.setting) for m in jobs[0].members] == [("cohac", 0), ("cohac_action", 1)]
    assert jobs[0].config.runs == 4 and jobs[0].config.mixed_test
    out = str(tmp_path / "g")
    rec = grid.run_grid(spec, out, checkpoint=False, figures=False, echo=lambda *_: None, poll_s=0.2, progress=False)
    assert rec["finished"] and not rec["failed"]
    for m in jobs[0].members:
        d = os.path.join(out, "fig5_3-smoke", m.label)
        alone = loop.run(m.config, out=str(tmp_path / m.label), progress=False, checkpoint=False)
        for name in ("train", "tests"):
            assert open(os.path.join(d, f"{name}.csv")).read() == open(tmp_path / m.label / f"{name}.csv").read()
        a, p = alone["windows"], pd.read_csv(os.path.join(d, "windows.csv"))
        cols = [c for c in a.columns if c != "loss"]
        assert len(a) and list(p.columns) == list(a.columns) and (p[cols].to_numpy() == a[cols].to_numpy()).all()
        np.testing.assert_allclose(p["loss"], a["loss"], rtol=1e-6)
        summary = json.load(open(os.path.join(d, "summary.json")))
        assert summary["setting"] == m.setting and summary["agent"] == "cohac"
        assert summary["final_success"] == alone["summary"]["final_success"]
        assert config.ExperimentConfig.from_dict(json.load(open(os.path.join(d, "config.json")))) == m.config
    claims = open(os.path.join(out, "claims.md")).read()
    assert "fig5_3-smoke/cohac " in claims and "fig5_3-smoke/cohac_action" in claims


def test_packing_groups_the_pendulum_grid_and_refuses_other_shapes():
    """At 5 seeds the pendulum grid's 15 programs pack into 12: each preset's cohac beside its cohac_action."""
    from cohac_jax.experiment import packing

    spec = plan.Spec(plan.PENDULUM_GRID, 5)
    assert len(plan.resolve(spec)) == 15
    packed = plan.resolve(dataclasses.replace(spec, pack=True))
    assert len(packed) == 12
    pairs = [j.name for j in packed if "+" in j.name]
    assert pairs == [
        "fig5_3-cohac+fig5_3-cohac_action",
        "fig5_9-cohac+fig5_9-cohac_action",
        "fig5_11-cohac_5modules+fig5_11-cohac_action",
    ]
    runs = dict(presets.get("fig5_3").runs)
    with pytest.raises(ConfigError, match=r"config 1 differs .*'agent'"):
        packing.pack([runs["cohac"], runs["hac"]])
    with pytest.raises(ConfigError, match="differs"):
        packing.pack([runs["cohac"], runs["cohac"].replace(seeds=(0, 1))])
