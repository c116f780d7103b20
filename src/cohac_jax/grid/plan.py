"""What a grid trains (`cohac grid`): the jobs resolved from the presets it names, an agent that several presets
share (the same canonical config) one job serving each of them.

Apart from the driver (`grid.driver`) and the workers (`grid.worker`), which both resolve the same jobs from a `Spec`:
planning needs no process, no device and no compile, and every error surfaces here before anything starts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cohac_jax.config import ConfigError
from cohac_jax.experiment.agents import canonical
from cohac_jax.experiment.config import ExperimentConfig

# the thesis's pendulum grid (fig5_14 is the Ant Reacher: figure 5.14 of the thesis)
PENDULUM_GRID = ("fig5_3", "fig5_5", "fig5_6", "fig5_9", "fig5_11", "fig5_12", "fig5_13", "beyond")


@dataclass(frozen=True)
class Member:
    """One preset label served by a job: its own (preset-resolved) config goes to its folder. In a packed job
    (`Spec.pack`) `setting` is the population setting whose runs are this member's."""

    preset: str
    label: str
    config: ExperimentConfig
    setting: int | None = None


@dataclass(frozen=True)
class Job:
    """One compiled program: the canonical config it trains and every preset label it serves."""

    name: str
    config: ExperimentConfig
    members: tuple[Member, ...]


@dataclass(frozen=True)
class Spec:
    """What the grid was asked for (workers resolve the same jobs from it)."""

    presets: tuple[str, ...]
    seeds: int | None = None
    episodes: int | None = None
    overrides: tuple[str, ...] = ()
    agents: tuple[str, ...] = ()
    # agents whose programs differ only in what a population traces per run share one program (`experiment.packing`)
    pack: bool = False


def resolve(spec: Spec) -> list[Job]:
    """The grid's jobs, in preset order; raises ConfigError naming the preset or option, before any compile."""
    from cohac_jax.checkpoint import fingerprint  # imports orbax: only once a grid is resolved
    from cohac_jax.experiment import presets

    if not spec.presets:
        raise ConfigError("grid: name at least one preset (--preset)")
    if len(set(spec.presets)) != len(spec.presets):
        raise ConfigError(f"grid: --preset {list(spec.presets)} names a preset twice")
    if spec.seeds is not None and (not isinstance(spec.seeds, int) or spec.seeds < 1):
        raise ConfigError(f"grid: --seeds = {spec.seeds!r} is invalid: allowed a positive int")
    jobs: dict[str, tuple[str, ExperimentConfig, list[Member]]] = {}
    matched = set()
    for name in spec.presets:
        p = presets.get(name)
        for label, cfg in p.runs:
            # a bare label selects it in every preset, PRESET/LABEL in that preset only
            picked = {label, f"{p.name}/{label}"} & set(spec.agents)
            if spec.agents and not picked:
                continue
            matched |= picked
            if spec.seeds is not None:
                cfg = cfg.replace(seeds=tuple(range(spec.seeds)))
            if spec.episodes is not None:
                cfg = cfg.replace(protocol=cfg.protocol.replace(episodes=spec.episodes))
            try:
                cfg = presets.apply_overrides(cfg, list(spec.overrides))
            except ConfigError as e:
                raise ConfigError(f"preset {name} agent {label}: {e}") from None
            canon = canonical(cfg)
            key = fingerprint(canon.to_dict())
            jobs.setdefault(key, (f"{p.name}-{label}", canon, []))[2].append(Member(p.name, label, cfg))
    missing = sorted(set(spec.agents) - matched)
    if missing:
        raise ConfigError(f"grid: --agent {missing}: in none of the presets {list(spec.presets)}")
    if not jobs:
        raise ConfigError("grid: no agent to train")
    out = [Job(n, c, tuple(m)) for n, c, m in jobs.values()]
    return pack_jobs(out) if spec.pack else out


def pack_jobs(jobs: list[Job]) -> list[Job]:
    """Jobs that can share a program (`packing.program_key`) merged into one, in the order of their first job: its
    config the population of theirs (`packing.pack`), named by theirs joined with "+", every member tagged with its
    setting. A job alone in its program stays as it was."""
    from cohac_jax.experiment import packing

    groups: dict[str, list[Job]] = {}
    for j in jobs:
        groups.setdefault(packing.program_key(j.config), []).append(j)
    out = []
    for group in groups.values():
        if len(group) == 1:
            out.append(group[0])
            continue
        members = tuple(dataclasses.replace(m, setting=k) for k, j in enumerate(group) for m in j.members)
        out.append(Job("+".join(j.name for j in group), packing.pack([j.config for j in group]), members))
    return out
