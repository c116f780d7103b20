"""The main job (`cohac run`, `make run`) at smoke size: its verdict, its three figures, and checkpoints that
load back into agents which reproduce the run's last test phase."""

import dataclasses
import os
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

import cohac_jax
from cohac_jax.cli.main import app
from cohac_jax.cli.train import RUN_DEFAULT
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import presets


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("main") / "run")
    res = CliRunner().invoke(app, ["run", "--smoke", "--out", out])
    assert res.exit_code == 0, res.output
    return out, res.output


def test_default_is_cohac_hac_oracle_on_the_two_mode_pendulum():
    p = presets.get(RUN_DEFAULT)
    assert [lbl for lbl, _ in p.runs] == ["cohac", "hac", "oracle"]
    cfg = p.runs[0][1]
    assert (cfg.env.name, cfg.env.modes, cfg.hac.levels, cfg.hac.horizon) == ("pendulum", "torque_sign", 2, 20)
    assert len(cfg.seeds) >= 3 and cfg.protocol.episodes > 2 * cfg.env.switch_every  # every mode comes back


def test_detector_settings_are_written_out():
    """A change of DetectorConfig's defaults must not change the main job silently."""
    d = tomllib.loads((presets.preset_dir() / f"{RUN_DEFAULT}.toml").read_text())["detector"]
    fields = {f.name for f in dataclasses.fields(DetectorConfig)} - {"buffer_size"}  # the variant's ring only
    assert fields <= set(d), sorted(fields - set(d))


def test_verdict_figures_and_checkpoints(smoke_run):
    out, text = smoke_run
    verdict = text[text.index("Verdict") :]
    for agent in ("cohac", "hac", "oracle"):
        assert f"  {agent} " in verdict
    assert verdict.count("mode 0: ") == 3 and verdict.count("mode 1: ") == 3
    assert "matched accuracy" in verdict and "switch delay" in verdict and "CoHAC >= 0.8" in verdict
    for name in ("main_success", "main_length", "main_mode_trace"):
        path = os.path.join(out, "figures", f"{name}.png")
        assert os.path.getsize(path) > 10_000, path
    # every agent's final state loads back and replays the last test phase exactly
    for agent in ("cohac", "oracle"):
        r = cohac_jax.load_trained(os.path.join(out, agent))
        last = r.tests[r.tests["phase"] == r.tests["phase"].max()]
        again = cohac_jax.evaluate(
            r, episodes_per_mode=r.config.protocol.test_episodes_per_mode, phase=int(last["phase"].iloc[0])
        )
        key = ["run", "mode"]
        a, b = last.sort_values(key), again.sort_values(key)
        assert np.array_equal(a["success"].to_numpy(), b["success"].to_numpy())
        assert np.allclose(a["mean_length"].to_numpy(), b["mean_length"].to_numpy())


def test_load_trained_without_checkpoint_is_a_clear_error(smoke_run, tmp_path):
    import shutil

    from cohac_jax.checkpoint import CheckpointError

    d = str(tmp_path / "hac")
    shutil.copytree(os.path.join(smoke_run[0], "hac"), d, ignore=shutil.ignore_patterns("checkpoints"))
    with pytest.raises(CheckpointError, match="no checkpoint"):
        cohac_jax.load_trained(d)


def test_the_effect_is_judged_per_seed_by_most_seeds():
    """One weak seed of three does not flip the verdict (a mean over 3 seeds would); two do."""
    import pandas as pd

    from cohac_jax.experiment.main_job import effect_line

    def table(per_seed):  # run -> (mode 0, mode 1) success in the last phase; an earlier phase to be ignored
        rows = [dict(run=r, mode=m, phase=1, success=s) for r, ss in enumerate(per_seed) for m, s in enumerate(ss)]
        rows += [dict(run=r, mode=m, phase=0, success=0.0) for r in range(len(per_seed)) for m in range(2)]
        return pd.DataFrame(rows)

    hac = table([(0.0, 0.9), (0.0, 0.0), (1.0, 0.4)])
    one_weak = effect_line(table([(1.0, 0.95), (0.0, 1.0), (0.85, 0.8)]), hac)
    assert one_weak == "  CoHAC >= 0.8 in every mode: yes (2 of 3 seeds); HAC <= 0.5 in some mode: yes (3 of 3 seeds)"
    two_weak = effect_line(table([(1.0, 0.95), (0.0, 1.0), (0.85, 0.75)]), table([(1.0, 0.9), (0.6, 0.7), (1, 0)]))
    assert two_weak == "  CoHAC >= 0.8 in every mode: no (1 of 3 seeds); HAC <= 0.5 in some mode: no (1 of 3 seeds)"
