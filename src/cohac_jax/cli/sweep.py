"""`cohac sweep` (every preset in turn, in processes side by side, or the CPU-size grid) and `cohac grid` (many
presets' agents at once on one device).

Apart from the other commands: the commands that train many presets; `sweep` ends with `cli.views.plot`.
"""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from cohac_jax.cli.app import Progress, fail, resolve_preset, train_preset
from cohac_jax.cli.views import plot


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
    from cohac_jax.experiment import presets

    if cpu:
        _sweep_cpu(out, only or [], jobs, collect, figures, progress)
        return
    # -tiny variants (tiny but not minutes-quick) belong to neither the full sweep nor the smoke one
    names = [n for n in presets.names() if n.endswith("-smoke") == smoke and not n.endswith(("-cpu", "-tiny"))]
    if only:
        wanted = {o if not smoke or o.endswith("-smoke") else o + "-smoke" for o in only}
        unknown = wanted - set(names)
        if unknown:
            fail(f"--only {sorted(unknown)}: unknown presets; available: {names}")
        names = [n for n in names if n in wanted]
    for name in names:  # validate every preset before anything runs
        resolve_preset(name, seeds, None, [], [])
    if jobs == 1:
        for i, name in enumerate(names):
            p, runs = resolve_preset(name, seeds, None, [], [])
            if progress:  # presets done of total; each agent's own bar follows
                typer.echo(f"sweep: preset {i + 1}/{len(names)} {name} ({i} done)", err=True)
            train_preset(p, runs, os.path.join(out, name), resume, progress, 1)
    else:
        _sweep_parallel(names, out, seeds, resume, jobs, progress)
    plot(out)


def _sweep_cpu(
    out: str, only: list[str], jobs: int, collect: str | None, figures: str | None, progress: bool = True
) -> None:
    """The -cpu grid (`grid.cpu_sweep.sweep`): jobs in order, `jobs` at a time, each resuming its directory."""
    from cohac_jax.config import ConfigError
    from cohac_jax.experiment.loop import RunDirError
    from cohac_jax.grid import cpu_sweep

    names = cpu_sweep.cpu_presets()
    wanted = [o if o.endswith(cpu_sweep.SUFFIX) else o + cpu_sweep.SUFFIX for o in only]
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        fail(f"--only {unknown}: unknown presets; available: {names}")
    try:
        failed = cpu_sweep.sweep(out, jobs, collect, figures, wanted or None, progress=progress)
    except (ConfigError, RunDirError) as e:
        fail(str(e))
    if failed:
        fail(f"jobs failed: {failed} (their output is above; finished jobs are intact; rerun to resume)")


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
        fail(f"presets failed: {failed} (see their logs {out}/<preset>.log; finished presets are intact)")


def grid_cmd(
    preset: Annotated[list[str], typer.Option("--preset", "-p", help="a preset to train (repeatable)")],
    out: Annotated[str, typer.Option(help="results folder: one folder per preset, figures, claims.md, grid.json")],
    seeds: Annotated[int | None, typer.Option(help="seeds per agent (0..N-1; default each preset's)")] = None,
    episodes: Annotated[int | None, typer.Option(help="training episodes (overrides the presets)")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override SECTION.FIELD=VALUE for every agent")
    ] = None,
    agent: Annotated[
        list[str] | None,
        typer.Option(help="only these agents/variants of the presets (PRESET/LABEL: in that preset only)"),
    ] = None,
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
    pack: Annotated[
        bool,
        typer.Option(
            help="agents that differ only in traced fields (hyper-parameters, the detector's window test) share "
            "one program, each variant's tables still in its own folder (--no-pack: a program per agent)"
        ),
    ] = True,
    progress: Progress = True,
) -> None:
    """Train every agent of every named preset at the same time on one device (one thread per program); an
    agent several presets share trains once. Tables are written after every chunk."""
    from cohac_jax.checkpoint import CheckpointError
    from cohac_jax.config import ConfigError
    from cohac_jax.experiment.loop import RunDirError
    from cohac_jax.grid import driver as grid
    from cohac_jax.grid import plan

    names = tuple(p + "-smoke" if smoke and not p.endswith(("-smoke", ".toml")) else p for p in preset)
    spec = plan.Spec(names, seeds, episodes, tuple(set_ or ()), tuple(agent or ()), pack)
    try:
        plan.resolve(spec)  # every error before a process starts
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
        fail(str(e))
    typer.echo(
        f"grid {'finished' if rec['finished'] else 'NOT finished'} in {rec['wall_s']} s (compile {rec['compile_s']} s)"
        f"; projected {rec['projected_wall_s']} s; {os.path.join(out, 'grid.json')}"
    )
    if rec["failed"]:
        raise typer.Exit(1)
