"""The programmatic API: `import cohac_jax` and train, evaluate or load in-process.

import cohac_jax
cfg = cohac_jax.presets.get("quick").runs[0][1]          # an ExperimentConfig
cfg = cfg.replace(detector=cfg.detector.replace(alpha=0.05), seeds=(0, 1, 2))
res = cohac_jax.train(cfg)                                 # Results: DataFrames + final state
res.tests.groupby("after_episodes")["success"].mean()

# a population: 3 settings x 3 seeds as one compiled program, then one Results per setting
pop = cohac_jax.train(cfg, population=[{"detector.phi": p} for p in (0.1, 0.2, 0.4)])
[r.summary["final_success"]["mean"] for r in pop.settings()]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
import pandas as pd

from cohac_jax import results
from cohac_jax.experiment import config as experiment_config
from cohac_jax.experiment import loop
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig


@dataclass
class Results:
    """What a training run produced: the results-store tables, its summary and (in-process) final state."""

    config: ExperimentConfig | dict
    tests: pd.DataFrame  # run x test phase x mode: success, mean_length
    train: pd.DataFrame  # run x training episode
    windows: pd.DataFrame  # run x detector window
    summary: dict[str, Any]
    state: Any = None  # batched TrainState (None when loaded from disk; a list, one per program, for groups)
    setting_configs: list[ExperimentConfig] | None = None  # per setting, when settings changed shapes

    @property
    def n_settings(self) -> int:
        if self.setting_configs is not None:
            return len(self.setting_configs)
        pop = self.config.population if isinstance(self.config, ExperimentConfig) else self.config.get("population")
        return max(1, len(pop or ()))

    def setting(self, k: int) -> Results:
        """The runs of population setting k alone, as if that setting had been trained by itself
        (`run` renumbered from 0; the state is not split)."""
        if not 0 <= k < self.n_settings:
            raise IndexError(f"setting {k} out of range: this result has {self.n_settings} setting(s)")
        if self.setting_configs is not None:
            cfg = self.setting_configs[k]
        elif isinstance(self.config, ExperimentConfig):
            cfg = self.config.setting_config(k)
        else:
            cfg = self.config

        def part(df: pd.DataFrame) -> pd.DataFrame:
            if not len(df) or "setting" not in df:
                return df
            d = results.of_setting(df, k).copy()
            d["run"] -= d["run"].min()
            return d.reset_index(drop=True)

        summary = self.summary["settings"][k] if "settings" in self.summary else self.summary
        return Results(cfg, part(self.tests), part(self.train), part(self.windows), summary)

    def settings(self) -> list[Results]:
        """One Results per population setting (a single one without a population)."""
        return [self.setting(k) for k in range(self.n_settings)]


def population_groups(
    config: ExperimentConfig, population: list[dict[str, Any]]
) -> list[tuple[ExperimentConfig, list[int]]]:
    """Split population settings into compiled programs: (config with that group's population, the settings'
    indices). A setting's traced fields (`protocol.POPULATION_FIELDS`) vary inside one program; any other
    SECTION.FIELD in it (levels, H, hidden sizes, window n, buffer sizes, max modules, ...) changes shapes,
    so settings are grouped by those values, one program per group. Raises ConfigError for a bad name or
    value, before anything compiles."""
    from cohac_jax.config import ConfigError
    from cohac_jax.experiment.presets import apply_overrides

    groups: dict[str, tuple[dict, list]] = {}
    for k, setting in enumerate(population):
        if not isinstance(setting, dict):
            raise ConfigError(f"population[{k}] = {setting!r} is invalid: allowed a dict of SECTION.FIELD: value")
        shape = {n: v for n, v in setting.items() if n not in experiment_config.POPULATION_FIELDS}
        traced = {n: v for n, v in setting.items() if n in experiment_config.POPULATION_FIELDS}
        key = json.dumps(shape, sort_keys=True, default=list)
        groups.setdefault(key, (shape, []))[1].append((k, traced))
    out = []
    for shape, items in groups.values():
        try:
            cfg = apply_overrides(config, [f"{n}={json.dumps(v, default=list)}" for n, v in shape.items()])
            cfg = cfg.replace(population=tuple(t for _, t in items))
        except ConfigError as e:
            raise ConfigError(f"population setting(s) {[k for k, _ in items]}: {e}") from None
        out.append((cfg, [k for k, _ in items]))
    return out


def train(
    config: ExperimentConfig,
    seeds: tuple[int, ...] | list[int] | None = None,
    out: str | None = None,
    resume: bool = False,
    progress: bool = False,
    population: list[dict[str, Any]] | None = None,
) -> Results:
    """Run the whole protocol of `config` (for `seeds`, default the config's) in-process.

    `population`: settings, each a dict of SECTION.FIELD -> value; every setting runs with every seed.
    Settings that differ only in traced numeric fields (`protocol.POPULATION_FIELDS`, e.g. "detector.phi",
    "hac.actor_lr") run as one compiled program; fields that change shapes (e.g. "detector.window",
    "hac.hidden") group the settings into one program per distinct value (`population_groups`; with `out`,
    group g is written to `out/group-g`). `Results.settings()` splits the result per setting, in the
    population's order. With `out`, results and checkpoints are also written there (see `cohac train`)."""
    if seeds is not None:
        config = config.replace(seeds=tuple(seeds))
    if population is None:
        r = loop.run(config, out=out, resume=resume, progress=progress)
        return Results(config, r["tests"], r["train"], r["windows"], r["summary"], r["state"])
    population = [dict(s) for s in population]
    groups = population_groups(config, population)
    if len(groups) == 1 and not any(n not in experiment_config.POPULATION_FIELDS for s in population for n in s):
        cfg = groups[0][0]
        r = loop.run(cfg, out=out, resume=resume, progress=progress)
        return Results(cfg, r["tests"], r["train"], r["windows"], r["summary"], r["state"])
    import os

    S = len(config.seeds)
    tables: dict[str, list[pd.DataFrame]] = {"tests": [], "train": [], "windows": []}
    summaries: list[Any] = [None] * len(population)
    setting_configs: list[Any] = [None] * len(population)
    states = []
    for g, (cfg, index) in enumerate(groups):
        r = loop.run(
            cfg, out=None if out is None else os.path.join(out, f"group-{g}"), resume=resume, progress=progress
        )
        states.append(r["state"])
        for t in tables:
            df = r[t]
            if len(df):
                df = df.copy()
                glob = np.asarray(index)[df["setting"].to_numpy()]
                df["run"] = glob * S + df["run"].to_numpy() % S
                df["setting"] = glob
                df.insert(0, "group", g)
                tables[t].append(df)
        for j, k in enumerate(index):
            summaries[k] = {**r["summary"]["settings"][j], "setting": k, "values": population[k], "group": g}
            setting_configs[k] = cfg.setting_config(j)
    frames = {t: pd.concat(v, ignore_index=True) if v else pd.DataFrame() for t, v in tables.items()}
    summary = {"settings": summaries, "groups": len(groups)}
    return Results(config, frames["tests"], frames["train"], frames["windows"], summary, states, setting_configs)


def evaluate(result: Results, episodes_per_mode: int = 200, phase: int = 10_000) -> pd.DataFrame:
    """Greedy test episodes of a trained in-process result in every mode: one row per run x mode."""
    if result.state is None:
        raise ValueError("evaluate needs an in-process result (train(...)); a loaded one has no state")
    cfg = result.config
    agent = protocol.build_agent(cfg)
    m = protocol.test_phase(
        agent,
        cfg.env.table,
        cfg.env.n_modes,
        episodes_per_mode,
        protocol.parallel_tests(cfg.protocol),
        result.state,
        protocol.test_keys(cfg, phase),
    )
    m = jax.tree_util.tree_map(np.asarray, m)
    return loop.with_setting(results.test_rows(m, cfg.run_seeds, phase, int(cfg.protocol.episodes), chunk=-1), cfg)


def load(path: str) -> Results:
    """A results directory written by `cohac train` or `train(..., out=...)`."""
    d = results.load(path)
    return Results(d["config"], d["tests"], d["train"], d["windows"], d["summary"])


def load_trained(path: str) -> Results:
    """A results directory with its final state restored from the newest checkpoint: `evaluate` and the agent's
    programs work on it as on the result of `train`. Raises CheckpointError when there is no valid checkpoint."""
    import os

    from cohac_jax.checkpoint import Checkpointer, CheckpointError, fingerprint

    r = load(path)
    cfg = ExperimentConfig.from_dict(r.config)
    ckpt = Checkpointer(os.path.join(path, "checkpoints"))
    try:
        step = ckpt.latest()
        if step is None:
            raise CheckpointError(f"{path} holds no checkpoint (trained with --no-checkpoint?)")
        like = protocol.init_state(protocol.build_agent(cfg), cfg)
        state, _ = ckpt.restore(step, like, fingerprint(cfg.to_dict()))
    finally:
        ckpt.close()
    return Results(cfg, r.tests, r.train, r.windows, r.summary, state)
