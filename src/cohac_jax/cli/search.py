"""`cohac search`: Optuna over one preset agent's population fields (`search`).

Apart from the other commands: its many options and its report are of the search alone.
"""

from __future__ import annotations

from typing import Annotated

import typer

from cohac_jax.cli.app import Progress, fail, resolve_preset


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
    from cohac_jax.tune.study import parse_space_args, report, search

    name = preset + "-smoke" if smoke and not preset.endswith(("-smoke", ".toml")) else preset
    p, runs = resolve_preset(name, seeds, None, set_ or [], [agent] if agent else [])
    label, cfg = runs[0]
    from cohac_jax.experiment.config import ExperimentConfig

    if not isinstance(cfg, ExperimentConfig):  # brax_sac / brax_ppo
        fail(f"--agent {label}: Brax's agents train in Brax's own loops, one seed at a time; search tunes populations")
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
        fail(str(e))
    text, ok = report(study, list(parsed), top)
    typer.echo(text)
    if not ok:
        raise typer.Exit(1)
