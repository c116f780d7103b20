"""Hyper-parameter search: Optuna ask/tell over populations, failures, resuming after kill -9, workers."""

import importlib
import math
import os
import re
import signal
import subprocess
import sys
import time

import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

import cohac_jax
from cohac_jax import ConfigError
from cohac_jax.cli.main import app
from cohac_jax.experiment import loop

S = importlib.import_module("cohac_jax.tune.study")  # the module; cohac_jax.search is the function
W = importlib.import_module("cohac_jax.tune.workers")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRESET = cohac_jax.presets.get("quick-smoke")
BASE = PRESET.runs[0][1]  # cohac on the 2-mode pendulum, CPU-sized
HAC = PRESET.runs[1][1]
SPACE = {"detector.phi": (0.05, 0.5), "detector.alpha": (0.005, 0.1, "log")}
# every search here: 2 trials x 2 seeds per population, so all share one compiled program
KW = dict(objective="matched_accuracy", batch_size=2, seeds=(0, 1))


def _no_compile(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("loop.run was reached: the error came after compiling")

    monkeypatch.setattr(loop, "run", refuse)


@pytest.mark.parametrize(
    "base, space, kw, message",
    [
        (BASE, {"detector.phy": (0.1, 0.2)}, {}, "unknown field"),
        (BASE, {"detector.window": (10, 20)}, {}, "changes shapes"),
        (BASE, {"hac.hidden": (16, 32)}, {}, "changes shapes"),
        (BASE, {"detector.phi": (0.1, 2.0)}, {}, "bound 2.0"),
        (BASE, {"hac.gamma": (0.5, 1.5)}, {}, "gamma"),
        (BASE, {"detector.phi": (0.3, 0.1)}, {}, "lo < hi"),
        (BASE, {"detector.alpha": (0.0, 0.1, "log")}, {}, "lo > 0"),
        (BASE, {"detector.alpha": (0.01, 0.1, "ln")}, {}, "allowed (lo, hi)"),
        (BASE, {"detector.phi": "0.1:0.2"}, {}, "allowed (lo, hi)"),
        (BASE, {"detector.warmup_windows": (0.5, 3)}, {}, "int bounds"),
        (BASE, {"detector.warmup_windows": optuna.distributions.FloatDistribution(0, 3)}, {}, "int field"),
        (BASE, {}, {}, "non-empty"),
        (HAC, {"detector.phi": (0.1, 0.2)}, {}, "no detector"),
        (HAC, {"hac.noise": (0.1, 0.2)}, {"objective": "matched_accuracy"}, "needs a detector"),
        (BASE, SPACE, {"objective": "succes"}, "objective"),
        (BASE, SPACE, {"n_trials": 0}, "n_trials"),
        (BASE, SPACE, {"direction": "up"}, "direction"),
        (BASE, SPACE, {"storage": "sqlite:///x.db"}, "study_name"),
        (BASE, SPACE, {"seeds": (0, 0)}, "seeds"),
    ],
)
def test_bad_space_or_arguments_raise_config_error_before_compiling(monkeypatch, base, space, kw, message):
    _no_compile(monkeypatch)
    with pytest.raises(ConfigError, match=re.escape(message)):
        cohac_jax.search(base, space, **kw)


def test_search_runs_each_batch_as_one_population(monkeypatch):
    calls = []
    real = loop.run

    def spy(cfg, **kw):
        calls.append((len(cfg.population), kw.get("check_divergence")))
        return real(cfg, **kw)

    monkeypatch.setattr(loop, "run", spy)
    study = cohac_jax.search(BASE, SPACE, n_trials=4, sampler_seed=0, **KW)
    assert calls == [(2, False), (2, False)]  # 2 batches, each ONE run of a 2-setting population
    trials = study.get_trials()
    assert [t.number for t in trials] == [0, 1, 2, 3] and all(t.state == TrialState.COMPLETE for t in trials)
    params = {tuple(sorted(t.params.items())) for t in trials}
    assert len(params) == 4 and all(0.05 <= t.params["detector.phi"] <= 0.5 for t in trials)
    for t in trials:
        assert 0 <= t.value <= 1 and t.user_attrs["seeds"] == [0, 1]
        assert t.value == pytest.approx(sum(t.user_attrs["per_seed"]) / 2, abs=1e-4)
    assert trials[2].user_attrs["batch"] == [2, 3]
    # each value belongs to its own setting: training the second batch's population directly agrees
    again = cohac_jax.train(BASE.replace(seeds=(0, 1)), population=[dict(t.params) for t in trials[2:]])
    got = [s["detector_matched_accuracy"]["mean"] for s in again.summary["settings"]]
    assert got == pytest.approx([t.value for t in trials[2:]])


def test_a_diverged_setting_fails_its_trial_only(tmp_path, monkeypatch):
    # sigma = 1e-30 is a valid config, but sigma^2 underflows float32: the detector's lambda becomes NaN
    storage = f"sqlite:///{tmp_path}/nan.db"
    optuna.create_study(storage=storage, study_name="nan", direction="maximize")
    study = optuna.load_study(study_name="nan", storage=storage)
    study.enqueue_trial({"detector.sigma": 1e-30})
    study.enqueue_trial({"detector.sigma": 0.5})
    space = {"detector.sigma": (1e-30, 1.0, "log")}
    study = cohac_jax.search(BASE, space, n_trials=2, storage=storage, study_name="nan", **{**KW, "objective": "auc"})
    bad, good = study.get_trials()
    assert bad.state == TrialState.FAIL and "lam" in bad.user_attrs["fail_reason"]
    assert good.state == TrialState.COMPLETE and 0 <= good.value <= 1
    # a NaN objective fails its trial too (here the first setting's), the other one completes
    values = iter([math.nan, 0.5])
    study = cohac_jax.search(BASE, SPACE, n_trials=2, **{**KW, "objective": lambda r: next(values)})
    assert [t.state.name for t in study.trials] == ["FAIL", "COMPLETE"] and study.trials[1].value == 0.5

    # a batch that raises fails its trials; the search goes on to the next batch
    def boom(cfg, **kw):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(loop, "run", boom)
    study = cohac_jax.search(BASE, SPACE, n_trials=4, **KW)
    assert [t.state for t in study.trials] == [TrialState.FAIL] * 4
    assert "ZeroDivisionError: boom" in study.trials[0].user_attrs["fail_reason"]


WORKER = """
import sys, time
from cohac_jax import search
from cohac_jax.experiment import loop, presets
real = loop.run
calls = []
def run(cfg, **kw):  # the second batch hangs, so the kill lands while its trials are RUNNING
    calls.append(1)
    if len(calls) > 1:
        time.sleep(600)
    return real(cfg, **kw)
loop.run = run
base = presets.get("quick-smoke").runs[0][1]
search(base, {SPACE}, objective="matched_accuracy", n_trials=4, batch_size=2, storage=sys.argv[1], study_name="r")
"""


def test_kill_9_mid_batch_then_rerun_finishes_exactly_n_trials(tmp_path, monkeypatch):
    storage = f"sqlite:///{tmp_path}/resume.db"
    code = WORKER.replace("{SPACE}", repr(SPACE))
    p = subprocess.Popen([sys.executable, "-c", code, storage], cwd=ROOT)
    try:
        deadline = time.time() + 150
        while time.time() < deadline:
            try:
                states = [t.state for t in optuna.load_study(study_name="r", storage=storage).trials]
            except KeyError:  # the worker has not created the study yet
                states = []
            if states.count(TrialState.COMPLETE) == 2 and states.count(TrialState.RUNNING) == 2:
                break
            assert p.poll() is None, "the worker died by itself"
            time.sleep(0.5)
        else:
            pytest.fail(f"the worker never reached its second batch: {states}")
        before = {t.number: t.params for t in optuna.load_study(study_name="r", storage=storage).trials}
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    calls = []
    real = loop.run
    monkeypatch.setattr(loop, "run", lambda cfg, **kw: calls.append(1) or real(cfg, **kw))
    study = cohac_jax.search(BASE, SPACE, n_trials=4, storage=storage, study_name="r", **KW)
    trials = study.get_trials()
    # the killed trials were rerun as themselves (same numbers, same params), nothing was added or lost
    assert calls == [1] and [t.number for t in trials] == [0, 1, 2, 3]
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert {t.number: t.params for t in trials} == before
    assert [t.system_attrs.get("cohac:requeues") for t in trials] == [None, None, 1, 1]
    # the same command once more: the study is complete, nothing runs
    cohac_jax.search(BASE, SPACE, n_trials=4, storage=storage, study_name="r", **KW)
    assert calls == [1] and len(study.get_trials()) == 4


def test_stale_running_trials_go_back_to_the_queue(tmp_path):
    storage = f"sqlite:///{tmp_path}/stale.db"
    study = optuna.create_study(storage=storage, study_name="s")
    st = study._storage
    sleeper = subprocess.Popen(["sleep", "30"])
    dead = {"host": W._host_key(), "pid": sleeper.pid, "start": W._proc_start(sleeper.pid)[1]}
    sleeper.kill()
    sleeper.wait()
    now = time.time()
    cases = {  # worker, last heartbeat, earlier requeues -> state after requeue_stale
        "mine, beating": (W.this_worker(), now, 0, TrialState.RUNNING),
        "other host, beating": ({"host": "elsewhere", "pid": 1, "start": "1"}, now - 10, 0, TrialState.RUNNING),
        "other host, silent": ({"host": "elsewhere", "pid": 1, "start": "1"}, now - 1000, 0, TrialState.WAITING),
        "this host, process dead": (dead, now, 0, TrialState.WAITING),
        "interrupted too often": (dead, now, 2, TrialState.FAIL),
    }
    ids = {}
    for name, (worker, beat, requeues, _) in cases.items():
        t = study.ask()
        t.suggest_float("x", 0, 1)
        st.set_trial_system_attr(t._trial_id, W.WORKER, worker)
        st.set_trial_system_attr(t._trial_id, W.HEARTBEAT, beat)
        if requeues:
            st.set_trial_system_attr(t._trial_id, W._REQUEUES, requeues)
        ids[name] = t.number
    changed = W.requeue_stale(study, stale_after_s=300, max_requeues=2)
    assert sorted(changed) == sorted(ids[n] for n, c in cases.items() if c[3] != TrialState.RUNNING)
    by_number = {t.number: t for t in study.get_trials()}
    assert {n: by_number[ids[n]].state for n in cases} == {n: c[3] for n, c in cases.items()}
    # the next ask reruns a requeued trial as itself: same number, same x, and nobody's worker on it
    silent = by_number[ids["other host, silent"]]
    t = study.ask()
    assert t.number == silent.number and t.suggest_float("x", 0, 1) == silent.params["x"]
    assert study._storage.get_trial(t._trial_id).system_attrs[W.WORKER] is None


OPENER = """
import os, sys, time
from cohac_jax.tune.study import open_study
print("ready", flush=True)
while not os.path.exists(sys.argv[2]):  # all start at once: they race to create the tables
    time.sleep(0.0005)
open_study(sys.argv[1], "x", "maximize")
"""


def test_workers_opening_a_fresh_database_at_once_all_get_the_study(tmp_path):
    storage, go = f"sqlite:///{tmp_path}/fresh.db", tmp_path / "go"
    cmd = [sys.executable, "-c", OPENER, storage, str(go)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in "abc"]
    assert [p.stdout.readline() for p in procs] == ["ready\n"] * 3
    go.touch()
    errors = [p.communicate(timeout=60)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * 3, errors
    assert len(optuna.get_all_study_names(storage)) == 1


def test_two_cli_workers_share_one_study(tmp_path):
    storage = f"sqlite:///{tmp_path}/shared.db"
    out = tmp_path / "batches"
    cmd = [sys.executable, "-m", "cohac_jax.cli", "search", "--preset", "quick", "--smoke", "--no-progress"]
    cmd += ["--space", "detector.phi=0.05:0.5", "--space", "detector.alpha=0.005:0.1:log"]
    cmd += ["--objective", "matched_accuracy", "--trials", "8", "--batch-size", "2", "--seeds", "2"]
    # the same sampler seed on both: the workers must still not draw the same points
    cmd += ["--storage", storage, "--study-name", "shared", "--sampler-seed", "0", "--out", str(out)]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in "ab"]
    outputs = [p.communicate(timeout=240)[0] for p in procs]
    for p, text in zip(procs, outputs, strict=True):
        assert p.returncode == 0, text
        assert "best trial" in text and "complete" in text
    every = optuna.load_study(study_name="shared", storage=storage).get_trials()
    trials = [t for t in every if t.state.is_finished()]
    assert sorted(t.number for t in trials) == list(range(8))  # distinct numbers, exactly the asked size
    # a trial numbered past n_trials (both workers asked at the same moment) is put back, never run
    assert all(t.state == TrialState.WAITING and t.number >= 8 for t in every if not t.state.is_finished())
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 8
    pids = [t.system_attrs[W.WORKER]["pid"] for t in trials]
    assert set(pids) == {p.pid for p in procs}  # both workers ran trials
    # every trial ran exactly once: one batch folder holds it, and no batch was run a second time
    runs = sorted(n for d in os.listdir(out) if d.startswith("trials-") for n in map(int, d.split("-")[1:]))
    assert runs == list(range(8)) and not [d for d in os.listdir(out) if "attempt" in d]
    best = max((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: t.value)
    assert any(f"value {best.value:.4f}" in text for text in outputs)


def test_cli_search_errors_before_compiling(monkeypatch):
    _no_compile(monkeypatch)
    runner = CliRunner()
    res = runner.invoke(app, ["search", "--help"])
    assert res.exit_code == 0 and "--space" in res.output and "--storage" in res.output
    for args, message in [
        (["--space", "detector.window=10:20"], "changes shapes"),
        (["--space", "detector.phi=0.5"], "LO:HI"),
        (["--space", "detector.phi=0.1:0.5", "--agent", "hac"], "no detector"),
        (["--space", "detector.phi=0.1:0.5", "--set", "detector.phy=1"], "phy"),
        (["--space", "detector.phi=0.1:0.5", "--objective", "best"], "objective"),
    ]:
        res = runner.invoke(app, ["search", "--preset", "quick", "--smoke", *args])
        assert res.exit_code == 2 and message in res.output, res.output


def test_training_imports_no_optuna_and_search_loads_it_at_first_use():
    """`cohac_jax.search` is imported at its first use: a machine without Optuna (the GPU image) imports the package
    and its CLI, and only the search itself then needs Optuna."""
    code = (
        "import sys; sys.modules['optuna'] = None\n"  # as if Optuna were not installed
        "import cohac_jax, cohac_jax.cli.main, cohac_jax.grid.driver\n"
        "try:\n    cohac_jax.search\nexcept ImportError:\n    print('no optuna, no search')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("no optuna, no search")
    assert cohac_jax.search is S.search
    with pytest.raises(AttributeError, match="no attribute 'serach'"):
        cohac_jax.serach  # noqa: B018
