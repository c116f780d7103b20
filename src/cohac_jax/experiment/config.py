"""The experiment's config: `ExperimentConfig` (one agent on one env under the protocol, for a list of seeds) and its
`ProtocolConfig` (how training episodes and test phases interleave), validated on creation.

The first stage of a run (config -> compiled programs in `experiment.programs` -> host loop in `experiment.loop`); the
protocol's choices where SPEC is silent are in `experiment.programs`' docstring.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cohac_jax.config import ConfigError, EnvConfig, HacConfig, _Base, _fail, _int
from cohac_jax.detector import config as detector_config
from cohac_jax.detector import cusum as C
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment.agents import AGENTS, check_agent
from cohac_jax.hac import structure


@dataclass(frozen=True)
class ProtocolConfig(_Base):
    episodes: int = 3000  # training episodes
    test_every: int = 200  # K: training episodes between test phases
    test_episodes_per_mode: int = 200
    test_advances_schedule: bool = False  # do test episodes count towards the mode schedule?
    # how a mode's test episodes execute (`test_phase`): True side by side, False one after another, None
    # (default) side by side on an accelerator only. Speed only: results are the same either way
    test_parallel: bool | None = None
    chunk_episodes: int = 50  # training episodes per compiled call (host granularity only)
    # N training episodes collected side by side by each run's agent (same mode), then N x the updates:
    # 1 is the thesis's sequential protocol; more cuts a run's wall time (the ant) at the same updates per episode
    envs_per_run: int = 1

    def __post_init__(self) -> None:
        _int(self, "episodes", 1)
        _int(self, "test_every", 1)
        _int(self, "test_episodes_per_mode", 0)
        _int(self, "chunk_episodes", 1)
        _int(self, "envs_per_run", 1, 4096)
        n = self.envs_per_run
        for name in ("episodes", "test_every"):  # chunks are rounded down to a multiple of it (`plan`)
            if getattr(self, name) % n:
                _fail("ProtocolConfig", name, getattr(self, name), f"a multiple of envs_per_run = {n}")
        if not isinstance(self.test_advances_schedule, bool):
            _fail("ProtocolConfig", "test_advances_schedule", self.test_advances_schedule, "True or False")
        if self.test_parallel is not None and not isinstance(self.test_parallel, bool):
            _fail("ProtocolConfig", "test_parallel", self.test_parallel, "None, True or False")


# Numeric fields a population may vary across its runs (traced per run, so they share one program)
POPULATION_FIELDS = tuple(f"hac.{f}" for f in structure.HYPER_FIELDS) + tuple(
    f"detector.{f}" for f in detector_config.HYPER_FIELDS
)
# and the cusum detector's (detector.kind = "cusum")
_DETECTOR_TRACED = detector_config.HYPER_FIELDS + tuple(
    f for f in C.HYPER_FIELDS if f not in detector_config.HYPER_FIELDS
)
POPULATION_FIELDS += tuple(f"detector.{f}" for f in _DETECTOR_TRACED[len(detector_config.HYPER_FIELDS) :])
# and the softmax detector's window test with its companions, per run as data (`detector.config.WindowTest`): the
# thesis's test and the action test side by side in one program
TEST_POPULATION_FIELDS = tuple(f"detector.{f}" for f in detector_config.TEST_FIELDS)
POPULATION_FIELDS += TEST_POPULATION_FIELDS


@dataclass(frozen=True)
class ExperimentConfig(_Base):
    """One agent on one env under the protocol, for a list of seeds: everything a run needs.

    `population`: settings of numeric hyper-parameters (each a dict from a `POPULATION_FIELDS` name such as
    "detector.phi" to a value, the rest as in this config). Every setting runs with every seed, all as one
    compiled program: runs = settings x seeds, setting-major. Empty: one setting, this config's values."""

    agent: str = "cohac"
    env: EnvConfig = field(default_factory=EnvConfig)
    hac: HacConfig = field(default_factory=HacConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    moduled_level: int = 0
    population: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.seeds, list):
            object.__setattr__(self, "seeds", tuple(self.seeds))
        if isinstance(self.population, list):
            object.__setattr__(self, "population", tuple(self.population))
        for name, cls in (
            ("env", EnvConfig),
            ("hac", HacConfig),
            ("detector", DetectorConfig),
            ("protocol", ProtocolConfig),
        ):
            if not isinstance(getattr(self, name), cls):
                _fail("ExperimentConfig", name, getattr(self, name), f"a {cls.__name__}")
        if not (
            isinstance(self.seeds, tuple)
            and self.seeds
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in self.seeds)
        ):
            _fail("ExperimentConfig", "seeds", self.seeds, "a non-empty tuple of non-negative ints")
        if len(set(self.seeds)) != len(self.seeds):
            _fail("ExperimentConfig", "seeds", self.seeds, "distinct seeds")
        if self.agent not in AGENTS:
            _fail("ExperimentConfig", "agent", self.agent, f"one of {list(AGENTS)}")
        check_agent(self.agent, self.hac.levels, self.moduled_level, self.env.n_modes, self.detector)
        n, p = self.protocol.envs_per_run, self.protocol
        if self.env.in_episode and n != 1:
            what = "env.switch_steps" if self.env.switch_steps else "env.drift"
            _fail("ProtocolConfig", "envs_per_run", n, f"1 with {what} (a run's mode changes at its steps)")
        if self.env.n_modes > 1 and self.env.switch_every % n:  # one mode: the schedule never switches
            _fail("EnvConfig", "switch_every", self.env.switch_every, f"a multiple of protocol.envs_per_run = {n}")
        if p.test_advances_schedule and (p.test_episodes_per_mode * self.env.n_modes) % n:
            _fail(
                "ProtocolConfig",
                "test_episodes_per_mode",
                p.test_episodes_per_mode,
                f"with test_advances_schedule, test episodes per phase a multiple of envs_per_run = {n}",
            )
        if not isinstance(self.population, tuple):
            _fail("ExperimentConfig", "population", self.population, "a tuple of dicts")
        for k, setting in enumerate(self.population):
            if not isinstance(setting, dict):
                _fail("ExperimentConfig", f"population[{k}]", setting, f"a dict over {list(POPULATION_FIELDS)}")
            for name in setting:
                if name not in POPULATION_FIELDS:
                    _fail(
                        "ExperimentConfig",
                        f"population[{k}]",
                        name,
                        f"keys among {list(POPULATION_FIELDS)} (shape-changing fields need separate programs)",
                    )
            names = sorted(set(setting) & set(TEST_POPULATION_FIELDS))
            if names and (self.agent not in ("cohac", "flat_cohac") or not self.detector.action_combines):
                _fail(
                    "ExperimentConfig",
                    f"population[{k}]",
                    names,
                    "the window test's fields only for cohac or flat_cohac with the softmax detector and no "
                    "persistent_buffer",
                )
            try:
                self.setting_config(k)  # validates every value's range
            except ConfigError as e:
                raise ConfigError(f"ExperimentConfig.population[{k}]: {e}") from None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExperimentConfig:
        """The config of a `to_dict()` (a results directory's config.json), validated again."""
        sections = {"env": EnvConfig, "hac": HacConfig, "detector": DetectorConfig, "protocol": ProtocolConfig}
        conv = lambda sec: {k: tuple(v) if isinstance(v, list) else v for k, v in sec.items()}
        return cls(
            agent=d["agent"],
            **{name: c(**conv(d[name])) for name, c in sections.items()},
            seeds=tuple(d["seeds"]),
            moduled_level=d.get("moduled_level", 0),
            population=tuple(d.get("population", ())),
        )

    @property
    def n_settings(self) -> int:
        return max(1, len(self.population))

    @property
    def runs(self) -> int:
        return self.n_settings * len(self.seeds)

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The seed of every run (settings x seeds, setting-major)."""
        return tuple(self.seeds) * self.n_settings

    @property
    def run_settings(self) -> tuple[int, ...]:
        """The population setting of every run."""
        return tuple(k for k in range(self.n_settings) for _ in self.seeds)

    @property
    def mixed_test(self) -> bool:
        """Whether the population sets the detector's window test (`TEST_POPULATION_FIELDS`): then every run carries
        its own test as data (`Detector.mixed_test`), and the thesis's test and the action test share one program."""
        return any(n in TEST_POPULATION_FIELDS for setting in self.population for n in setting)

    def setting_config(self, k: int) -> ExperimentConfig:
        """This config with population setting k's values (and no population)."""
        setting = self.population[k] if self.population else {}
        hac = self.hac.replace(**{n[4:]: v for n, v in setting.items() if n.startswith("hac.")})
        det = self.detector.replace(**{n[9:]: v for n, v in setting.items() if n.startswith("detector.")})
        return dataclasses.replace(self, hac=hac, detector=det, population=())

    def static_config(self) -> ExperimentConfig:
        """The shape-determining part: traced fields set to their defaults and no seeds or population, so
        configs that differ only in traced values share one compiled program."""
        hac0, det0 = HacConfig(), DetectorConfig()
        traced = _DETECTOR_TRACED + (detector_config.TEST_FIELDS if self.mixed_test else ())
        return dataclasses.replace(
            self,
            hac=self.hac.replace(**{f: getattr(hac0, f) for f in structure.HYPER_FIELDS}),
            detector=self.detector.replace(**{f: getattr(det0, f) for f in traced}),
            population=(),
        )
