"""The built wheel is the whole package: installed into an empty folder and run from outside the checkout, it
imports from there, lists the presets and trains one (the presets and the pendulum model are package data;
nothing reads the repository)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> str:
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, f"{cmd}: {p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return p.stdout


@pytest.mark.slow
def test_the_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    dist, site, work = tmp_path / "dist", tmp_path / "site", tmp_path / "work"
    work.mkdir()
    # the venv's setuptools when it has one (offline); else pip builds in an isolated env from its indexes
    isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", *isolation, "-w", str(dist), str(ROOT)], work)
    (wheel,) = dist.glob("cohac_jax-*.whl")
    _run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)], work)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "COHAC_PRESETS")}
    env["PYTHONPATH"] = str(site)
    where = _run([sys.executable, "-c", "import cohac_jax; print(cohac_jax.__file__)"], work, env).strip()
    assert Path(where).is_relative_to(site), where
    listed = _run([sys.executable, "-m", "cohac_jax.cli", "presets"], work, env)
    assert "quick-smoke" in listed and "fig5_3" in listed
    out = tmp_path / "run"
    train = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", "quick-smoke", "--agent", "hac"]
    _run([*train, "--seeds", "1", "--episodes", "3", "--no-checkpoint", "--no-progress", "--out", str(out)], work, env)
    assert (out / "hac" / "tests.csv").is_file() and (out / "hac" / "summary.json").is_file()
