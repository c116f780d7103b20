"""HAC's static structure (levels, bounds, row budgets), its per-run state and the matmul precision."""

from __future__ import annotations

from dataclasses import dataclass
from functools import wraps
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cohac_jax import replay
from cohac_jax.config import HacConfig
from cohac_jax.envs.base import Env
from cohac_jax.hac.ddpg import ActorCritic, DdpgHyper, LevelNets, Transition

Array = jax.Array
PyTree = Any


# ----------------------------------------------------------------------------------------------
# Static structure
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Level:
    nets: LevelNets
    lo: tuple[float, ...]  # action (or subgoal) bounds
    hi: tuple[float, ...]
    thresholds: tuple[float, ...]  # of this level's goal space
    end_goal_level: bool  # top level: goal space is the end-goal space
    max_rows: int  # attempts one episode can record at this level
    n_modules: int = 1
    context_dim: int = 0  # extra input appended to the state (the onehot agent's true mode)
    goal_input: bool = True  # False: the networks do not see the goal (flat DDPG)
    dense: bool = False  # extrinsic dense reward, no hindsight goals (flat DDPG)


@dataclass(frozen=True)
class Hac:
    env: Env
    cfg: HacConfig
    levels: tuple[Level, ...]

    @property
    def L(self) -> int:
        return len(self.levels)

    def proj(self, i: int, obs: Array) -> Array:
        """State -> level i's goal space."""
        env = self.env
        return env.project_end_goal(obs) if self.levels[i].end_goal_level else env.project_subgoal(obs)

    def goal_dim(self, i: int) -> int:
        return self.env.end_goal_dim if self.levels[i].end_goal_level else self.env.subgoal_dim

    def capacity(self, i: int) -> int:
        return self.cfg.buffer_episodes * self.levels[i].max_rows * self.transitions_per_row(i)

    def transitions_per_row(self, i: int) -> int:
        if self.levels[i].dense:
            return 1
        return 1 + self.cfg.her_goals + (1 if i > 0 else 0)


def build(
    env: Env,
    cfg: HacConfig,
    n_modules: tuple[int, ...] | None = None,
    context_dims: tuple[int, ...] | None = None,
    dense_flat: bool = False,
) -> Hac:
    """The level structure of an L-level agent on `env`.

    `n_modules[i]` actor-critics (and replay rings) at level i; `context_dims[i]` extra inputs at level
    i; `dense_flat` makes the single level of a 1-level agent an extrinsic-reward DDPG without goal input.
    """
    L, H = cfg.levels, cfg.horizon
    n_modules = n_modules or (1,) * L
    context_dims = context_dims or (0,) * L
    if len(n_modules) != L or len(context_dims) != L:
        raise ValueError(f"n_modules {n_modules} / context_dims {context_dims} need {L} entries (one per level)")
    if dense_flat and L != 1:
        raise ValueError(f"dense_flat needs a 1-level agent, got levels={L}")
    levels = []
    for i in range(L):
        box = env.action_space if i == 0 else env.subgoal_space
        top = i == L - 1
        goal_dim = env.end_goal_dim if top else env.subgoal_dim
        nets = LevelNets(
            obs_dim=env.obs_dim + context_dims[i],
            goal_dim=0 if dense_flat else goal_dim,
            action_dim=box.dim,
            half_range=tuple(float(x) for x in box.half_range),
            offset=tuple(float(x) for x in box.center),
            hidden=cfg.hidden,
            q_bound=None if dense_flat else float(H),
            n_critics=2 if cfg.double_q else 1,
            target_networks=cfg.target_networks,
            lr_decay_updates=cfg.lr_decay_updates,
            lr_final=cfg.lr_final,
            layer_norm=cfg.layer_norm,
        )
        thresholds = env.end_goal_thresholds if top else env.subgoal_thresholds
        # a training call of level i makes at most H attempts, and is called at most H^(L-1-i) times
        max_rows = min(env.max_actions, H ** (L - i))
        levels.append(
            Level(
                nets,
                box.low,
                box.high,
                thresholds,
                top,
                max_rows,
                n_modules[i],
                context_dims[i],
                not dense_flat,
                dense_flat,
            )
        )
    return Hac(env, cfg, tuple(levels))


# `hac.matmul_precision = None` per backend, by measurement (docs/performance.md, "Matmul precision"): on the
# CPU the three run at the same speed (XLA's CPU dots compute in float32 whatever is asked); on an H200 true
# float32 is 1.25x slower than tf32, which is JAX's own default there, and bfloat16 gains nothing at these shapes
MATMUL_DEFAULTS = {"cpu": "float32", "gpu": "tf32", "cuda": "tf32", "rocm": "tf32"}
# JAX's names; bfloat16 as the algorithm preset, since JAX's "bfloat16" precision runs as TF32 on NVIDIA GPUs
_JAX_PRECISION = {"float32": "float32", "tf32": "tensorfloat32", "bfloat16": "BF16_BF16_F32"}


def matmul_precision(cfg: HacConfig) -> str:
    """`cfg.matmul_precision` resolved for the default backend."""
    return cfg.matmul_precision or MATMUL_DEFAULTS.get(jax.default_backend(), "float32")


def at_precision(fn):
    """Trace `fn(hac, ...)` with every matmul (acting, updates) at the config's precision."""

    @wraps(fn)
    def traced(hac: Hac, *args, **kwargs):
        with jax.default_matmul_precision(_JAX_PRECISION[matmul_precision(hac.cfg)]):
            return fn(hac, *args, **kwargs)

    return traced


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
# HacConfig fields that are traced per run (a population varies them without recompiling)
HYPER_FIELDS = ("actor_lr", "critic_lr", "gamma", "tau", "noise", "random_action_prob", "subgoal_test_prob")


@struct.dataclass
class HacHyper:
    """One run's numeric HAC hyper-parameters: float32 scalars in the state, not static config."""

    ddpg: DdpgHyper
    noise: Array
    random_action_prob: Array
    subgoal_test_prob: Array

    @classmethod
    def of(cls, cfg: HacConfig) -> HacHyper:
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(
            DdpgHyper.of(cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.tau),
            f(cfg.noise),
            f(cfg.random_action_prob),
            f(cfg.subgoal_test_prob),
        )


@struct.dataclass
class AgentState:
    """Every run's learnable state: per level a module-stacked ActorCritic and replay rings, and the run's
    numeric hyper-parameters."""

    levels: tuple[ActorCritic, ...]
    buffers: tuple[replay.Buffer, ...]
    hp: HacHyper


@struct.dataclass
class TrainState:
    agent: AgentState
    key: Array
    episode: Array  # training episodes done
    tracker: PyTree = None  # context-detector state (None without one)
    env_mode: PyTree = None  # the mode a run's next training episode starts in (switches at steps; else None)
    env_drift: PyTree = None  # drift: each run's (position, steps so far) where its next training episode starts


def init_agent(hac: Hac, key: Array) -> AgentState:
    keys = jax.random.split(key, hac.L)
    levels, buffers = [], []
    for i, (lv, k) in enumerate(zip(hac.levels, keys, strict=True)):
        levels.append(jax.vmap(lv.nets.init)(jax.random.split(k, lv.n_modules)))
        n = lv.nets
        example = Transition(
            obs=jnp.zeros(n.obs_dim),
            action=jnp.zeros(n.action_dim),
            reward=jnp.zeros(()),
            next_obs=jnp.zeros(n.obs_dim),
            goal=jnp.zeros(n.goal_dim),
            terminal=jnp.zeros(()),
        )
        buffers.append(replay.init(example, hac.capacity(i), lv.n_modules))
    return AgentState(tuple(levels), tuple(buffers), HacHyper.of(hac.cfg))


def init_train_state(hac: Hac, key: Array) -> TrainState:
    k1, k2 = jax.random.split(key)
    return TrainState(init_agent(hac, k1), k2, jnp.zeros((), jnp.int32))
