"""The `cohac` command line as a user runs it: one smoke preset end to end, figures included."""

import json
import os

import pandas as pd
import pytest
from typer.testing import CliRunner

from cohac_jax.cli.main import app

runner = CliRunner()


@pytest.mark.parametrize("cmd", [[], ["train"], ["sweep"], ["plot"], ["presets"], ["run"]])
def test_help(cmd):
    res = runner.invoke(app, [*cmd, "--help"])
    assert res.exit_code == 0 and "Usage" in res.output


def test_presets_lists_every_figure():
    res = runner.invoke(app, ["presets"])
    assert res.exit_code == 0
    for name in ("fig5_3", "fig5_3-smoke", "fig5_4", "fig5_9", "fig5_14", "quick"):
        assert name in res.output


def test_smoke_preset_end_to_end_with_figures(tmp_path):
    out = str(tmp_path / "quick")
    res = runner.invoke(
        app, ["train", "--preset", "quick-smoke", "--out", out, "--no-progress", "--set", "detector.alpha=0.05"]
    )
    assert res.exit_code == 0, res.output
    assert "test success over training" in res.output
    for agent in ("cohac", "hac"):
        d = os.path.join(out, agent)
        cfg = json.load(open(os.path.join(d, "config.json")))
        assert cfg["detector"]["alpha"] == 0.05
        tests = pd.read_csv(os.path.join(d, "tests.csv"))
        assert sorted(tests["mode"].unique()) == [0, 1] and len(tests) == 2 * 2 * 2  # phases x modes x seeds
        assert os.path.exists(os.path.join(d, "summary.json"))
    # every table reads as a table, the windows of hac (no detector) too: its header and no rows
    csvs = [os.path.join(r, f) for r, _, fs in os.walk(out) for f in fs if f.endswith(".csv")]
    assert len(csvs) >= 6, csvs
    for f in csvs:
        assert len(pd.read_csv(f).columns) > 0, f
    hac_windows = pd.read_csv(os.path.join(out, "hac", "windows.csv"))
    assert len(hac_windows) == 0 and {"seed", "run", "episode", "true_mode"} <= set(hac_windows.columns)
    assert len(pd.read_csv(os.path.join(out, "cohac", "windows.csv"))) > 0
    res = runner.invoke(app, ["plot", out])
    assert res.exit_code == 0, res.output
    pngs = os.listdir(os.path.join(out, "figures"))
    assert pngs and all(os.path.getsize(os.path.join(out, "figures", p)) > 5000 for p in pngs)
    # the same directory again without --resume is refused; nothing is overwritten
    before = open(os.path.join(out, "hac", "train.csv")).read()
    res = runner.invoke(app, ["train", "--preset", "quick-smoke", "--out", out, "--no-progress", "--agent", "hac"])
    assert res.exit_code == 2 and "already holds results" in res.output
    assert open(os.path.join(out, "hac", "train.csv")).read() == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--preset", "fig9_9"], "unknown preset"),
        (["train", "--preset", "quick-smoke", "--set", "detector.alpah=0.1"], "alpah"),
        (["train", "--preset", "quick-smoke", "--set", "hac.gamma=3"], "gamma"),
        (["train", "--preset", "quick-smoke", "--set", "gamma"], "SECTION.FIELD"),
        (["train", "--preset", "quick-smoke", "--agent", "sac"], "not in preset"),
        (["train", "--preset", "quick-smoke", "--seeds", "0"], "seeds"),
        (["plot", "/nonexistent/dir"], "not a directory"),
    ],
)
def test_bad_input_is_a_clear_error_before_any_compile(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and message in res.output, res.output


def test_sweep_runs_presets_in_parallel_processes_and_draws_one_report(tmp_path):
    out = tmp_path / "sweep"
    res = runner.invoke(app, ["sweep", "--smoke", "--only", "quick", "--jobs", "2", "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert (out / "quick-smoke" / "hac" / "tests.csv").exists()
    assert list((out / "figures" / "quick-smoke").glob("*.png"))
    res = runner.invoke(app, ["sweep", "--smoke", "--only", "fig9_9", "--out", str(out)])
    assert res.exit_code == 2 and "unknown presets" in res.output


def test_train_first_seed_and_no_checkpoint(tmp_path):
    """--first-seed shifts the seeds (disjoint shares of runs per host); --no-checkpoint writes tables only."""
    out = str(tmp_path / "q")
    args = ["train", "--preset", "quick-smoke", "--agent", "hac", "--seeds", "2", "--first-seed", "5"]
    res = runner.invoke(app, [*args, "--no-checkpoint", "--no-progress", "--out", out])
    assert res.exit_code == 0, res.output
    assert sorted(pd.read_csv(os.path.join(out, "hac", "tests.csv"))["seed"].unique()) == [5, 6]
    assert not os.path.exists(os.path.join(out, "hac", "checkpoints"))
    # a run without checkpoints cannot be resumed, and says so
    res = runner.invoke(app, [*args, "--no-checkpoint", "--resume", "--no-progress", "--out", out])
    assert res.exit_code != 0 and "checkpoints" in res.output
