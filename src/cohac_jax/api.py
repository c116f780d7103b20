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

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
import pandas as pd

from cohac_jax import protocol, results
from cohac_jax.protocol import ExperimentConfig


@dataclass
class Results:
    """What a training run produced: the results-store tables, its summary and (in-process) final state."""

    config: ExperimentConfig | dict
    tests: pd.DataFrame  # run x test phase x mode: success, mean_length
    train: pd.DataFrame  # run x training episode
    windows: pd.DataFrame  # run x detector window
    summary: dict[str, Any]
    state: Any = None  # batched TrainState (None when loaded from disk)

    @property
    def n_settings(self) -> int:
        pop = self.config.population if isinstance(self.config, ExperimentConfig) else self.config.get("population")
        return max(1, len(pop or ()))

    def setting(self, k: int) -> Results:
        """The runs of population setting k alone, as if that setting had been trained by itself
        (`run` renumbered from 0; the state is not split)."""
        if not 0 <= k < self.n_settings:
            raise IndexError(f"setting {k} out of range: this result has {self.n_settings} setting(s)")
        cfg = self.config.setting_config(k) if isinstance(self.config, ExperimentConfig) else self.config

        def part(df: pd.DataFrame) -> pd.DataFrame:
            if not len(df) or "setting" not in df:
                return df
            d = df[df["setting"] == k].copy()
            d["run"] -= d["run"].min()
            return d.reset_index(drop=True)

        summary = self.summary["settings"][k] if "settings" in self.summary else self.summary
        return Results(cfg, part(self.tests), part(self.train), part(self.windows), summary)

    def settings(self) -> list[Results]:
        """One Results per population setting (a single one without a population)."""
        return [self.setting(k) for k in range(self.n_settings)]


def train(
    config: ExperimentConfig,
    seeds: tuple[int, ...] | list[int] | None = None,
    out: str | None = None,
    resume: bool = False,
    progress: bool = False,
    population: list[dict[str, float]] | None = None,
) -> Results:
    """Run the whole protocol of `config` (for `seeds`, default the config's) in-process.

    `population`: settings of numeric hyper-parameters (`protocol.POPULATION_FIELDS`, e.g.
    {"detector.phi": 0.3, "hac.actor_lr": 3e-4}); every setting runs with every seed, all in one compiled
    program. `Results.settings()` splits the result per setting. With `out`, results and checkpoints are
    also written there (see `cohac train`)."""
    if seeds is not None:
        config = config.replace(seeds=tuple(seeds))
    if population is not None:
        config = config.replace(population=tuple(dict(s) for s in population))
    r = protocol.run(config, out=out, resume=resume, progress=progress)
    return Results(config, r["tests"], r["train"], r["windows"], r["summary"], r["state"])


def evaluate(result: Results, episodes_per_mode: int = 200, phase: int = 10_000) -> pd.DataFrame:
    """Greedy test episodes of a trained in-process result in every mode: one row per run x mode."""
    if result.state is None:
        raise ValueError("evaluate needs an in-process result (train(...)); a loaded one has no state")
    cfg = result.config
    agent = protocol.build_agent(cfg)
    m = protocol.test_phase(
        agent,
        cfg.env.modes,
        cfg.env.n_modes,
        episodes_per_mode,
        protocol.parallel_tests(cfg.protocol),
        result.state,
        protocol.test_keys(cfg, phase),
    )
    m = jax.tree_util.tree_map(np.asarray, m)
    return protocol._with_setting(results.test_rows(m, cfg.run_seeds, phase, int(cfg.protocol.episodes), chunk=-1), cfg)


def load(path: str) -> Results:
    """A results directory written by `cohac train` or `train(..., out=...)`."""
    d = results.load(path)
    return Results(d["config"], d["tests"], d["train"], d["windows"], d["summary"])
