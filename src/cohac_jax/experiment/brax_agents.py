"""Brax's own SAC and PPO (`brax.training.agents.sac.train`, `ppo.train`) as flat baselines under our protocol.

Agents `brax_sac` and `brax_ppo` train on `envs.brax_env` (goal in the observation, the dense reward of `hac.ddpg`,
the hidden mode advanced by each env's own episode counter) and are tested with our greedy test phases, so
they write the same `tests.csv` as every other agent.

How the step-counted agents meet the episode-counted protocol (docs/design.md, "Brax baselines"):
- budget: `protocol.episodes * max_actions` env steps (every episode at its full action budget, the most an
  agent of the protocol can use), over `brax.num_envs` envs side by side;
- mode blocks: each env counts its own episodes, and switches after `env.switch_every / num_envs` of them, so
  that one block is `switch_every` episodes summed over the envs, as in the protocol;
- test phases: Brax's `num_evals` splits training into equal epochs; we ask for one after every
  `test_every * max_actions` env steps (`test_every` episodes' worth). Brax's own evaluator runs each phase:
  its `eval_env` is the test-phase env (`PhaseEnv`, `test_episodes_per_mode` envs per mode, one episode each,
  deterministic policy = greedy), and `progress_fn` turns its per-mode metrics into tests.csv rows. Brax's
  initial evaluation (before training) is not recorded: the protocol has no phase there. Each row also
  carries `env_steps`, the step count Brax reports; SAC counts its replay prefill (`sac_min_replay_size`) as
  training steps, which moves its early phases up to that many steps late (the last one is exact).
- seeds: the protocol's; run r trains with Brax's `seed = seeds[r]`, one `train` call per seed.

A run resumes per seed: seeds whose phases are all in tests.csv are kept, an interrupted seed starts over
(Brax's train loops hold their state in memory only).
"""

from __future__ import annotations

import contextlib
import functools
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from cohac_jax.config import ConfigError, EnvConfig, _Base, _fail, _float, _int
from cohac_jax.experiment.config import ProtocolConfig

BRAX_AGENTS = ("brax_sac", "brax_ppo")
BRAX_VERSIONS = ">=0.14, <0.15"  # the range tested, 0.14.2 (pyproject.toml pins the same)


def _ints(obj, name: str) -> None:
    v = getattr(obj, name)
    if isinstance(v, list):
        v = tuple(v)
        object.__setattr__(obj, name, v)
    if not (isinstance(v, tuple) and v and all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in v)):
        _fail(type(obj).__name__, name, v, "a non-empty tuple of positive ints")


@dataclass(frozen=True)
class BraxConfig(_Base):
    """The `[brax]` preset section: hyper-parameters of Brax's SAC and PPO (names as Brax's `train` arguments)."""

    num_envs: int = 32  # envs stepped side by side (both agents)
    learning_rate: float = 3e-4
    discounting: float = 0.98  # HAC's gamma
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    # SAC
    sac_hidden: tuple[int, ...] = (256, 256)  # policy and Q networks
    sac_batch_size: int = 256
    sac_grad_updates_per_step: int = 8  # updates per step of all num_envs envs
    sac_min_replay_size: int = 8192  # prefill before the first update (counted as training steps by Brax)
    sac_max_replay_size: int | None = None  # None: the whole budget
    sac_tau: float = 0.005
    # PPO: env steps per training step = ppo_batch_size * ppo_num_minibatches * ppo_unroll_length
    ppo_policy_hidden: tuple[int, ...] = (32, 32, 32, 32)
    ppo_value_hidden: tuple[int, ...] = (256, 256, 256, 256, 256)
    ppo_unroll_length: int = 25
    ppo_batch_size: int = 80
    ppo_num_minibatches: int = 4
    ppo_num_updates_per_batch: int = 4
    ppo_entropy_cost: float = 1e-3
    ppo_clipping_epsilon: float = 0.2
    ppo_gae_lambda: float = 0.95

    def __post_init__(self) -> None:
        for name in ("sac_hidden", "ppo_policy_hidden", "ppo_value_hidden"):
            _ints(self, name)
        _int(self, "num_envs", 1, 1 << 16)
        _float(self, "learning_rate", 0.0, 1.0, lo_open=True)
        _float(self, "discounting", 0.0, 1.0)
        _float(self, "reward_scaling", 0.0, 1e6, lo_open=True)
        if not isinstance(self.normalize_observations, bool):
            _fail("BraxConfig", "normalize_observations", self.normalize_observations, "True or False")
        _int(self, "sac_batch_size", 1, 1 << 20)
        _int(self, "sac_grad_updates_per_step", 1, 1 << 16)
        _int(self, "sac_min_replay_size", 0)
        if self.sac_max_replay_size is not None:
            _int(self, "sac_max_replay_size", 1)
        _float(self, "sac_tau", 0.0, 1.0, lo_open=True)
        for name in ("ppo_unroll_length", "ppo_batch_size", "ppo_num_minibatches", "ppo_num_updates_per_batch"):
            _int(self, name, 1, 1 << 20)
        _float(self, "ppo_entropy_cost", 0.0, 10.0)
        _float(self, "ppo_clipping_epsilon", 0.0, 10.0, lo_open=True)
        _float(self, "ppo_gae_lambda", 0.0, 1.0)
        if (self.ppo_batch_size * self.ppo_num_minibatches) % self.num_envs:
            _fail(
                "BraxConfig",
                "num_envs",
                self.num_envs,
                f"a divisor of ppo_batch_size * ppo_num_minibatches = {self.ppo_batch_size * self.ppo_num_minibatches}",
            )

    @property
    def ppo_steps_per_training_step(self) -> int:
        return self.ppo_batch_size * self.ppo_num_minibatches * self.ppo_unroll_length


@dataclass(frozen=True)
class BraxExperimentConfig(_Base):
    """One Brax agent on one env under the protocol, for a list of seeds (the brax agents' ExperimentConfig)."""

    agent: str = "brax_sac"
    env: EnvConfig = field(default_factory=EnvConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    brax: BraxConfig = field(default_factory=BraxConfig)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)

    def __post_init__(self) -> None:
        if isinstance(self.seeds, list):
            object.__setattr__(self, "seeds", tuple(self.seeds))
        for name, cls in (("env", EnvConfig), ("protocol", ProtocolConfig), ("brax", BraxConfig)):
            if not isinstance(getattr(self, name), cls):
                _fail("BraxExperimentConfig", name, getattr(self, name), f"a {cls.__name__}")
        if self.agent not in BRAX_AGENTS:
            _fail("BraxExperimentConfig", "agent", self.agent, f"one of {list(BRAX_AGENTS)}")
        s = self.seeds
        ok = isinstance(s, tuple) and s and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in s)
        if not ok:
            _fail("BraxExperimentConfig", "seeds", s, "a non-empty tuple of non-negative ints")
        if len(set(s)) != len(s):
            _fail("BraxExperimentConfig", "seeds", s, "distinct seeds")
        p, b, n = self.protocol, self.brax, self.brax.num_envs
        if p.test_episodes_per_mode < 1:
            _fail("ProtocolConfig", "test_episodes_per_mode", p.test_episodes_per_mode, ">= 1 for a Brax agent")
        if p.episodes % p.test_every:
            _fail("ProtocolConfig", "episodes", p.episodes, f"a multiple of test_every = {p.test_every} (Brax agent)")
        if self.env.n_modes > 1 and self.env.switch_every % n:
            _fail("EnvConfig", "switch_every", self.env.switch_every, f"a multiple of brax.num_envs = {n}")
        if self.env.switch_steps:  # `envs.brax_env` switches between an env's episodes only
            _fail("EnvConfig", "switch_steps", self.env.switch_steps, f"0 for the Brax agent '{self.agent}'")
        if self.env.drift != "off":
            _fail("EnvConfig", "drift", self.env.drift, f"'off' for the Brax agent '{self.agent}'")
        per_test = self.steps_per_test
        if per_test % n:
            _fail("BraxConfig", "num_envs", n, f"a divisor of test_every * max_actions = {per_test}")
        if self.agent == "brax_ppo" and per_test % b.ppo_steps_per_training_step:
            _fail(
                "BraxConfig",
                "ppo_unroll_length",
                b.ppo_unroll_length,
                f"ppo_batch_size * ppo_num_minibatches * ppo_unroll_length = {b.ppo_steps_per_training_step} "
                f"dividing test_every * max_actions = {per_test} (tests at the protocol's points)",
            )
        if self.agent == "brax_sac" and b.sac_min_replay_size >= self.num_timesteps:
            _fail("BraxConfig", "sac_min_replay_size", b.sac_min_replay_size, f"< the budget {self.num_timesteps}")

    # the protocol in env steps
    @property
    def max_actions(self) -> int:
        if self.env.max_actions is not None:
            return self.env.max_actions
        from cohac_jax.envs import make_env

        return make_env(self.env.name).max_actions

    @property
    def steps_per_test(self) -> int:
        return self.protocol.test_every * self.max_actions

    @property
    def num_timesteps(self) -> int:
        return self.protocol.episodes * self.max_actions

    @property
    def n_phases(self) -> int:
        return self.protocol.episodes // self.protocol.test_every

    @property
    def runs(self) -> int:
        return len(self.seeds)

    @property
    def run_seeds(self) -> tuple[int, ...]:
        return self.seeds


# ----------------------------------------------------------------------------------------------
# One seed: Brax's train with our envs and test phases
# ----------------------------------------------------------------------------------------------
def envs_of(cfg: BraxExperimentConfig, seed: int):
    """(training env, test-phase env) of a run."""
    from cohac_jax.envs.brax_env import brax_env

    e, n = cfg.env, cfg.brax.num_envs
    per_env = max(1, e.switch_every // n)  # one block = switch_every episodes summed over the n envs
    episodes_per_env = -(-cfg.num_timesteps // n)  # at most (episodes of one action each)
    blocks = -(-episodes_per_env // per_env) + 1
    kw = dict(max_actions=e.max_actions)
    train_env = brax_env(e.name, e.modes, per_env, e.schedule, seed=seed, n_blocks=blocks, **kw)
    return train_env, brax_env(e.name, e.modes, test=True, **kw)


def _train_fn(cfg: BraxExperimentConfig):
    """Brax's train function with this config's agent arguments bound."""
    b = cfg.brax
    common = dict(
        num_timesteps=cfg.num_timesteps,
        episode_length=cfg.max_actions,
        num_envs=b.num_envs,
        learning_rate=b.learning_rate,
        discounting=b.discounting,
        reward_scaling=b.reward_scaling,
        normalize_observations=b.normalize_observations,
        num_evals=cfg.n_phases + 1,  # + Brax's initial evaluation, not recorded
        num_eval_envs=cfg.env.n_modes * cfg.protocol.test_episodes_per_mode,
        deterministic_eval=True,
        action_repeat=1,
    )
    if cfg.agent == "brax_sac":
        from brax.training.agents.sac import networks as sac_networks
        from brax.training.agents.sac import train as sac

        factory = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=b.sac_hidden)
        return functools.partial(
            sac.train,
            batch_size=b.sac_batch_size,
            grad_updates_per_step=b.sac_grad_updates_per_step,
            min_replay_size=b.sac_min_replay_size,
            max_replay_size=b.sac_max_replay_size,
            tau=b.sac_tau,
            network_factory=factory,
            **common,
        )
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=b.ppo_policy_hidden,
        value_hidden_layer_sizes=b.ppo_value_hidden,
    )
    return functools.partial(
        ppo.train,
        unroll_length=b.ppo_unroll_length,
        batch_size=b.ppo_batch_size,
        num_minibatches=b.ppo_num_minibatches,
        num_updates_per_batch=b.ppo_num_updates_per_batch,
        entropy_cost=b.ppo_entropy_cost,
        clipping_epsilon=b.ppo_clipping_epsilon,
        gae_lambda=b.ppo_gae_lambda,
        network_factory=factory,
        **common,
    )


def phase_rows(cfg: BraxExperimentConfig, run: int, phase: int, env_steps: int, metrics: dict) -> pd.DataFrame:
    """One test phase's Brax evaluator metrics -> tests.csv rows (one per mode), as `results.test_rows` makes.

    Each eval env ran one episode in one mode, n_modes equal blocks: a mode's rate is its metric's mean over
    all eval envs times n_modes."""
    from cohac_jax.results import test_rows

    m = cfg.env.n_modes
    success = np.array([float(metrics[f"eval/episode_success_mode{k}"]) * m for k in range(m)])
    length = np.array([float(metrics[f"eval/episode_steps_mode{k}"]) * m for k in range(m)])
    if not (np.isfinite(success).all() and np.isfinite(length).all()):
        from cohac_jax.experiment.programs import DivergenceError

        raise DivergenceError(f"{cfg.agent} seed {cfg.seeds[run]}: non-finite test metrics in phase {phase}")
    rows = test_rows(
        {"success": success[:, None, None], "length": length[:, None, None]},
        (cfg.seeds[run],),
        phase,
        (phase + 1) * cfg.protocol.test_every,
        run,
    )
    rows["run"] = run
    rows.insert(rows.columns.get_loc("run") + 1, "setting", 0)
    rows["env_steps"] = int(env_steps)
    return rows


def _device_put_replicated(x: Any, devices) -> Any:
    """JAX's documented drop-in for the removed `jax.device_put_replicated`: a leading axis of len(devices),
    sharded over them (docs.jax.dev, migrate_pmap, "drop-in replacements")."""
    import jax
    import jax.numpy as jnp

    mesh = jax.sharding.Mesh(np.asarray(devices), ("replicas",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replicas"))
    return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


@contextlib.contextmanager
def jax_compat():
    """Brax 0.14's SAC and PPO call `jax.device_put_replicated`, which JAX removed in 0.10 (an AttributeError
    since): supply the drop-in for the duration of a Brax call where this JAX lacks it."""
    import jax

    try:
        jax.device_put_replicated  # noqa: B018
        yield
        return
    except AttributeError:
        pass
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def train_seed(cfg: BraxExperimentConfig, run: int, on_phase=None) -> pd.DataFrame:
    """Train run `run` (seed cfg.seeds[run]) with Brax; its tests.csv rows. `on_phase(rows)` after each phase."""
    from cohac_jax.envs.brax_env import training_wrap

    seed = cfg.seeds[run]
    train_env, test_env = envs_of(cfg, seed)
    out: list[pd.DataFrame] = []

    def progress_fn(step: int, metrics: dict) -> None:
        if step == 0:  # Brax's evaluation before training: the protocol has no phase there
            return
        rows = phase_rows(cfg, run, len(out), step, metrics)
        out.append(rows)
        if on_phase is not None:
            on_phase(rows)

    with jax_compat():
        _train_fn(cfg)(
            environment=train_env,
            eval_env=test_env,
            wrap_env_fn=training_wrap,
            seed=seed,
            progress_fn=progress_fn,
        )
    if len(out) != cfg.n_phases:
        raise RuntimeError(f"{cfg.agent} seed {seed}: Brax ran {len(out)} test phases, the protocol has {cfg.n_phases}")
    return pd.concat(out, ignore_index=True)


def run(
    cfg: BraxExperimentConfig,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    **_host: Any,
) -> dict[str, Any]:
    """Every seed of `cfg`, one after another; tables and summary under `out` like `experiment.loop.run`.

    `resume`: keep the seeds that finished (all phases in tests.csv), train the rest. Other keyword arguments of
    `experiment.loop.run` (checkpoint_every, checkpoint, devices) are accepted and do not apply."""
    from cohac_jax.experiment.loop import finish, open_dir, unlock
    from cohac_jax.results import ResultsStore, summarize

    if not isinstance(cfg, BraxExperimentConfig):
        raise ConfigError(f"expected a BraxExperimentConfig, got {type(cfg).__name__}")
    t0 = time.time()
    store, done, lock = ResultsStore(out), set(), None
    if out is not None:
        lock = open_dir(out, cfg, resume)
        if resume:
            store = ResultsStore.load(out)
            tests = store.frame("tests")
            full = cfg.n_phases * cfg.env.n_modes
            counts = tests.groupby("run").size() if len(tests) else pd.Series(dtype=int)
            done = {int(r) for r, c in counts.items() if c == full}
            store.tables["tests"] = [tests[tests["run"].isin(done)]] if len(tests) else []
    try:
        for r, seed in enumerate(cfg.seeds):
            if r in done:
                continue
            t = time.time()

            def on_phase(rows, t=t, seed=seed):
                store.add("tests", rows)
                store.flush()
                if progress:
                    print(
                        f"{cfg.agent} {cfg.env.name}/{cfg.env.modes} seed {seed}: phase {int(rows['phase'].iloc[0])} "
                        f"after {int(rows['env_steps'].iloc[0])} env steps, success per mode "
                        f"{[round(float(x), 3) for x in rows['success']]} ({time.time() - t:.0f} s)",
                        flush=True,
                    )

            train_seed(cfg, r, on_phase)
    finally:
        unlock(lock)
    return finish(cfg, store, summarize(store, cfg.env.n_modes), out, None, t0, 1)
