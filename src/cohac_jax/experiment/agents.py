"""Every agent of the thesis, built from the same parts (SPEC section 5).

An agent is static structure: a `Hac` (levels, modules per level, extra inputs) plus a `Wiring`
(where the moduled level's module id comes from). All agents run through the same compiled
episode functions of `hac.episode`; they differ only in these two objects.

| name         | what                                                                              |
| ------------ | --------------------------------------------------------------------------------- |
| cohac        | L-level HAC whose moduled level keeps one actor-critic + ring per detector module |
| hac          | plain L-level HAC, mode-blind                                                     |
| ddpg         | flat, one level, the env's dense extrinsic reward, no goal input                  |
| flat_cohac   | 1-level HAC + detector                                                            |
| oracle       | cohac fed the true mode instead of the detector                                   |
| onehot       | HAC whose moduled level is one actor-critic with a one-hot true mode in its input |
| cohac_buffer | cohac with the persistent-buffer detector (figure 5.13)                           |

Brax's own SAC and PPO (`brax_sac`, `brax_ppo`) are not built from these parts: `experiment.brax_agents` runs them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax

from cohac_jax.config import ConfigError, HacConfig
from cohac_jax.detector.config import THESIS, DetectorConfig
from cohac_jax.detector.cusum import CusumDetector
from cohac_jax.detector.tracker import Detector
from cohac_jax.envs.base import Env
from cohac_jax.hac.episode import Wiring
from cohac_jax.hac.structure import Hac, TrainState, build, init_train_state

AGENTS = ("cohac", "hac", "ddpg", "flat_cohac", "oracle", "onehot", "cohac_buffer")
DETECTOR_AGENTS = ("cohac", "flat_cohac", "cohac_buffer")  # the only agents that build a Detector (`make_agent`)
DETECTORLESS = tuple(a for a in AGENTS if a not in DETECTOR_AGENTS)  # their build ignores the detector section


def canonical(cfg):
    """The experiment config with the sections its agent never reads set to defaults, so that equal runs compare
    equal (fig5_3's hac, with that preset's detector section, is fig5_5's hac). `cohac grid` and `cohac sweep
    --cpu` train each canonical config once; tests/test_grid.py checks the built agents and tables agree."""
    if cfg.agent in DETECTORLESS:
        return cfg.replace(detector=THESIS)  # the defaults these keys were made with, before the action test's
    return cfg


@dataclass(frozen=True)
class Agent:
    name: str
    hac: Hac
    wiring: Wiring

    @property
    def detector(self) -> Detector | None:
        return self.wiring.tracker

    def init(self, key: jax.Array) -> TrainState:
        """One run's initial state (vmap over keys for a batch)."""
        k1, k2 = jax.random.split(key)
        state = init_train_state(self.hac, k1)
        if self.detector is not None:
            state = state.replace(tracker=self.detector.init(k2))
        return state


def check_agent(name: str, levels: int, moduled_level: int, n_modes: int, detector: DetectorConfig) -> None:
    """Host-side validation of an agent choice (before anything compiles)."""
    if name not in AGENTS:
        raise ConfigError(f"agent = {name!r} is invalid: allowed one of {list(AGENTS)}")
    flat = name in ("ddpg", "flat_cohac")
    L = 1 if flat else levels
    if not isinstance(moduled_level, int) or not 0 <= moduled_level < L:
        raise ConfigError(
            f"moduled_level = {moduled_level!r} is invalid: allowed an int in [0, {L - 1}] "
            f"for agent {name!r} with {L} level(s)"
        )
    if name in ("cohac", "flat_cohac", "cohac_buffer") and n_modes > detector.max_modules:
        raise ConfigError(
            f"detector.max_modules = {detector.max_modules} is invalid: allowed >= the env's {n_modes} modes"
        )


def make_agent(
    name: str,
    env: Env,
    hac_cfg: HacConfig,
    detector_cfg: DetectorConfig,
    n_modes: int,
    moduled_level: int = 0,
    value_input: bool = False,
    mixed_test: bool = False,
) -> Agent:
    """The agent `name` on `env` with `n_modes` hidden modes (the oracle and onehot agents see them). With
    `value_input` (a drift) the oracle is one module fed the true drift position as an input instead. With
    `mixed_test` the detector's window test is per-run data (`Detector.mixed_test`)."""
    check_agent(name, hac_cfg.levels, moduled_level, n_modes, detector_cfg)
    if name in ("ddpg", "flat_cohac"):
        # a flat agent's single level gets the whole action budget as its horizon (one call = the episode)
        hac_cfg = hac_cfg.replace(levels=1, horizon=env.max_actions)
    L = hac_cfg.levels
    per_level = lambda value: tuple(value if i == moduled_level else 1 for i in range(L))

    if name == "hac":
        return Agent(name, build(env, hac_cfg), Wiring())
    if name == "ddpg":
        return Agent(name, build(env, hac_cfg, dense_flat=True), Wiring())
    if name == "oracle" and value_input:
        return Agent(
            name,
            build(env, hac_cfg, context_dims=tuple(1 if i == moduled_level else 0 for i in range(L))),
            Wiring(onehot_levels=(moduled_level,), value_input=True, moduled_level=moduled_level, n_modes=n_modes),
        )
    if name == "oracle":
        return Agent(
            name,
            build(env, hac_cfg, n_modules=per_level(n_modes)),
            Wiring(oracle=True, moduled_level=moduled_level, n_modes=n_modes),
        )
    if name == "onehot":
        ctx = tuple(n_modes if i == moduled_level else 0 for i in range(L))
        return Agent(
            name,
            build(env, hac_cfg, context_dims=ctx),
            Wiring(onehot_levels=(moduled_level,), moduled_level=moduled_level, n_modes=n_modes),
        )
    # detector agents: cohac, flat_cohac, cohac_buffer
    if name == "cohac_buffer":
        detector_cfg = detector_cfg.replace(persistent_buffer=True)
    kind = CusumDetector if detector_cfg.kind == "cusum" else Detector
    detector = kind(env.obs_dim, env.action_dim, detector_cfg, env_rows=env.action_response_rows)
    if mixed_test:
        detector = dataclasses.replace(detector, mixed_test=True)
    hac = build(env, hac_cfg, n_modules=per_level(detector_cfg.max_modules))
    return Agent(name, hac, Wiring(tracker=detector, moduled_level=moduled_level, n_modes=n_modes))
