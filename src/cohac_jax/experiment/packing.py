"""Several agents' configs as one compiled program: a population whose settings are the configs.

Two configs share a program when they differ only in what a population traces per run (`POPULATION_FIELDS`:
the numeric hyper-parameters and, for the softmax detector, the window test with its companions) and train the
same seeds. `pack` builds that population; `api.Results.setting(k)` (or `results.of_setting`) gives config k's
tables back, equal to what it trains alone (`tests/test_api.py`).
"""

from __future__ import annotations

import json
from typing import Any

from cohac_jax.config import ConfigError
from cohac_jax.experiment.config import POPULATION_FIELDS, TEST_POPULATION_FIELDS, ExperimentConfig


def traced_values(cfg: ExperimentConfig) -> dict[str, Any]:
    """`cfg`'s values of every field a population may trace for it (the window test's only where it can be data)."""
    if cfg.population:
        raise ConfigError(f"packing: a config with a population ({len(cfg.population)} settings) cannot be packed")
    tests = cfg.agent in ("cohac", "flat_cohac") and cfg.detector.action_combines
    names = [n for n in POPULATION_FIELDS if tests or n not in TEST_POPULATION_FIELDS]
    return {n: getattr(getattr(cfg, n.split(".")[0]), n.split(".")[1]) for n in names}


def program_key(cfg: ExperimentConfig) -> str:
    """Equal for configs that `pack` can put in one program: the shape-determining part and the seeds."""
    static = cfg.replace(population=(traced_values(cfg),)).static_config()
    return json.dumps(static.to_dict(), sort_keys=True, default=list)


def pack(configs: list[ExperimentConfig]) -> ExperimentConfig:
    """One config whose population setting k is `configs[k]` (every setting with the common seeds, setting-major).
    Raises ConfigError naming the first config that cannot share the first one's program."""
    if not configs:
        raise ConfigError("packing: no configs")
    key = program_key(configs[0])
    for k, c in enumerate(configs[1:], 1):
        if program_key(c) != key:
            a, b = json.loads(key), json.loads(program_key(c))
            diff = sorted(_diff(a, b))
            raise ConfigError(f"packing: config {k} differs from config 0 in shape-changing fields {diff}")
    return configs[0].replace(population=tuple(traced_values(c) for c in configs))


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for name in sorted(set(a) | set(b)):
        x, y = a.get(name), b.get(name)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _diff(x, y, f"{prefix}{name}.")
        elif x != y:
            out.append(f"{prefix}{name}")
    return out
