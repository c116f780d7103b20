"""cohac-jax: Contextual Hierarchical Actor-Critic (CoHAC) and its baselines, in JAX.

Public API: `Config` (= ExperimentConfig) and its parts, `presets`, `train`, `evaluate`, `load`, and
`search` (Optuna hyper-parameter search over populations; the module is `cohac_jax.tune.study`,
the package attribute is the function, imported at its first use: training needs no Optuna).
"""

from cohac_jax import xla_flags

xla_flags.apply()  # before any JAX backend starts (GPU runs reproducible across processes)

from cohac_jax.api import Results, evaluate, load, load_trained, train  # noqa: E402
from cohac_jax.config import ConfigError, EnvConfig, HacConfig  # noqa: E402
from cohac_jax.detector.config import DetectorConfig  # noqa: E402
from cohac_jax.experiment import presets  # noqa: E402
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig  # noqa: E402

Config = ExperimentConfig


def __getattr__(name: str):
    # `search` imports Optuna; a machine that only trains (a GPU image without Optuna) never loads it
    if name == "search":
        from cohac_jax.tune.study import search

        return search
    raise AttributeError(f"module 'cohac_jax' has no attribute {name!r}")


__version__ = "0.1.0"
__all__ = [
    "Config",
    "ConfigError",
    "DetectorConfig",
    "EnvConfig",
    "ExperimentConfig",
    "HacConfig",
    "ProtocolConfig",
    "Results",
    "evaluate",
    "load",
    "load_trained",
    "presets",
    "search",
    "train",
]
