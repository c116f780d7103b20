"""The thesis's experiment protocol: an agent trained on an env with hidden switching modes, tested between blocks.

`config` (`ExperimentConfig`), `agents` (which agents there are and how each is built), `programs` (the compiled
training chunks and test phases), `loop` (the host loop: results, checkpoints, resume), `presets` (one TOML file per
thesis figure), `main_job` (the `cohac run` default), `brax_agents` (Brax's SAC and PPO under the same protocol).
"""

from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.experiment.loop import run

__all__ = ["ExperimentConfig", "ProtocolConfig", "run"]
