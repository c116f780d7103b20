"""The benchmark functions measure what they name (numbers come from real timed runs, not from constants)."""

from __future__ import annotations

import pytest

from cohac_jax import bench


def test_update_roofline_counts_flops_and_times_both_sides():
    r = bench.bench_update_roofline("reference-pendulum", n=5)
    # one update of the reference workload: XLA's count sits near the hand count (about 8.9 MFLOP) and both
    # sides ran at a positive, finite rate
    assert 5e6 < r["update_flops"] < 2e7
    assert r["update_us"] > 0 and r["matmul_gflops_per_s"] > 0
    assert r["update_vs_matmul"] == pytest.approx(r["update_gflops_per_s"] / r["matmul_gflops_per_s"])


def test_training_bench_at_envs_per_run_counts_every_episode():
    r = bench.bench_training("reference-pendulum", 1, 2, envs_per_run=2, max_actions=40, update_share=False)
    assert r["envs_per_run"] == 2 and r["max_actions"] == 40 and r["update_share"] is None
    # 2 episodes of at most 40 primitive steps each, side by side
    assert r["episodes_per_s"] * r["wall_s"] == pytest.approx(2)
    assert 0 < r["steps_per_s_total"] * r["wall_s"] <= 80 + 1e-6


def test_mujoco_c_reference_steps_the_ant_model():
    r = bench.bench_mujoco_c(seconds=0.2)
    assert r["physics_steps_per_s"] > 100


@pytest.mark.parametrize("name", bench.WORKLOADS)
@pytest.mark.parametrize("n", [1, 16, 64])
def test_every_workload_builds_at_the_plans_envs_per_run(name, n):
    # the bench plan's ant items run N = 16 and 64, which do not divide the thesis's switch interval of 200:
    # it is rounded up to a multiple of N, so a GPU call does not fail at a config check
    cfg = bench.workload_config(name, 1, n, n)
    assert cfg.env.switch_every % n == 0 and 200 <= cfg.env.switch_every < 200 + n
