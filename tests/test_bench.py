"""The benchmark functions measure what they name (numbers come from real timed runs, not from constants)."""

from __future__ import annotations

import pytest

from cohac_jax.bench import training as bench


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


def test_hlo_op_counts_finds_loop_bodies_trip_counts_and_nested_ops():
    import jax
    import jax.numpy as jnp

    def f(x):
        def inner(c):  # data-dependent: no known trip count
            return c[0] * 1.5 + jnp.sin(c[0]), c[1] + 1

        def outer(i, x):
            x = jnp.tanh(x @ x.T) @ x
            return jax.lax.while_loop(lambda c: jnp.sum(c[0]) < 1e3 + i, inner, (x, 0))[0]

        return jax.lax.fori_loop(0, 7, outer, x)

    text = jax.jit(f).lower(jnp.ones((4, 4))).compile().as_text()
    r = bench.hlo_op_counts(text)
    by_trip = {lp["trip_count"]: lp for lp in r["loops"]}
    assert 7 in by_trip and None in by_trip, r["loops"]
    outer, inner = by_trip[7], by_trip[None]
    assert inner["body_ops"] > 0 and outer["nested_whiles"] == 1
    # one iteration of the fixed loop runs its own ops plus the nested while's (body and condition, counted once)
    assert outer["body_ops_inclusive"] > outer["body_ops"] + inner["body_ops"] - 1
    assert r["summary"]["max_body_ops"] == max(lp["body_ops"] for lp in r["loops"])


def test_cli_hlo_stats_prints_the_step_loop(tmp_path):
    import json

    from typer.testing import CliRunner

    from cohac_jax.cli.main import app

    out = tmp_path / "hlo.json"
    args = ["bench", "--workload", "reference-pendulum", "--runs", "1", "--episodes", "1", "--hlo-stats"]
    res = CliRunner().invoke(app, [*args, "--json", str(out)])
    assert res.exit_code == 0, res.output
    (rec,) = json.loads(out.read_text())
    steps = [lp for lp in rec["loops"] if lp["trip_count"] is None]
    # the episode's while loop (one primitive step) and the update scan (100 updates per episode) are both there
    assert len(steps) == 1 and rec["summary"]["step_body_ops"] == steps[0]["body_ops_inclusive"] > 10
    assert any(lp["trip_count"] == 100 for lp in rec["loops"])
    assert "one primitive step runs" in res.output and "steps/s" not in res.output


def test_cli_bench_writes_records_with_the_documented_keys(tmp_path):
    """After the test above: the same workload at 1 run and 1 episode is the chunk it compiled, so the timed
    chunk loads it from the disk cache."""
    import json

    from typer.testing import CliRunner

    from cohac_jax.cli.main import app

    runner = CliRunner()
    out = tmp_path / "bench.json"
    res = runner.invoke(
        app, ["bench", "--workload", "reference-pendulum", "--runs", "1", "--episodes", "1", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    records = json.loads(out.read_text())
    assert [r["runs"] for r in records] == [1]
    for r in records:
        assert {
            "runs",
            "steps_per_s_per_run",
            "steps_per_s_total",
            "episodes_per_s",
            "compile_s",
            "update_share",
            "device",
        } <= set(r)
        assert r["steps_per_s_total"] > 0 and 0 <= r["update_share"] <= 1
    bad = runner.invoke(app, ["bench", "--workload", "cartpole"])
    assert bad.exit_code == 2 and "allowed" in bad.output


@pytest.mark.parametrize("workload", [w for w in bench.WORKLOADS if w != "reference-pendulum"])
def test_cli_bench_runs_every_workload_at_a_tiny_size(tmp_path, workload):
    """Every workload through `cohac bench` as a user runs it, cut short (the reference workload runs above),
    the update-free twin included: the thesis workload's twin once failed in the shape probe of a moduled level
    with no updates to index."""
    import json

    from typer.testing import CliRunner

    from cohac_jax.cli.main import app

    out = tmp_path / "bench.json"
    args = ["bench", "--workload", workload, "--runs", "1", "--episodes", "1", "--max-actions", "5", "--no-progress"]
    # the ant at its fast physics: the thesis model's compile and steps cost minutes of CPU
    physics = "fast" if workload == "ant" else "thesis"
    res = CliRunner().invoke(app, [*args, "--physics", physics, "--json", str(out)])
    assert res.exit_code == 0, res.output
    (r, *extra) = json.loads(out.read_text())
    assert r["workload"] == workload and r["max_actions"] == 5 and r["steps_per_s_total"] > 0
    assert 0 <= r["update_share"] <= 1
    assert (r["physics"], r["envs_per_run"], r["runs"]) == (physics, 1, 1) and "device" in r
    # one stream: the per-stream and all-streams figures agree
    assert 0 < r["ms_per_action"] == pytest.approx(r["ms_per_action_all_streams"])
    assert r["ms_per_action_training"] > 0
    assert [x["workload"] for x in extra] == (["ant-step"] if workload == "ant" else [])
    assert all(x["physics"] == physics and x["ours_ms_per_action"] > 0 for x in extra)


@pytest.mark.parametrize(
    "options, named",
    [
        (["--workload", "ant", "--physics", "quick"], "--physics"),
        (["--workload", "thesis-pendulum", "--physics", "fast"], "--physics"),
        (["--workload", "ant", "--episodes", "3", "--envs-per-run", "2"], "--envs-per-run"),
        (["--workload", "ant", "--envs-per-run", "0"], "--envs-per-run"),
    ],
)
def test_cli_bench_rejects_bad_physics_and_envs_per_run_before_compiling(options, named):
    from typer.testing import CliRunner

    from cohac_jax.cli.main import app

    res = CliRunner().invoke(app, ["bench", *options, "--no-progress"])
    assert res.exit_code == 2 and named in res.output
