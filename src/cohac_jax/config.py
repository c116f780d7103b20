"""Frozen, validated configuration dataclasses.

Every field is checked on creation; an error names the field, the value and what is allowed, and
is raised on the host before anything is compiled.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

MATMUL_PRECISIONS = ("float32", "tf32", "bfloat16")
LAYER_NORMS = ("off", "critic", "both")


class ConfigError(ValueError):
    """A config field out of range (a ValueError, so callers may catch either)."""


def _fail(cls: str, name: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"{cls}.{name} = {value!r} is invalid: allowed {allowed}")


def _int(obj, name: str, lo: int, hi: int | None = None) -> None:
    v = getattr(obj, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
        _fail(type(obj).__name__, name, v, f"an int in [{lo}, {hi if hi is not None else 'inf'}]")


def _float(obj, name: str, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> None:
    v = getattr(obj, name)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool)
    ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        lb, rb = "(" if lo_open else "[", ")" if hi_open else "]"
        _fail(type(obj).__name__, name, v, f"a number in {lb}{lo}, {hi}{rb}")


def _choice(obj, name: str, allowed: tuple[str, ...]) -> None:
    v = getattr(obj, name)
    if v not in allowed:
        _fail(type(obj).__name__, name, v, f"one of {list(allowed)}")


class _Base:
    def replace(self, **changes: Any):
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EnvConfig(_Base):
    """Which env, which modes, and how they switch.

    The modes are a named mode set (`modes`) or a user's table (`mode_table`: parameter -> one entry per
    mode, `envs/mode_table.py`); with a table, `modes` is "custom". Giving one replaces the other in
    `replace`; giving both (other than `modes="custom"`) is an error."""

    name: str = "pendulum"  # pendulum | ant_reacher
    modes: str | None = None  # a named mode set (pendulum: stationary, torque_sign, mass); None: torque_sign
    max_actions: int | None = None  # primitive-action budget per episode (None: the env's own, 1000)
    switch_every: int = 200  # training episodes between mode switches
    schedule: str = "cyclic"  # cyclic | random
    # > 0: the mode switches at primitive training steps instead, each step with probability 1 / switch_steps (a mean
    # interval of switch_steps steps, so some episodes hold a switch and some none), in the order `schedule`; an
    # episode starts in the mode the run's last one ended in, and `switch_every` is then unused. Test episodes keep
    # one mode each. 0: switches between episodes only (`switch_every`).
    switch_steps: int = 0
    # "linear" | "random_walk": the physics drift through the table's modes instead of switching: a position p in
    # [0, n_modes - 1] moves at every primitive training step and the parameters are interpolated between modes
    # floor(p) and ceil(p). linear: back and forth, `drift_steps` steps from the first mode to the last; random_walk:
    # a walk reflected at the ends whose spread after `drift_steps` steps is the whole range. The modes are the test
    # points and the reported "true mode" is the nearest one. "off": no drift (`drift_steps` then 0).
    drift: str = "off"
    drift_steps: int = 0
    mode_table: dict[str, tuple] | None = None  # e.g. {"length": (0.5, 1.0)}; None: the named set `modes`
    # how the ant is simulated (`envs/ant_reacher.py`): "thesis" (HAC's model: RK4, MuJoCo's default solver, every
    # geom colliding) or "fast" (the same task, cheaper simulation settings; docs/results/ant_fidelity.md)
    physics: str = "thesis"

    def __post_init__(self) -> None:
        from cohac_jax.envs import ENV_NAMES, PHYSICS
        from cohac_jax.envs.mode_table import CUSTOM, NAMED, ModeTableError, resolve
        from cohac_jax.envs.modes import SCHEDULES

        _choice(self, "name", ENV_NAMES)
        _choice(self, "physics", tuple(dict.fromkeys(p for ps in PHYSICS.values() for p in ps)))
        if self.physics not in PHYSICS[self.name]:
            _fail("EnvConfig", "physics", self.physics, f"one of {list(PHYSICS[self.name])} for env '{self.name}'")
        if self.mode_table is None:
            if self.modes is None:
                object.__setattr__(self, "modes", "torque_sign")
            _choice(self, "modes", tuple(NAMED[self.name]))
        elif self.modes not in (None, CUSTOM):
            _fail(
                "EnvConfig",
                "modes",
                self.modes,
                f"'{CUSTOM}' or unset when mode_table is given (a named set is a table of its own)",
            )
        else:
            object.__setattr__(self, "modes", CUSTOM)
        try:
            table = resolve(self.name, self.mode_table, self.modes)
        except ModeTableError as e:
            raise ConfigError(str(e)) from None
        object.__setattr__(self, "_table", table)
        if self.mode_table is not None:  # stored as given (tuples), JSON-ready through to_dict
            object.__setattr__(self, "mode_table", {k: _tuples(v) for k, v in self.mode_table.items()})
        if self.max_actions is not None:
            _int(self, "max_actions", 1, 100_000)
        _int(self, "switch_every", 1)
        _choice(self, "schedule", SCHEDULES)
        if type(self.switch_steps) is not int or self.switch_steps != 0:
            _int(self, "switch_steps", 2, 100_000_000)  # 1 would switch at every step
            if table.n_modes < 2:
                _fail("EnvConfig", "switch_steps", self.switch_steps, f"0 with one mode (modes = '{self.modes}')")
        self._check_drift(table)

    def _check_drift(self, table) -> None:
        from cohac_jax.envs.mode_table import PARAMS
        from cohac_jax.envs.modes import DRIFTS

        _choice(self, "drift", ("off", *DRIFTS))
        if self.drift == "off":
            if type(self.drift_steps) is not int or self.drift_steps != 0:
                _fail("EnvConfig", "drift_steps", self.drift_steps, "0 without a drift (drift = 'off')")
            return
        _int(self, "drift_steps", 2, 100_000_000)
        if self.name != "pendulum":  # the ant's parameters are MJX model fields, not interpolated here
            _fail("EnvConfig", "drift", self.drift, f"'off' for env '{self.name}' (drift is the pendulum's)")
        if table.n_modes < 2:
            _fail("EnvConfig", "drift", self.drift, "'off' with one mode: drift moves between the table's modes")
        if self.switch_steps:
            _fail("EnvConfig", "switch_steps", self.switch_steps, "0 with a drift (one in-episode process at a time)")
        for k, vals in table.columns:
            if PARAMS[self.name][k].sign and len(set(vals)) > 1:  # halfway between -1 and 1 is no torque at all
                _fail("EnvConfig", "drift", self.drift, f"'off' with '{k}' varying across modes (a sign cannot drift)")

    @property
    def in_episode(self) -> bool:
        """Whether the mode changes at primitive steps (`switch_steps` or `drift`), not between episodes."""
        return bool(self.switch_steps) or self.drift != "off"

    @property
    def table(self):
        """The validated `ModeTable` (hashable: the compiled programs' static key for the modes)."""
        return self._table

    @property
    def n_modes(self) -> int:
        return self._table.n_modes

    def replace(self, **changes: Any) -> EnvConfig:
        """A copy with some fields changed; a new `mode_table` replaces the named set and a new `modes` the table."""
        if "mode_table" in changes and "modes" not in changes:
            changes["modes"] = None
        elif "modes" in changes and "mode_table" not in changes:
            changes["mode_table"] = None
        return dataclasses.replace(self, **changes)


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, (list, tuple)) else v


@dataclass(frozen=True)
class HacConfig(_Base):
    """Hierarchical Actor-Critic (SPEC section 3). Defaults are the pendulum's; see `for_env`."""

    levels: int = 3
    horizon: int = 10  # H: attempts per level call
    hidden: tuple[int, ...] = (128, 128, 128)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.98
    target_networks: bool = False
    tau: float = 0.05
    double_q: bool = False  # clipped double Q (thesis future work)
    subgoal_test_prob: float = 0.3  # lambda
    random_action_prob: float = 0.2
    noise: float = 0.1  # Gaussian exploration std as a fraction of each half-range
    her_goals: int = 3  # hindsight goals per attempt sequence: (n - 1) random + the last
    batch_size: int = 1024
    updates_per_episode: int = 40
    buffer_episodes: int = 200  # ring capacity per level = this many episodes' worth of its max transitions
    pretrain_episodes: int = 0  # episodes without updates at the start (ant: 25)
    # matmul precision of the networks (acting and updates): float32 | tf32 | bfloat16; None: the backend's
    # measured default (`hac.structure.MATMUL_DEFAULTS`, docs/performance.md)
    matmul_precision: str | None = None
    steps_per_iteration: int = 1  # primitive steps per iteration of the episode's loop (amortises its predicate)
    # learning rates decay linearly, by each module's own update count, to lr_final x their value over this many
    # updates, then stay there (0: constant rates, as in HAC)
    lr_decay_updates: int = 0
    lr_final: float = 0.1
    # LayerNorm before each hidden ReLU: "off" (HAC), "critic" (the critics only) or "both" (actors too)
    layer_norm: str = "off"

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        _int(self, "levels", 1, 6)
        _int(self, "horizon", 1, 1000)
        if not (isinstance(self.hidden, tuple) and all(isinstance(h, int) and h > 0 for h in self.hidden)):
            _fail("HacConfig", "hidden", self.hidden, "a tuple of positive ints")
        _float(self, "actor_lr", 0.0, 1.0, lo_open=True)
        _float(self, "critic_lr", 0.0, 1.0, lo_open=True)
        _float(self, "gamma", 0.0, 1.0)
        _float(self, "tau", 0.0, 1.0, lo_open=True)
        _float(self, "subgoal_test_prob", 0.0, 1.0)
        _float(self, "random_action_prob", 0.0, 1.0)
        _float(self, "noise", 0.0, 10.0)
        _int(self, "her_goals", 1, 100)
        _int(self, "batch_size", 1, 1 << 20)
        _int(self, "updates_per_episode", 0, 100_000)
        _int(self, "buffer_episodes", 1, 100_000)
        _int(self, "pretrain_episodes", 0)
        if self.matmul_precision is not None:
            _choice(self, "matmul_precision", MATMUL_PRECISIONS)
        _int(self, "steps_per_iteration", 1, 64)
        _int(self, "lr_decay_updates", 0)
        _float(self, "lr_final", 0.0, 1.0)
        _choice(self, "layer_norm", LAYER_NORMS)
        for name in ("target_networks", "double_q"):
            if not isinstance(getattr(self, name), bool):
                _fail("HacConfig", name, getattr(self, name), "True or False")

    @staticmethod
    def for_env(env: str, **overrides: Any) -> HacConfig:
        """SPEC defaults per env (pendulum / ant), then overrides."""
        base = {
            "pendulum": {},
            "ant_reacher": dict(random_action_prob=0.3, noise=0.2, her_goals=2, pretrain_episodes=25),
        }
        if env not in base:
            raise ConfigError(f"HacConfig.for_env: unknown env '{env}'; allowed: {list(base)}")
        return HacConfig(**{**base[env], **overrides})


@dataclass(frozen=True)
class TrainConfig(_Base):
    """One training run of HAC on an env: what `hac.episode.train` needs."""

    env: EnvConfig = field(default_factory=EnvConfig)
    hac: HacConfig = field(default_factory=HacConfig)
    episodes: int = 1000

    def __post_init__(self) -> None:
        if not isinstance(self.env, EnvConfig):
            _fail("TrainConfig", "env", self.env, "an EnvConfig")
        if not isinstance(self.hac, HacConfig):
            _fail("TrainConfig", "hac", self.hac, "a HacConfig")
        _int(self, "episodes", 1)
