"""The `cohac` command line: train, sweep, search, plot, presets, and `run` (the main job's default)."""

from __future__ import annotations

import json
import os
import sys
from typing import Annotated

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="CoHAC and its baselines in JAX: hierarchical RL for environments with hidden modes.",
)

RUN_DEFAULT = "main"  # experiments/presets/main.toml

# every long command's quiet flag, one name everywhere: on a terminal a bar, elsewhere (a log) plain lines now and then
Progress = Annotated[
    bool,
    typer.Option(
        "--progress/--no-progress",
        " /--quiet",
        help="show progress: a bar on a terminal, plain lines in a log (--quiet / --no-progress: none)",
    ),
]


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _resolve(
    preset: str, seeds: int | None, episodes: int | None, overrides: list[str], only: list[str], first_seed: int = 0
):
    """Preset + command-line changes -> validated (label, config) pairs, before anything compiles."""
    from cohac_jax import presets
    from cohac_jax.config import ConfigError

    try:
        p = presets.get(preset)
        runs = []
        for label, cfg in p.runs:
            if only and label not in only:
                continue
            if seeds is not None:
                if seeds < 1:
                    raise ConfigError(f"--seeds = {seeds} is invalid: allowed a positive int")
                cfg = cfg.replace(seeds=tuple(range(first_seed, first_seed + seeds)))
            elif first_seed:
                cfg = cfg.replace(seeds=tuple(first_seed + s for s in cfg.seeds))
            if episodes is not None:
                cfg = cfg.replace(protocol=cfg.protocol.replace(episodes=episodes))
            runs.append((label, presets.apply_overrides(cfg, overrides)))
        if only and not runs:
            raise ConfigError(f"--agent {only}: not in preset '{preset}' (has {[lbl for lbl, _ in p.runs]})")
    except (ConfigError, FileNotFoundError) as e:
        _fail(str(e))
    return p, runs


def _print_table(label: str, result: dict) -> None:
    from cohac_jax.results import success_curve

    tests = result["tests"]
    typer.echo(f"\n{label}: test success over training (mean over seeds, 95% t-interval)")
    if not len(tests):
        typer.echo("  (no test phase)")
        return
    curve = success_curve(tests)
    per_mode = tests.groupby(["after_episodes", "mode"])["success"].mean().unstack("mode")
    head = "  episodes  success     ci95   " + " ".join(f"mode{int(m)}" for m in per_mode.columns)
    typer.echo(head)
    for (_, row), (_, pm) in zip(curve.iterrows(), per_mode.iterrows(), strict=True):
        ci = "" if row["ci"] != row["ci"] else f"+-{row['ci']:.3f}"
        modes = " ".join(f"{v:5.2f}" for v in pm.to_numpy())
        typer.echo(f"  {int(row['after_episodes']):>8}  {row['mean']:7.3f} {ci:>8}   {modes}")
    s = result["summary"]
    if "detector_matched_accuracy" in s:
        typer.echo(
            f"  detector matched accuracy {s['detector_matched_accuracy']['mean']:.3f}, "
            f"modules used {s.get('modules_used')}"
        )


def _train_preset(
    p, runs, out: str, resume: bool, progress: bool, checkpoint_every: int, checkpoint: bool = True, devices=None
) -> dict:
    from cohac_jax import protocol
    from cohac_jax.checkpoint import CheckpointError
    from cohac_jax.config import ConfigError
    from cohac_jax.results import atomic_write_json

    os.makedirs(out, exist_ok=True)
    atomic_write_json(
        os.path.join(out, "preset.json"),
        {"name": p.name, "figure": p.figure, "title": p.title, "labels": [lbl for lbl, _ in runs]},
    )
    results = {}
    for label, cfg in runs:
        # brax_sac / brax_ppo run Brax's own training loops (brax_baselines); every other agent, the protocol's
        run_fn = protocol.run if isinstance(cfg, protocol.ExperimentConfig) else _brax_run()
        try:
            results[label] = run_fn(
                cfg,
                out=os.path.join(out, label),
                resume=resume,
                progress=progress,
                checkpoint_every=checkpoint_every,
                checkpoint=checkpoint,
                devices=devices,
            )
        except (protocol.RunDirError, CheckpointError, ConfigError) as e:
            _fail(str(e))
        _print_table(label, results[label])
    return results


def _brax_run():
    from cohac_jax import brax_baselines

    return brax_baselines.run


@app.command()
def train(
    preset: Annotated[str, typer.Option("--preset", "-p", help="preset name (see `cohac presets`) or a .toml file")],
    seeds: Annotated[int | None, typer.Option(help="number of seeds (0..N-1), batched in one program")] = None,
    first_seed: Annotated[
        int, typer.Option(min=0, help="shift the seeds to start here (disjoint shares of runs per host)")
    ] = 0,
    episodes: Annotated[int | None, typer.Option(help="training episodes (overrides the preset)")] = None,
    out: Annotated[str | None, typer.Option(help="results directory (default runs/<preset>)")] = None,
    resume: Annotated[bool, typer.Option(help="continue from the newest valid checkpoint in --out")] = False,
    set_: Annotated[list[str] | None, typer.Option("--set", help="override SECTION.FIELD=VALUE (repeatable)")] = None,
    agent: Annotated[list[str] | None, typer.Option(help="only these agents/variants of the preset")] = None,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="checkpoint every N chunks")] = 1,
    checkpoint: Annotated[bool, typer.Option(help="write checkpoints (--no-checkpoint: tables only)")] = True,
    devices: Annotated[int | None, typer.Option(help="local devices to shard the runs over (default all)")] = None,
    progress: Progress = True,
) -> None:
    """Train every agent of a preset; results, checkpoints and a summary go to --out/<agent>/."""
    p, runs = _resolve(preset, seeds, episodes, set_ or [], agent or [], first_seed)
    _train_preset(p, runs, out or os.path.join("runs", p.name), resume, progress, checkpoint_every, checkpoint, devices)


@app.command()
def sweep(
    smoke: Annotated[bool, typer.Option(help="the CPU-sized smoke variants instead of the full presets")] = False,
    out: Annotated[str, typer.Option(help="report folder")] = "runs/sweep",
    only: Annotated[list[str] | None, typer.Option(help="only these presets (default: all)")] = None,
    seeds: Annotated[int | None, typer.Option(help="seeds per preset (default: the preset's)")] = None,
    resume: Annotated[bool, typer.Option(help="continue interrupted runs")] = False,
    progress: Progress = True,
    jobs: Annotated[int, typer.Option(min=1, help="presets trained at once, each in its own process")] = 1,
    cpu: Annotated[
        bool, typer.Option(help="the CPU-size grid (-cpu presets, shared agents trained once; always resumes)")
    ] = False,
    collect: Annotated[str | None, typer.Option(help="--cpu: copy finished tables to DIR/<preset>/<agent>/")] = None,
    figures: Annotated[str | None, typer.Option(help="--cpu: draw finished presets' figures into DIR")] = None,
) -> None:
    """Run every preset (full size: GPU expected; --smoke: CPU in minutes), then draw every figure."""
    from cohac_jax import presets

    if cpu:
        _sweep_cpu(out, only or [], jobs, collect, figures, progress)
        return
    names = [n for n in presets.names() if n.endswith("-smoke") == smoke and not n.endswith("-cpu")]
    if only:
        wanted = {o if not smoke or o.endswith("-smoke") else o + "-smoke" for o in only}
        unknown = wanted - set(names)
        if unknown:
            _fail(f"--only {sorted(unknown)}: unknown presets; available: {names}")
        names = [n for n in names if n in wanted]
    for name in names:  # validate every preset before anything runs
        _resolve(name, seeds, None, [], [])
    if jobs == 1:
        for i, name in enumerate(names):
            p, runs = _resolve(name, seeds, None, [], [])
            if progress:  # presets done of total; each agent's own bar follows
                typer.echo(f"sweep: preset {i + 1}/{len(names)} {name} ({i} done)", err=True)
            _train_preset(p, runs, os.path.join(out, name), resume, progress, 1)
    else:
        _sweep_parallel(names, out, seeds, resume, jobs, progress)
    plot(out)


def _sweep_cpu(
    out: str, only: list[str], jobs: int, collect: str | None, figures: str | None, progress: bool = True
) -> None:
    """The -cpu grid (`cpu_sweep.sweep`): jobs in order, `jobs` at a time, each resuming its directory."""
    from cohac_jax import cpu_sweep
    from cohac_jax.config import ConfigError
    from cohac_jax.protocol import RunDirError

    names = cpu_sweep.cpu_presets()
    wanted = [o if o.endswith(cpu_sweep.SUFFIX) else o + cpu_sweep.SUFFIX for o in only]
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        _fail(f"--only {unknown}: unknown presets; available: {names}")
    try:
        failed = cpu_sweep.sweep(out, jobs, collect, figures, wanted or None, progress=progress)
    except (ConfigError, RunDirError) as e:
        _fail(str(e))
    if failed:
        _fail(f"jobs failed: {failed} (their output is above; finished jobs are intact; rerun to resume)")


def _sweep_parallel(
    names: list[str], out: str, seeds: int | None, resume: bool, jobs: int, progress: bool = True
) -> None:
    """Train presets in `jobs` separate processes (XLA compiles mostly on one core: a sweep of small
    presets is compile-bound, so processes side by side use the other cores), each logging to <out>/<preset>.log;
    progress: one row per running preset (its current agent's episodes) and a line per preset done."""
    import subprocess
    import time

    from cohac_jax.progress import STATUS_FILE, Board

    board = Board(progress)
    os.makedirs(out, exist_ok=True)
    pending, running, failed, done = list(names), [], [], 0
    try:
        while pending or running:
            while pending and len(running) < jobs:
                name = pending.pop(0)
                cmd = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", name]
                cmd += ["--out", os.path.join(out, name), *([] if progress else ["--no-progress"])]
                cmd += ["--seeds", str(seeds)] if seeds is not None else []
                cmd += ["--resume"] if resume else []
                log = open(os.path.join(out, f"{name}.log"), "w")
                running.append((name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log))
                board.watch(name, os.path.join(out, name, "*", STATUS_FILE))
            for item in list(running):
                name, proc, log = item
                if proc.poll() is not None:
                    running.remove(item)
                    log.close()
                    board.done(name)
                    done += 1
                    ok = proc.returncode == 0
                    board.echo(f"sweep: {name} {'done' if ok else 'FAILED'} ({done}/{len(names)} presets finished)")
                    if not ok:
                        failed.append(name)
            board.refresh()
            if running:
                time.sleep(0.5)
    finally:
        board.close()
    if failed:
        _fail(f"presets failed: {failed} (see their logs {out}/<preset>.log; finished presets are intact)")


@app.command("grid")
def grid_cmd(
    preset: Annotated[list[str], typer.Option("--preset", "-p", help="a preset to train (repeatable)")],
    out: Annotated[str, typer.Option(help="results folder: one folder per preset, figures, claims.md, grid.json")],
    seeds: Annotated[int | None, typer.Option(help="seeds per agent (0..N-1; default each preset's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="training episodes (overrides the presets)")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override SECTION.FIELD=VALUE for every agent")
    ] = None,
    agent: Annotated[list[str] | None, typer.Option(help="only these agents/variants of the presets")] = None,
    smoke: Annotated[bool, typer.Option(help="each preset's CPU-sized -smoke variant")] = False,
    procs: Annotated[int | None, typer.Option(min=1, help="worker processes (default 1: a thread per program)")] = None,
    budget_s: Annotated[
        float | None, typer.Option(help="wall-time budget of the whole job: stop cleanly before")
    ] = None,
    reserve_s: Annotated[float, typer.Option(help="seconds of the budget kept for figures and archive")] = 30.0,
    resume: Annotated[bool, typer.Option(help="continue an interrupted grid in --out from its checkpoints")] = False,
    checkpoint: Annotated[bool, typer.Option(help="write checkpoints (--no-checkpoint: tables only)")] = True,
    archive: Annotated[str | None, typer.Option(help="also write a .tar.gz of the tables and figures here")] = None,
    figures: Annotated[bool, typer.Option(help="draw the figures at the end")] = True,
    precompile: Annotated[
        bool, typer.Option(help="first compile every program in processes side by side, into JAX's disk cache")
    ] = False,
    progress: Progress = True,
) -> None:
    """Train every agent of every named preset at the same time on one device (one thread per program); an
    agent several presets share trains once. Tables are written after every chunk."""
    from cohac_jax import grid
    from cohac_jax.checkpoint import CheckpointError
    from cohac_jax.config import ConfigError
    from cohac_jax.protocol import RunDirError

    names = tuple(p + "-smoke" if smoke and not p.endswith(("-smoke", ".toml")) else p for p in preset)
    spec = grid.Spec(names, seeds, episodes, tuple(set_ or ()), tuple(agent or ()))
    try:
        grid.resolve(spec)  # every error before a process starts
        rec = grid.run_grid(
            spec,
            out,
            procs,
            budget_s,
            reserve_s,
            resume,
            checkpoint,
            archive,
            figures=figures,
            precompile=precompile,
            progress=progress,
        )
    except (ConfigError, RunDirError, CheckpointError, FileNotFoundError) as e:
        _fail(str(e))
    typer.echo(
        f"grid {'finished' if rec['finished'] else 'NOT finished'} in {rec['wall_s']} s (compile {rec['compile_s']} s)"
        f"; projected {rec['projected_wall_s']} s; {os.path.join(out, 'grid.json')}"
    )
    if rec["failed"]:
        raise typer.Exit(1)


@app.command("search")
def search_cmd(
    preset: Annotated[str, typer.Option("--preset", "-p", help="preset name (see `cohac presets`) or a .toml file")],
    space: Annotated[
        list[str], typer.Option("--space", help="SECTION.FIELD=LO:HI[:log], a population field (repeatable)")
    ],
    agent: Annotated[str | None, typer.Option(help="the preset's agent/variant to tune (default: its first)")] = None,
    objective: Annotated[str, typer.Option(help="final_success | auc | matched_accuracy")] = "final_success",
    trials: Annotated[int, typer.Option(min=1, help="size of the study: trials finished, all workers together")] = 20,
    batch_size: Annotated[int, typer.Option(min=1, help="trials trained at once as one population")] = 8,
    seeds: Annotated[int, typer.Option(min=1, help="seeds per trial (0..N-1)")] = 2,
    storage: Annotated[
        str | None, typer.Option(help="Optuna RDB URL (sqlite:///x.db, postgresql://...): resumable, shared")
    ] = None,
    study_name: Annotated[str | None, typer.Option(help="study name (default <preset>-<agent>-<objective>)")] = None,
    direction: Annotated[str, typer.Option(help="maximize | minimize")] = "maximize",
    sampler_seed: Annotated[int | None, typer.Option(help="seed of the TPE sampler")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="override SECTION.FIELD=VALUE (repeatable)")] = None,
    smoke: Annotated[bool, typer.Option(help="the preset's CPU-sized smoke variant")] = False,
    out: Annotated[str | None, typer.Option(help="folder for each batch's tables and trials.csv")] = None,
    progress: Progress = True,
    top: Annotated[int, typer.Option(min=1, help="rows of the printed table")] = 10,
) -> None:
    """Tune population fields of one preset agent with Optuna; each batch of trials is one compiled population.

    Several workers (one machine or many) join one study with the same --storage and --study-name; the same
    command after a kill finishes the remainder."""
    from cohac_jax.config import ConfigError
    from cohac_jax.search import parse_space_args, report, search

    name = preset + "-smoke" if smoke and not preset.endswith(("-smoke", ".toml")) else preset
    p, runs = _resolve(name, seeds, None, set_ or [], [agent] if agent else [])
    label, cfg = runs[0]
    from cohac_jax.protocol import ExperimentConfig

    if not isinstance(cfg, ExperimentConfig):  # brax_sac / brax_ppo
        _fail(f"--agent {label}: Brax's agents train in Brax's own loops, one seed at a time; search tunes populations")
    if agent is None and len(p.runs) > 1:
        typer.echo(f"tuning agent '{label}' (first of {', '.join(lbl for lbl, _ in p.runs)}; --agent to choose)")
    try:
        parsed = parse_space_args(space)
        study = search(
            cfg,
            parsed,
            objective=objective,
            n_trials=trials,
            batch_size=batch_size,
            seeds=cfg.seeds,
            storage=storage,
            study_name=study_name or f"{p.name}-{label}-{objective}",
            direction=direction,
            sampler_seed=sampler_seed,
            progress=progress,
            out=out,
        )
    except ConfigError as e:
        _fail(str(e))
    text, ok = report(study, list(parsed), top)
    typer.echo(text)
    if not ok:
        raise typer.Exit(1)


@app.command()
def plot(directory: Annotated[str, typer.Argument(help="a preset results folder, or a sweep folder of them")]) -> None:
    """Draw the thesis figures of a results folder into <dir>/figures/."""
    from cohac_jax import plots

    if not os.path.isdir(directory):
        _fail(f"not a directory: {directory}")
    targets = (
        [directory]
        if os.path.exists(os.path.join(directory, "preset.json"))
        else sorted(
            os.path.join(directory, d)
            for d in os.listdir(directory)
            if os.path.exists(os.path.join(directory, d, "preset.json"))
        )
    )
    if not targets:
        _fail(f"{directory} holds no preset results (no preset.json)")
    sweep = targets != [directory]
    for t in targets:
        # a sweep's figures all go into one report folder, <sweep>/figures/<preset>/
        out = os.path.join(directory, "figures", os.path.basename(t)) if sweep else os.path.join(t, "figures")
        for path in plots.draw_all(t, out):
            typer.echo(f"wrote {path}")


@app.command("render")
def render_cmd(
    directory: Annotated[str, typer.Argument(help="a preset results folder (first agent by default) or one agent's")],
    agent: Annotated[str | None, typer.Option(help="which agent of a preset folder")] = None,
    seed: Annotated[int | None, typer.Option(help="which seed's run (default the first)")] = None,
    mode: Annotated[int, typer.Option(help="the mode of the episode (0-based)")] = 0,
    out: Annotated[str | None, typer.Option(help="GIF path (default <agent dir>/render-seedS-modeM.gif)")] = None,
    every: Annotated[int, typer.Option(min=1, help="draw every k-th primitive step")] = 5,
    frames: Annotated[int | None, typer.Option(min=1, help="at most this many frames")] = None,
    fps: Annotated[int, typer.Option(min=1, help="frames per second")] = 20,
    progress: Progress = True,
) -> None:
    """Draw one greedy test episode of a trained run (from its checkpoint) as a GIF (and MP4 with ffmpeg)."""
    from cohac_jax import render
    from cohac_jax.checkpoint import CheckpointError
    from cohac_jax.config import ConfigError

    try:
        run_ = render.load_run(directory, agent)
        if progress:  # the one stage without a bar: compiling the episode is most of it
            typer.echo(f"render: {run_.directory}: one greedy test episode in mode {mode} (compiles first)", err=True)
        trace = render.rollout(run_, seed, mode)
        path = out or os.path.join(run_.directory, f"render-seed{trace.seed}-mode{mode}.gif")
        written = render.save(trace, path, every, frames, fps, progress)
    except (render.RenderError, CheckpointError, ConfigError) as e:
        _fail(str(e))
    typer.echo(f"{trace.agent} seed {trace.seed} mode {mode}: {trace.steps} steps, success {trace.success}")
    for p in written:
        typer.echo(f"wrote {p}")


@app.command("presets")
def presets_cmd(
    show: Annotated[str | None, typer.Option(help="print one preset's resolved configs as JSON")] = None,
) -> None:
    """List the presets (one per thesis figure, each with a -smoke variant; pendulum ones with a -cpu variant)."""
    from cohac_jax import presets

    if show:
        _, runs = _resolve(show, None, None, [], [])
        typer.echo(json.dumps({label: cfg.to_dict() for label, cfg in runs}, indent=2, default=list))
        return
    for name in presets.names():
        p = presets.get(name)
        labels = ", ".join(lbl for lbl, _ in p.runs)
        typer.echo(f"{name:<16} fig {p.figure:<9} {labels}")


@app.command()
def bench(
    workload: Annotated[str, typer.Option(help="thesis-pendulum | reference-pendulum | ant")] = "thesis-pendulum",
    runs: Annotated[str, typer.Option(help="run counts, comma-separated (e.g. 1,8,64,256)")] = "1,8",
    episodes: Annotated[int, typer.Option(min=1, help="training episodes per timed chunk")] = 3,
    json_out: Annotated[str | None, typer.Option("--json", help="write one record per run count here")] = None,
    hlo_stats: Annotated[
        bool, typer.Option("--hlo-stats", help="print op counts per while-loop body of the compiled chunk; no timing")
    ] = False,
    progress: Progress = True,
) -> None:
    """Time compiled training chunks (steady state; compile apart) and print steps/s per run and summed."""
    from cohac_jax import bench as B
    from cohac_jax.progress import Progress as Bar

    if workload not in B.WORKLOADS:
        _fail(f"--workload {workload!r}: allowed {list(B.WORKLOADS)}")
    try:
        counts = [int(x) for x in runs.split(",") if x.strip()]
        assert counts and all(c > 0 for c in counts)
    except (ValueError, AssertionError):
        _fail(f"--runs {runs!r}: expected positive ints separated by commas, e.g. 1,8,64")
    records = []
    # stages done of total: per run count, the timed chunk and its update-free twin (and the ant's env step)
    per_count = 1 if hlo_stats else 2 + (workload == "ant")
    bar = Bar(len(counts) * per_count, f"bench {workload}", unit="stage", enabled=progress)
    stages = [0]

    def stage(what: str) -> None:
        bar.update(stages[0], [what])
        stages[0] += 1

    try:
        _bench(B, workload, counts, episodes, json_out, hlo_stats, records, stage, bar.echo)
        bar.update(stages[0])
    finally:
        bar.close()


def _bench(B, workload: str, counts: list[int], episodes: int, json_out, hlo_stats: bool, records, stage, echo):
    from cohac_jax.results import atomic_write_json

    if hlo_stats:
        # per-step op counts of the optimized HLO, on any backend (on a GPU each op is at least one kernel launch)
        for n in counts:
            stage(f"runs {n}: compile and count ops")
            records.append(B.hlo_stats(B.workload_config(workload, n, episodes)))
            echo(B.format_hlo_stats(records[-1]))
            if json_out:
                atomic_write_json(json_out, records)
        return
    echo(
        f"{'runs':>5} {'steps/s/run':>12} {'steps/s total':>14} {'episodes/s':>11} {'compile s':>10} "
        f"{'update share':>13}  device"
    )
    for n in counts:
        r = B.bench_training(workload, n, episodes, stage=stage)
        records.append(r)
        echo(
            f"{n:>5} {r['steps_per_s_per_run']:>12.0f} {r['steps_per_s_total']:>14.0f} "
            f"{r['episodes_per_s']:>11.2f} {r['compile_s']:>10.1f} {r['update_share']:>13.2f}  {r['device']}"
        )
        if workload == "ant":
            stage(f"runs {n}: the env step alone")
            s = B.bench_ant_step(n)
            records.append(s)
            echo(
                f"      env step alone: {s['ours_physics_steps_per_s_total']:.0f} physics steps/s, raw mjx "
                f"{s['raw_mjx_physics_steps_per_s_total']:.0f} (ratio {s['ours_vs_raw']:.2f})"
            )
        if json_out:
            atomic_write_json(json_out, records)


@app.command("detector-bench")
def detector_bench(
    streams: Annotated[
        list[str] | None, typer.Option(help="ENV/MODES:POLICY, repeatable (policies: random, scripted, trained)")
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
    arms: Annotated[str, typer.Option(help="known (modes known) and/or open (max 5 modules, unknown)")] = "known,open",
    cache: Annotated[str, typer.Option(help="stream cache directory")] = "runs/detector_bench",
    json_out: Annotated[str | None, typer.Option("--json", help="write the records (a JSON list) here")] = None,
) -> None:
    """The context detector alone on cached streams of primitive transitions: accuracy, delays, spawns."""
    from cohac_jax import detector_bench as B
    from cohac_jax.config import ConfigError
    from cohac_jax.results import atomic_write_json

    try:
        specs = [
            B.StreamSpec.parse(s, policy, switch_every=switch_every, blocks=blocks)
            for s in (streams or list(B.DEFAULT_STREAMS))
        ]
        settings = dict(B.parse_setting(t) for t in (setting or ["defaults", "thesis"]))
        records = B.run(specs, settings, B.parse_seeds(seeds), tuple(arms.split(",")), cache, typer.echo)
    except ConfigError as e:
        _fail(str(e))
    typer.echo(B.table(records))
    if json_out:
        atomic_write_json(json_out, records)


@app.command()
def run(
    out: Annotated[str | None, typer.Option(help="results directory (default: runs/main-<time>)")] = None,
    resume: Annotated[bool, typer.Option(help="continue an interrupted run in --out")] = False,
    smoke: Annotated[bool, typer.Option(help="the preset's tiny variant (seconds; checks the pipeline only)")] = False,
    jobs: Annotated[
        int | None, typer.Option(min=1, help="agents trained at once, each in its own process (default: all)")
    ] = None,
    progress: Progress = True,
) -> None:
    """The main job: CoHAC, HAC and the oracle on the 2-mode torque-sign pendulum (CPU-sized: minutes).

    Prints a verdict (final test success per agent and mode, the detector's accuracy and switch delays) and
    writes three figures to <out>/figures/; every agent's config and final checkpoint stay in <out>/<agent>/."""
    from cohac_jax import main_job

    name = RUN_DEFAULT + ("-smoke" if smoke else "")
    typer.echo(f"cohac run: CoHAC vs HAC vs the oracle on the 2-mode torque-sign pendulum (preset '{name}').")
    typer.echo("The torque sign flips every block of episodes: HAC relearns each mode, CoHAC keeps one module each.")
    p, runs = _resolve(name, None, None, [], [])
    if out is None:
        import time

        out = os.path.join("runs", time.strftime("main-%Y%m%d-%H%M%S"))  # never overwrites an earlier run
    # all agents at once by default, even past the cores: the agents' costs differ (hac about half of cohac's), so
    # with one process per core the last agent would start late and run alone on a half-idle CPU (docs/design.md)
    jobs = min(len(runs), jobs or len(runs))
    if jobs == 1:
        _train_preset(p, runs, out, resume, progress, 1)
    else:
        _train_agents_parallel(name, p, [lbl for lbl, _ in runs], out, resume, jobs, progress)
    typer.echo("\n" + main_job.verdict(out))
    for path in main_job.figures(out):
        typer.echo(f"wrote {path}")
    typer.echo(f"checkpoints and configs: {out}/<agent>/ (checkpoints/, config.json)")


def _train_agents_parallel(
    name: str, p, labels: list[str], out: str, resume: bool, jobs: int, progress: bool = True
) -> None:
    """Train the agents of preset `name` in `jobs` processes side by side (one agent's program keeps about one
    CPU core busy: small networks), each logging to <out>/<agent>.log (with its progress as plain lines); this
    process shows one row per agent, read from the status file each one's run writes; then print their tables."""
    import subprocess
    import time

    from cohac_jax.progress import STATUS_FILE, Board
    from cohac_jax.results import atomic_write_json, load

    os.makedirs(out, exist_ok=True)
    board = Board(progress)
    pending, running, failed = list(labels), [], []
    try:
        while pending or running:
            while pending and len(running) < jobs:
                label = pending.pop(0)
                cmd = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", name, "--agent", label]
                cmd += ["--out", out, *([] if progress else ["--no-progress"]), *(["--resume"] if resume else [])]
                log = open(os.path.join(out, f"{label}.log"), "w")
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
                running.append((label, proc, log, time.time()))
                board.watch(label, os.path.join(out, label, STATUS_FILE))
                board.echo(f"training {label} (log: {log.name})")
            for item in list(running):
                label, proc, log, t0 = item
                if proc.poll() is not None:
                    running.remove(item)
                    log.close()
                    board.done(label)
                    board.echo(f"{label}: {'done' if proc.returncode == 0 else 'FAILED'} in {time.time() - t0:.0f} s")
                    if proc.returncode != 0:
                        failed.append(label)
            board.refresh()
            time.sleep(0.5)
    finally:
        board.close()
    # every child wrote preset.json with its own label: write the whole preset's once they are done
    meta = {"name": p.name, "figure": p.figure, "title": p.title, "labels": labels}
    atomic_write_json(os.path.join(out, "preset.json"), meta)
    if failed:
        _fail(f"agents failed: {failed} (see their logs in {out}; finished agents are intact, --resume continues)")
    for label in labels:
        _print_table(label, load(os.path.join(out, label)))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
