"""`cohac train` (one preset's agents) and `cohac run` (the main job: its agents side by side in child processes).

Apart from the other commands: the commands that train one preset, with the child processes that `run` starts.
"""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from cohac_jax.cli.app import Progress, fail, print_table, resolve_preset, train_preset

RUN_DEFAULT = "main"  # assets/presets/main.toml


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
    p, runs = resolve_preset(preset, seeds, episodes, set_ or [], agent or [], first_seed)
    train_preset(p, runs, out or os.path.join("runs", p.name), resume, progress, checkpoint_every, checkpoint, devices)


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
    from cohac_jax.experiment import main_job

    name = RUN_DEFAULT + ("-smoke" if smoke else "")
    typer.echo(f"cohac run: CoHAC vs HAC vs the oracle on the 2-mode torque-sign pendulum (preset '{name}').")
    typer.echo("The torque sign flips every block of episodes: HAC relearns each mode, CoHAC keeps one module each.")
    p, runs = resolve_preset(name, None, None, [], [])
    if out is None:
        import time

        out = os.path.join("runs", time.strftime("main-%Y%m%d-%H%M%S"))  # never overwrites an earlier run
    # all agents at once by default, even past the cores: the agents' costs differ (hac about half of cohac's), so
    # with one process per core the last agent would start late and run alone on a half-idle CPU (docs/design.md)
    jobs = min(len(runs), jobs or len(runs))
    if jobs == 1:
        train_preset(p, runs, out, resume, progress, 1)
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
        fail(f"agents failed: {failed} (see their logs in {out}; finished agents are intact, --resume continues)")
    for label in labels:
        print_table(label, load(os.path.join(out, label)))
