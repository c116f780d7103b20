"""What the `cohac` commands share: the quiet flag, errors, a preset resolved with the command line's changes, a
results table, a preset trained agent by agent.

Apart from the commands (`cli.train`, `cli.sweep`, `cli.search`, `cli.views`, `cli.bench`) so that each family of
commands imports these without importing the others; `cli.main` holds the typer app and registers every command.
"""

from __future__ import annotations

import os
from typing import Annotated

import typer

# every long command's quiet flag, one name everywhere: on a terminal a bar, elsewhere (a log) plain lines now and then
Progress = Annotated[
    bool,
    typer.Option(
        "--progress/--no-progress",
        " /--quiet",
        help="show progress: a bar on a terminal, plain lines in a log (--quiet / --no-progress: none)",
    ),
]


def fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def resolve_preset(
    preset: str, seeds: int | None, episodes: int | None, overrides: list[str], only: list[str], first_seed: int = 0
):
    """Preset + command-line changes -> validated (label, config) pairs, before anything compiles."""
    from cohac_jax.config import ConfigError
    from cohac_jax.experiment import presets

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
        fail(str(e))
    return p, runs


def print_table(label: str, result: dict) -> None:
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


def train_preset(
    p, runs, out: str, resume: bool, progress: bool, checkpoint_every: int, checkpoint: bool = True, devices=None
) -> dict:
    from cohac_jax.checkpoint import CheckpointError
    from cohac_jax.config import ConfigError
    from cohac_jax.experiment import loop
    from cohac_jax.experiment.config import ExperimentConfig
    from cohac_jax.results import atomic_write_json

    os.makedirs(out, exist_ok=True)
    atomic_write_json(
        os.path.join(out, "preset.json"),
        {"name": p.name, "figure": p.figure, "title": p.title, "labels": [lbl for lbl, _ in runs]},
    )
    results = {}
    for label, cfg in runs:
        # brax_sac / brax_ppo run Brax's own training loops (experiment.brax_agents); every other agent, the protocol's
        run_fn = loop.run if isinstance(cfg, ExperimentConfig) else _brax_run()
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
        except (loop.RunDirError, CheckpointError, ConfigError) as e:
            fail(str(e))
        print_table(label, results[label])
    return results


def _brax_run():
    from cohac_jax.experiment import brax_agents as brax_baselines

    return brax_baselines.run
