"""The thesis's experiment protocol (SPEC section 6) as compiled chunks driven by a host loop.

Training episodes are interleaved with test phases: every `test_every` training episodes, a phase
of `test_episodes_per_mode` greedy episodes in each mode (mode 0's block first, then mode 1, ...).
The compiled programs are `train_chunk` (some training episodes of every run) and `test_phase` (one
whole test phase); the host only slices the protocol into these chunks, for progress, results and
checkpoints. Every random draw comes from state carried inside the programs (training) or from
(seed, phase) (tests), so how the protocol is sliced never changes a result.

Choices (SPEC left them open):
- `test_every` defaults to 200: one test phase after every mode block, so each phase measures the
  agent right after a block in one mode (forgetting of the other mode shows directly).
- Test episodes do not advance the mode schedule by default (`test_advances_schedule=False`): the
  schedule counts training episodes only, so training sees exactly 200 episodes per block.
- The detector scores and switches during test episodes (the agent needs a module to act) but does
  not learn; each test phase starts from the detector state of training and its changes are
  discarded, so tests never perturb training.

The stages: the config (`ExperimentConfig`, `ProtocolConfig`) is in `experiment.config`, the compiled programs and
their inputs are here, the host loop (`run`) is in `experiment.loop`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.config import ConfigError
from cohac_jax.detector import config as detector_config
from cohac_jax.detector import cusum as C
from cohac_jax.envs import make_env
from cohac_jax.envs.base import mode_params
from cohac_jax.envs.mode_table import ModeTable
from cohac_jax.envs.modes import mode_schedule
from cohac_jax.experiment.agents import Agent, make_agent
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig
from cohac_jax.hac import structure
from cohac_jax.hac.acting import StepSwitch
from cohac_jax.hac.episode import test_episode, train_episode
from cohac_jax.hac.structure import TrainState

PyTree = Any


# ----------------------------------------------------------------------------------------------
# The plan: which chunk comes when
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Chunk:
    kind: str  # "train" | "test"
    start: int  # first training episode (train) / training episodes done before it (test)
    n: int  # training episodes (train) / phase index (test)


def plan(p: ProtocolConfig) -> list[Chunk]:
    """Training chunks of at most `chunk_episodes`, cut at every test phase; a test phase after every
    `test_every` training episodes (and none before training starts)."""
    out, e, phase = [], 0, 0
    N = p.envs_per_run
    chunk = max(N, p.chunk_episodes - p.chunk_episodes % N)  # whole steps of N episodes
    while e < p.episodes:
        nxt = min(p.episodes, (e // p.test_every + 1) * p.test_every)
        while e < nxt:
            n = min(chunk, nxt - e)
            out.append(Chunk("train", e, n))
            e += n
        if e % p.test_every == 0 and p.test_episodes_per_mode > 0:
            out.append(Chunk("test", e, phase))
            phase += 1
    return out


def training_modes(cfg: ExperimentConfig) -> np.ndarray:
    """(runs, episodes) mode of every training episode of every run."""
    p, e = cfg.protocol, cfg.env
    m = e.n_modes
    n_test = p.test_episodes_per_mode * m
    # with test_advances_schedule, training episode j sits at global index j + n_test * (tests before it)
    offsets = np.arange(p.episodes) + (
        n_test * (np.arange(p.episodes) // p.test_every) if p.test_advances_schedule else 0
    )
    total = int(offsets[-1]) + 1
    out = []
    for seed in cfg.run_seeds:
        sched = np.asarray(mode_schedule(jax.random.PRNGKey(seed + 7919), total, e.switch_every, m, e.schedule))
        out.append(sched[offsets])
    return np.stack(out).astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Compiled programs
# ----------------------------------------------------------------------------------------------
def _params(agent: Agent, mode_set: str | ModeTable, modes: jax.Array) -> PyTree:
    table = agent.hac.env.mode_table(mode_set)
    return jax.vmap(lambda m: mode_params(table, m))(modes)


@partial(jax.jit, static_argnums=(0, 1, 2), donate_argnums=(3,))
def train_chunk(agent: Agent, mode_set: str | ModeTable, n_envs: int, state: TrainState, modes: jax.Array):
    """Training episodes of every run: `modes` (runs, n) is each episode's mode of `mode_set` (a named set or a
    `ModeTable`: `EnvConfig.table`). Metrics (n, runs, ...).

    `n_envs` episodes at a time per run (n a multiple of it; each group of n_envs shares one mode)."""

    def body(s, m):
        return train_episode(agent.hac, agent.wiring, s, _params(agent, mode_set, m), m, n_envs)

    state, m = jax.lax.scan(body, state, modes[:, ::n_envs].T)
    if n_envs > 1:  # (steps, runs, n_envs, ...) -> (episodes, runs, ...)
        m = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 2, 1).reshape(-1, *x.shape[1:2], *x.shape[3:]), m)
    return state, m


@partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def test_phase(
    agent: Agent,
    mode_set: str | ModeTable,
    n_modes: int,
    per_mode: int,
    parallel: bool,
    state: TrainState,
    keys: jax.Array,
):
    """One test phase: `per_mode` greedy episodes in each mode, for every run. `keys` (runs, 2).

    With a detector, a mode's first test episode starts from the detector state that training (or the
    previous mode's first episode) left, and every other episode of the mode starts from the state that the
    first one ends with: so the episodes after the first are independent, and `parallel` (run them side by
    side, a vmap; else a scan) changes only speed, never a result. Side by side is faster on a GPU; on a CPU
    the batched while loop costs more per step than it saves.

    Returns metrics with leaves (n_modes, per_mode, runs, ...). The state is not changed."""
    has_tracker = agent.detector is not None

    def one_mode(tracker, m):
        modes = jnp.full((keys.shape[0],), m, jnp.int32)
        params = _params(agent, mode_set, modes)

        def episode(tr, j):
            ks = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, m), j))(keys)
            return test_episode(agent.hac, agent.wiring, state.agent, tr, params, ks, modes)

        first = 1 if has_tracker else 0
        if first:
            tracker, lead = episode(tracker, 0)
        js = jnp.arange(first, per_mode)
        if parallel:
            rest = jax.vmap(lambda j: episode(tracker, j)[1])(js)
        else:
            rest = jax.lax.scan(lambda c, j: (c, episode(tracker, j)[1]), None, js)[1]
        if first:
            rest = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), lead, rest)
        return tracker, rest

    return jax.lax.scan(one_mode, state.tracker, jnp.arange(n_modes))[1]


def parallel_tests(p: ProtocolConfig) -> bool:
    """`test_parallel` resolved: None means side by side on an accelerator, one after another on a CPU."""
    return jax.default_backend() != "cpu" if p.test_parallel is None else p.test_parallel


# ----------------------------------------------------------------------------------------------
# What the programs take: the agent, every run's state, the runs mesh, test keys; one chunk run
# ----------------------------------------------------------------------------------------------
def build_agent(cfg: ExperimentConfig) -> Agent:
    """The static agent (the compiled programs' key): built from `cfg.static_config()`, so the traced
    hyper-parameters never reach it and changing them never recompiles."""
    s = cfg.static_config()
    env = make_env(s.env.name, s.env.max_actions, s.env.physics)
    drifts = s.env.drift != "off"
    agent = make_agent(
        s.agent, env, s.hac, s.detector, s.env.n_modes, s.moduled_level, value_input=drifts, mixed_test=cfg.mixed_test
    )
    if s.env.in_episode:  # the mode switches or drifts at primitive training steps
        switch = StepSwitch(
            s.env.table, s.env.n_modes, s.env.switch_steps, s.env.schedule, s.env.drift, s.env.drift_steps
        )
        agent = dataclasses.replace(agent, wiring=dataclasses.replace(agent.wiring, switch=switch))
    return agent


def run_hypers(cfg: ExperimentConfig) -> tuple[structure.HacHyper, detector_config.DetectorHyper | C.CusumHyper]:
    """Every run's traced hyper-parameters, stacked over runs."""
    stack = lambda *xs: jax.tree_util.tree_map(lambda *v: jnp.stack(v), *xs)
    settings = [cfg.setting_config(k) for k in range(cfg.n_settings)]
    hac = [structure.HacHyper.of(settings[k].hac) for k in cfg.run_settings]
    hyper = C.CusumHyper.of if cfg.detector.kind == "cusum" else detector_config.DetectorHyper.of
    dets = [hyper(settings[k].detector) for k in cfg.run_settings]
    return stack(*hac), stack(*dets)


def run_tests(agent: Agent, cfg: ExperimentConfig) -> detector_config.WindowTest | None:
    """Every run's window test, stacked over runs, where the detector carries it as data (`Detector.mixed_test`)."""
    det = agent.wiring.tracker
    if not getattr(det, "mixed_test", False):
        return None
    settings = [cfg.setting_config(k).detector for k in range(cfg.n_settings)]
    tests = [detector_config.WindowTest.of(settings[k], det.env_rows, det.obs_dim) for k in cfg.run_settings]
    return jax.tree_util.tree_map(lambda *v: jnp.stack(v), *tests)


def init_state(agent: Agent, cfg: ExperimentConfig) -> TrainState:
    """Every run's initial state: networks from its seed, hyper-parameters (and a mixed population's window tests)
    from its setting."""
    hac_hp, det_hp = run_hypers(cfg)
    state = _init_runs(agent, jnp.asarray(cfg.run_seeds), hac_hp, det_hp, run_tests(agent, cfg))
    if agent.wiring.switch is not None and agent.wiring.switch.drifts:  # a drift starts at the first mode
        runs = len(cfg.run_seeds)
        state = state.replace(
            env_mode=jnp.zeros((runs,), jnp.int32),
            env_drift=(jnp.zeros((runs,), jnp.float32), jnp.zeros((runs,), jnp.int32)),
        )
    elif agent.wiring.switch is not None:  # switches at steps: the first episode's mode, then wherever a run is
        state = state.replace(env_mode=jnp.asarray(training_modes(cfg)[:, 0], jnp.int32))
    return state


# jit (compiled once per agent and run count): every leaf gets its own buffer (eager vmap can alias equal
# leaves, which donation rejects)
@partial(jax.jit, static_argnums=(0,))
def _init_runs(
    agent: Agent, seeds: jax.Array, hac_hp: structure.HacHyper, det_hp: PyTree, det_test: PyTree = None
) -> TrainState:
    def one(seed, hac_hp, det_hp, det_test):
        state = agent.init(jax.random.PRNGKey(seed))
        state = state.replace(agent=state.agent.replace(hp=hac_hp))
        if state.tracker is not None:
            state = state.replace(tracker=state.tracker.replace(hp=det_hp))
        if det_test is not None:
            state = state.replace(tracker=state.tracker.replace(test=det_test))
        return state

    return jax.vmap(one)(seeds, hac_hp, det_hp, det_test)


def runs_sharding(runs: int, devices: int | None = None) -> jax.sharding.NamedSharding | None:
    """A 1-D mesh over the runs axis of every batched array: each device holds runs / d runs.

    `devices`: how many local devices to use (None: all). Uses the largest d <= that number that divides
    `runs` (runs are never padded); None when that is 1 (plain single-device arrays)."""
    local = jax.local_devices()
    n = len(local) if devices is None else devices
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= len(local):
        raise ConfigError(f"devices = {devices!r} is invalid: allowed an int in [1, {len(local)}] (local devices)")
    d = max(k for k in range(1, n + 1) if runs % k == 0)
    if d == 1:
        return None
    mesh = jax.sharding.Mesh(np.asarray(local[:d]), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def shard(tree: PyTree, sharding: jax.sharding.NamedSharding | None) -> PyTree:
    """Place every leaf's leading (runs) axis on the mesh; without one, commit it to the first local device.
    Committing matters: a state restored from a checkpoint is committed, a fresh one from `init_state` is not,
    and jit compiles a second executable for the same shapes when that differs (an in-process resume paid
    every program twice)."""
    return jax.device_put(tree, jax.local_devices()[0] if sharding is None else sharding)


def test_keys(cfg: ExperimentConfig, phase: int) -> jax.Array:
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s + 104729), phase))(jnp.asarray(cfg.run_seeds))


def run_chunk(
    agent: Agent,
    cfg: ExperimentConfig,
    state: TrainState,
    chunk: Chunk,
    modes: np.ndarray,
    sharding: jax.sharding.NamedSharding | None = None,
):
    """Run one chunk; returns (state, host-side numpy metrics). With `sharding`, inputs are placed on the
    runs mesh like the state, and the compiled program runs on every device of it."""
    if chunk.kind == "train":
        chunk_modes = shard(jnp.asarray(modes[:, chunk.start : chunk.start + chunk.n]), sharding)
        state, m = train_chunk(agent, cfg.env.table, cfg.protocol.envs_per_run, state, chunk_modes)
    else:
        p = cfg.protocol
        keys = shard(test_keys(cfg, chunk.n), sharding)
        m = test_phase(agent, cfg.env.table, cfg.env.n_modes, p.test_episodes_per_mode, parallel_tests(p), state, keys)
    return state, jax.tree_util.tree_map(np.asarray, jax.device_get(m))


def check(cfg: ExperimentConfig) -> None:
    """Everything that can be checked before compiling."""
    if not isinstance(cfg, ExperimentConfig):
        raise ConfigError(f"expected an ExperimentConfig, got {type(cfg).__name__}")


class DivergenceError(FloatingPointError):
    """A loss, Q value or detector score became NaN or inf."""


def check_finite(m: dict, chunk: Chunk, seeds: tuple[int, ...]) -> None:
    """Raise DivergenceError naming the run, the episode and the quantity of the first non-finite metric."""
    for name, v in sorted(m.items()):
        if isinstance(v, dict):
            check_finite({f"{name}.{k}": x for k, x in v.items()}, chunk, seeds)
            continue
        v = np.asarray(v)
        if not np.issubdtype(v.dtype, np.floating) or np.isfinite(v).all():
            continue
        bad = np.argwhere(~np.isfinite(v))[0]
        if chunk.kind == "train":  # leaves (episodes, runs, ...)
            where = f"training episode {chunk.start + int(bad[0])}"
            run = int(bad[1])
        else:  # leaves (modes, episodes, runs, ...)
            where = f"test phase {chunk.n} (mode {int(bad[0])}, episode {int(bad[1])})"
            run = int(bad[2])
        raise DivergenceError(
            f"{name} is not finite ({v[tuple(bad)]}) in run {run} (seed {seeds[run]}), {where}; "
            "the results and checkpoint written before this chunk are intact"
        )
