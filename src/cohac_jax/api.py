"""The programmatic API: `import cohac_jax` and train, evaluate or load in-process.

import cohac_jax
cfg = cohac_jax.presets.get("quick").runs[0][1]          # an ExperimentConfig
cfg = cfg.replace(detector=cfg.detector.replace(alpha=0.05), seeds=(0, 1, 2))
res = cohac_jax.train(cfg)                                 # Results: DataFrames + final state
res.tests.groupby("after_episodes")["success"].mean()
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


def train(
    config: ExperimentConfig,
    seeds: tuple[int, ...] | list[int] | None = None,
    out: str | None = None,
    resume: bool = False,
    progress: bool = False,
) -> Results:
    """Run the whole protocol of `config` (for `seeds`, default the config's) in-process.

    With `out`, results and checkpoints are also written there (see `cohac train`)."""
    if seeds is not None:
        config = config.replace(seeds=tuple(seeds))
    r = protocol.run(config, out=out, resume=resume, progress=progress)
    return Results(config, r["tests"], r["train"], r["windows"], r["summary"], r["state"])


def evaluate(result: Results, episodes_per_mode: int = 200, phase: int = 10_000) -> pd.DataFrame:
    """Greedy test episodes of a trained in-process result in every mode: one row per run x mode."""
    if result.state is None:
        raise ValueError("evaluate needs an in-process result (train(...)); a loaded one has no state")
    cfg = result.config
    agent = protocol.build_agent(cfg)
    m = protocol.test_phase(
        agent, cfg.env.modes, cfg.env.n_modes, episodes_per_mode, result.state, protocol.test_keys(cfg, phase)
    )
    m = jax.tree_util.tree_map(np.asarray, m)
    return results.test_rows(m, cfg.seeds, phase, int(cfg.protocol.episodes), chunk=-1)


def load(path: str) -> Results:
    """A results directory written by `cohac train` or `train(..., out=...)`."""
    d = results.load(path)
    return Results(d["config"], d["tests"], d["train"], d["windows"], d["summary"])
