"""`cohac bench` (timed compiled training chunks) and `cohac detector-bench` (the context detector alone on
cached transition streams).

Apart from the other commands: they measure the library (speed, the detector) rather than run the protocol.
"""

from __future__ import annotations

from typing import Annotated

import typer

from cohac_jax.cli.app import Progress, fail


def bench(
    workload: Annotated[str, typer.Option(help="thesis-pendulum | reference-pendulum | ant")] = "thesis-pendulum",
    runs: Annotated[str, typer.Option(help="run counts, comma-separated (e.g. 1,8,64,256)")] = "1,8",
    episodes: Annotated[
        int, typer.Option(min=1, help="training episodes per run per timed chunk (a multiple of --envs-per-run)")
    ] = 3,
    envs_per_run: Annotated[
        int, typer.Option(min=1, max=4096, help="episodes each run collects side by side (protocol.envs_per_run)")
    ] = 1,
    physics: Annotated[
        str, typer.Option(help="how the env is simulated: thesis | fast (the ant only; the pendulum: thesis)")
    ] = "thesis",
    max_actions: Annotated[
        int | None, typer.Option(min=1, help="cut episodes to this many agent actions (a quick check)")
    ] = None,
    json_out: Annotated[str | None, typer.Option("--json", help="write one record per run count here")] = None,
    hlo_stats: Annotated[
        bool, typer.Option("--hlo-stats", help="print op counts per while-loop body of the compiled chunk; no timing")
    ] = False,
    progress: Progress = True,
) -> None:
    """Time compiled training chunks (steady state; compile apart) and print steps/s per run and summed, and
    milliseconds per agent action: the update-free chunk's wall time (env plus the agent acting) per primitive
    action of one env stream (the runs x envs_per_run streams step in lockstep; `bench.training`)."""
    from cohac_jax.bench import training as B
    from cohac_jax.envs import PHYSICS
    from cohac_jax.progress import Progress as Bar

    if workload not in B.WORKLOADS:
        fail(f"--workload {workload!r}: allowed {list(B.WORKLOADS)}")
    try:
        counts = [int(x) for x in runs.split(",") if x.strip()]
        assert counts and all(c > 0 for c in counts)
    except (ValueError, AssertionError):
        fail(f"--runs {runs!r}: expected positive ints separated by commas, e.g. 1,8,64")
    allowed = PHYSICS[B.WORKLOAD_ENV[workload]]
    if physics not in allowed:
        fail(f"--physics {physics!r}: allowed {list(allowed)} for workload '{workload}'")
    if episodes % envs_per_run:
        fail(f"--episodes {episodes}: must be a multiple of --envs-per-run {envs_per_run}")
    records = []
    # stages done of total: per run count, the timed chunk and its update-free twin (and the ant's env step)
    per_count = 1 if hlo_stats else 2 + (workload == "ant")
    bar = Bar(len(counts) * per_count, f"bench {workload}", unit="stage", enabled=progress)
    stages = [0]

    def stage(what: str) -> None:
        bar.update(stages[0], [what])
        stages[0] += 1

    try:
        size = dict(episodes=episodes, envs_per_run=envs_per_run, physics=physics)
        _bench(B, workload, counts, size, max_actions, json_out, hlo_stats, records, stage, bar.echo)
        bar.update(stages[0])
    finally:
        bar.close()


def _bench(B, workload: str, counts: list[int], size: dict, max_actions, json_out, hlo_stats, records, stage, echo):
    from cohac_jax.results import atomic_write_json

    if hlo_stats:
        # per-step op counts of the optimized HLO, on any backend (on a GPU each op is at least one kernel launch)
        for n in counts:
            stage(f"runs {n}: compile and count ops")
            records.append(B.hlo_stats(B.workload_config(workload, n, **size)))
            echo(B.format_hlo_stats(records[-1]))
            if json_out:
                atomic_write_json(json_out, records)
        return
    echo(
        f"{'runs':>5} {'envs/run':>8} {'steps/s/run':>12} {'steps/s total':>14} {'episodes/s':>11} "
        f"{'ms/action':>10} {'compile s':>10} {'update share':>13} {'load':>5}  device"
    )
    for n in counts:
        r = B.bench_training(workload, n, max_actions=max_actions, stage=stage, **size)
        records.append(r)
        echo(
            f"{n:>5} {r['envs_per_run']:>8} {r['steps_per_s_per_run']:>12.0f} {r['steps_per_s_total']:>14.0f} "
            f"{r['episodes_per_s']:>11.2f} {r['ms_per_action']:>10.2f} {r['compile_s']:>10.1f} "
            f"{r['update_share']:>13.2f} {r['load_avg_1min'][1]:>5.1f}  {r['device']} ({r['physics']} physics)"
        )
        if workload == "ant":
            envs = n * size["envs_per_run"]
            stage(f"runs {n}: the env step alone ({envs} envs)")
            s = B.bench_ant_step(envs, physics=size["physics"])
            records.append(s)
            echo(
                f"      env step alone ({envs} envs, a jitted call per action): {s['ours_ms_per_action']:.2f} "
                f"ms/action, {s['ours_physics_steps_per_s_total']:.0f} physics steps/s, raw mjx "
                f"{s['raw_mjx_physics_steps_per_s_total']:.0f} (ratio {s['ours_vs_raw']:.2f})"
            )
        if json_out:
            atomic_write_json(json_out, records)


def detector_bench(
    streams: Annotated[
        list[str] | None,
        typer.Option(
            help="ENV/MODES:POLICY, repeatable (policies: random, scripted, trained); MODES a named set or a mode "
            "table, PARAM=V1,V2[;PARAM=...] (one value per mode), e.g. pendulum/length=0.5,1.0:scripted"
        ),
    ] = None,
    setting: Annotated[
        list[str] | None,
        typer.Option(help="LABEL:FIELD=VALUE[,...] over the defaults, or 'defaults' / 'thesis' (repeatable)"),
    ] = None,
    seeds: Annotated[
        str, typer.Option(help="stream seeds, A-B or a list (report on 100-119, tune on others)")
    ] = "100-119",
    policy: Annotated[str | None, typer.Option(help="results directory of a trained agent (policy 'trained')")] = None,
    switch_every: Annotated[int | None, typer.Option(help="episodes per mode block (default per policy)")] = None,
    blocks: Annotated[int, typer.Option(help="mode blocks per stream")] = 6,
    switch_steps: Annotated[
        int | None,
        typer.Option(
            help="switch the mode inside episodes, after this many primitive steps on average (the pendulum's "
            "random and scripted streams; delays then also in steps)"
        ),
    ] = None,
    drift: Annotated[
        str | None,
        typer.Option(
            help="drift the physics through the table's modes instead: linear or random_walk (the pendulum's "
            "random and scripted streams; with --drift-steps)"
        ),
    ] = None,
    drift_steps: Annotated[
        int | None, typer.Option(help="a drift's steps from the first mode to the last (linear), or its spread")
    ] = None,
    physics: Annotated[
        str, typer.Option(help="how the streams' env is simulated: thesis, or fast (the ant's fast model)")
    ] = "thesis",
    arms: Annotated[
        str, typer.Option(help="known (modes known), open (max 5 modules, unknown), one (a single module)")
    ] = "known,open",
    cache: Annotated[str, typer.Option(help="stream cache directory")] = "runs/detector_bench",
    json_out: Annotated[str | None, typer.Option("--json", help="write the records (a JSON list) here")] = None,
) -> None:
    """The context detector alone on cached streams of primitive transitions: accuracy, delays, spawns."""
    from cohac_jax.bench import detector as B
    from cohac_jax.bench import streams as bench_streams
    from cohac_jax.config import ConfigError
    from cohac_jax.results import atomic_write_json

    try:
        specs = [
            bench_streams.StreamSpec.parse(
                s,
                policy,
                switch_every=switch_every,
                blocks=blocks,
                physics=physics,
                switch_steps=switch_steps,
                drift=drift,
                drift_steps=drift_steps,
            )
            for s in (streams or list(B.DEFAULT_STREAMS))
        ]
        settings = dict(B.parse_setting(t) for t in (setting or ["defaults", "thesis"]))
        records = B.run(specs, settings, B.parse_seeds(seeds), tuple(arms.split(",")), cache, typer.echo)
    except ConfigError as e:
        fail(str(e))
    if json_out:  # first: the records are kept whatever the table does
        atomic_write_json(json_out, records)
    typer.echo(B.table(records))
