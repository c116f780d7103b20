"""SPEC section 2's pendulum physics note, checked with the hand-made controller of
`cohac_jax.bench.pendulum_physics`: within 1000 actions the 0.1 kg and 1 kg pendulums reach HAC's end-goal
region [|theta| <= 0.16581, |thdot| <= 0.6] from every start, the 50 kg one (torque 2 N m against a
gravity torque of up to 245 N m) only from starts within about 1.03 rad of upright (about 10% of
U[pi/4, 7pi/4]). docs/results/pendulum_physics_check.json has the 200-start numbers."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from cohac_jax.bench import pendulum_physics
from cohac_jax.envs.base import mode_params
from cohac_jax.envs.pendulum import Pendulum, wrap_angle

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "pendulum_physics_check.py"


@pytest.fixture(scope="module")
def pc():
    return pendulum_physics


@pytest.fixture(scope="module")
def results(pc):
    # 32 sampled starts (seed 0) + a 128-angle grid, one compiled batch per mass
    return pc.check(Pendulum(), n_starts=32, seed=0, n_grid=128)


def test_light_masses_always_reach_the_goal(results):
    for mass in ("1", "0.1"):
        assert results[mass]["rate"] >= 0.95, (mass, results[mass])
        assert results[mass]["grid_rate"] >= 0.95, (mass, results[mass])


def test_heavy_mass_is_capped(results):
    heavy = results["50"]
    # measured: 3/32 sampled starts, 14/128 grid starts (the 1000-grid rate is 10.2%)
    assert heavy["rate"] <= 0.30, heavy
    assert 1 <= heavy["successes"], heavy  # reachable at all: the cap is physics, not a broken env
    assert 0.05 <= heavy["grid_rate"] <= 0.16, heavy


def test_heavy_mass_success_region(pc, results):
    """Successes are exactly the starts near the top: every start within 0.95 rad of upright (the controller
    pumps enough energy in time), none beyond 1.1 rad (maximum-power pumping cannot reach the -3.36 J the
    goal region needs: the energy check of the script puts that edge near 1.06 rad)."""
    theta = np.abs(np.asarray(wrap_angle(pc.grid_starts(128).theta)))
    ok = results["50"]["grid_ok"]
    assert ok[theta <= 0.95].all()
    assert not ok[theta >= 1.1].any()


def test_max_power_pumping_energy_bound(pc):
    env = Pendulum()
    params = mode_params(env.mode_table("mass"), 2)
    e_max = np.asarray(pc.pumped_energy(env, params, pc.grid_starts(128)))
    need = float(params.mass * params.gravity * params.length) * (np.cos(env.end_goal_thresholds[0]) - 1.0)
    theta = np.abs(np.asarray(wrap_angle(pc.grid_starts(128).theta)))
    assert (e_max[theta >= 1.1] < need - 1.0).all()
    assert (e_max[theta <= 1.0] >= need).all()


def test_script_writes_json(tmp_path):
    out = tmp_path / "r.json"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(SCRIPT.parents[1] / "src"), os.environ.get("PYTHONPATH")])),
    }
    cmd = [sys.executable, str(SCRIPT), "--n-starts", "4", "--n-grid", "8", "--out", str(out)]
    subprocess.run(cmd, check=True, env=env, capture_output=True)
    data = json.loads(out.read_text())
    for key in ("n_starts", "max_actions", "success", "mean_steps_to_success", "command", "device"):
        assert key in data
    assert set(data["success"]) == {"1", "0.1", "50"}
    assert data["n_starts"] == 4 and data["max_actions"] == 1000
