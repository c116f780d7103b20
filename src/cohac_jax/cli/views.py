"""`cohac plot` (a results folder's figures), `cohac render` (one episode of a trained run as pictures) and
`cohac presets` (the presets, or one's resolved configs).

Apart from the other commands: these train nothing, they show what a run or a preset holds.
"""

from __future__ import annotations

import json
import os
from typing import Annotated

import typer

from cohac_jax.cli.app import Progress, fail, resolve_preset


def plot(directory: Annotated[str, typer.Argument(help="a preset results folder, or a sweep folder of them")]) -> None:
    """Draw the thesis figures of a results folder into <dir>/figures/."""
    from cohac_jax import plots

    if not os.path.isdir(directory):
        fail(f"not a directory: {directory}")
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
        fail(f"{directory} holds no preset results (no preset.json)")
    sweep = targets != [directory]
    for t in targets:
        # a sweep's figures all go into one report folder, <sweep>/figures/<preset>/
        out = os.path.join(directory, "figures", os.path.basename(t)) if sweep else os.path.join(t, "figures")
        for path in plots.draw_all(t, out):
            typer.echo(f"wrote {path}")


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
        fail(str(e))
    typer.echo(f"{trace.agent} seed {trace.seed} mode {mode}: {trace.steps} steps, success {trace.success}")
    for p in written:
        typer.echo(f"wrote {p}")


def presets_cmd(
    show: Annotated[str | None, typer.Option(help="print one preset's resolved configs as JSON")] = None,
) -> None:
    """List the presets (one per thesis figure, each with a -smoke variant; pendulum ones with a -cpu variant)."""
    from cohac_jax.experiment import presets

    if show:
        _, runs = resolve_preset(show, None, None, [], [])
        typer.echo(json.dumps({label: cfg.to_dict() for label, cfg in runs}, indent=2, default=list))
        return
    for name in presets.names():
        p = presets.get(name)
        labels = ", ".join(lbl for lbl, _ in p.runs)
        typer.echo(f"{name:<16} fig {p.figure:<9} {labels}")
