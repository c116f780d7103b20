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
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.agents import AGENTS, Agent, check_agent, make_agent
from cohac_jax.config import ConfigError, EnvConfig, HacConfig, _Base, _fail, _int
from cohac_jax.detector import DetectorConfig
from cohac_jax.envs import make_env, mode_params, mode_schedule
from cohac_jax.hac import TrainState, test_episode, train_episode

PyTree = Any


@dataclass(frozen=True)
class ProtocolConfig(_Base):
    episodes: int = 3000  # training episodes
    test_every: int = 200  # K: training episodes between test phases
    test_episodes_per_mode: int = 200
    test_advances_schedule: bool = False  # do test episodes count towards the mode schedule?
    chunk_episodes: int = 50  # training episodes per compiled call (host granularity only)

    def __post_init__(self) -> None:
        _int(self, "episodes", 1)
        _int(self, "test_every", 1)
        _int(self, "test_episodes_per_mode", 0)
        _int(self, "chunk_episodes", 1)
        if not isinstance(self.test_advances_schedule, bool):
            _fail("ProtocolConfig", "test_advances_schedule", self.test_advances_schedule, "True or False")


@dataclass(frozen=True)
class ExperimentConfig(_Base):
    """One agent on one env under the protocol, for a list of seeds: everything a run needs."""

    agent: str = "cohac"
    env: EnvConfig = field(default_factory=EnvConfig)
    hac: HacConfig = field(default_factory=HacConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    moduled_level: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.seeds, list):
            object.__setattr__(self, "seeds", tuple(self.seeds))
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

    @property
    def runs(self) -> int:
        return len(self.seeds)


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
    while e < p.episodes:
        nxt = min(p.episodes, (e // p.test_every + 1) * p.test_every)
        while e < nxt:
            n = min(p.chunk_episodes, nxt - e)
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
    for seed in cfg.seeds:
        sched = np.asarray(mode_schedule(jax.random.PRNGKey(seed + 7919), total, e.switch_every, m, e.schedule))
        out.append(sched[offsets])
    return np.stack(out).astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Compiled programs
# ----------------------------------------------------------------------------------------------
def _params(agent: Agent, mode_set: str, modes: jax.Array) -> PyTree:
    table = agent.hac.env.mode_table(mode_set)
    return jax.vmap(lambda m: mode_params(table, m))(modes)


@partial(jax.jit, static_argnums=(0, 1), donate_argnums=(2,))
def train_chunk(agent: Agent, mode_set: str, state: TrainState, modes: jax.Array):
    """Training episodes of every run: `modes` (runs, n) is each episode's mode. Metrics (n, runs, ...)."""

    def body(s, m):
        return train_episode(agent.hac, agent.wiring, s, _params(agent, mode_set, m), m)

    return jax.lax.scan(body, state, modes.T)


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def test_phase(agent: Agent, mode_set: str, n_modes: int, per_mode: int, state: TrainState, keys: jax.Array):
    """One test phase: `per_mode` greedy episodes in each mode, for every run. `keys` (runs, 2).

    Returns metrics with leaves (n_modes, per_mode, runs, ...). The state is not changed."""

    def one_mode(tracker, m):
        modes = jnp.full((keys.shape[0],), m, jnp.int32)
        params = _params(agent, mode_set, modes)

        def one_episode(tr, j):
            ks = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, m), j))(keys)
            return test_episode(agent.hac, agent.wiring, state.agent, tr, params, ks, modes)

        return jax.lax.scan(one_episode, tracker, jnp.arange(per_mode))

    return jax.lax.scan(one_mode, state.tracker, jnp.arange(n_modes))[1]


# ----------------------------------------------------------------------------------------------
# The host loop
# ----------------------------------------------------------------------------------------------
def build_agent(cfg: ExperimentConfig) -> Agent:
    env = make_env(cfg.env.name, cfg.env.max_actions)
    return make_agent(cfg.agent, env, cfg.hac, cfg.detector, cfg.env.n_modes, cfg.moduled_level)


def init_state(agent: Agent, cfg: ExperimentConfig) -> TrainState:
    # jit: every leaf gets its own buffer (eager vmap can alias equal leaves, which donation rejects)
    return jax.jit(jax.vmap(agent.init))(jax.vmap(jax.random.PRNGKey)(jnp.asarray(cfg.seeds)))


def test_keys(cfg: ExperimentConfig, phase: int) -> jax.Array:
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s + 104729), phase))(jnp.asarray(cfg.seeds))


def run_chunk(agent: Agent, cfg: ExperimentConfig, state: TrainState, chunk: Chunk, modes: np.ndarray):
    """Run one chunk; returns (state, host-side numpy metrics)."""
    if chunk.kind == "train":
        state, m = train_chunk(agent, cfg.env.modes, state, jnp.asarray(modes[:, chunk.start : chunk.start + chunk.n]))
    else:
        m = test_phase(
            agent, cfg.env.modes, cfg.env.n_modes, cfg.protocol.test_episodes_per_mode, state, test_keys(cfg, chunk.n)
        )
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


class RunDirError(RuntimeError):
    """The output directory cannot be used as asked (exists, belongs to another config, is locked)."""


def _prepare_dir(out: str, cfg: ExperimentConfig, resume: bool) -> None:
    from cohac_jax.checkpoint import fingerprint
    from cohac_jax.results import atomic_write_json

    cfg_file = os.path.join(out, "config.json")
    if os.path.exists(cfg_file):
        if not resume:
            raise RunDirError(
                f"{out} already holds results; pass resume=True (--resume) to continue it, "
                "or choose another output directory (nothing was overwritten)"
            )
        with open(cfg_file) as f:
            old = json.load(f)
        if fingerprint(old) != fingerprint(cfg.to_dict()):
            raise RunDirError(
                f"{out} holds results of a different config; refusing to resume into it (nothing was overwritten)"
            )
    os.makedirs(out, exist_ok=True)
    atomic_write_json(cfg_file, cfg.to_dict())


def run(
    cfg: ExperimentConfig,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    checkpoint_every: int = 1,
    on_chunk: Callable[[int, Chunk, dict], None] | None = None,
) -> dict[str, Any]:
    """Run the whole protocol of `cfg` for all its seeds; write results (and checkpoints) under `out`.

    Returns {'state': final batched TrainState, 'tests'/'train'/'windows': DataFrames, 'summary': dict,
    'wall_s': float}. With `resume`, continues from the newest valid checkpoint in `out`.
    """
    from tqdm.auto import tqdm

    from cohac_jax.checkpoint import Checkpointer, fingerprint
    from cohac_jax.results import ResultsStore, atomic_write_json, summarize, test_rows, train_rows, window_rows

    check(cfg)
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every = {checkpoint_every!r} is invalid: allowed a positive int")
    t0 = time.time()
    agent = build_agent(cfg)
    modes = training_modes(cfg)
    chunks = plan(cfg.protocol)
    state = init_state(agent, cfg)
    store = ResultsStore(out)
    first, ckpt, fp = 0, None, fingerprint(cfg.to_dict())
    lock = None
    if out is not None:
        lock = _lock(out)
        try:
            _prepare_dir(out, cfg, resume)
        except BaseException:
            _unlock(lock)
            raise
        ckpt = Checkpointer(os.path.join(out, "checkpoints"))
        step = ckpt.latest() if resume else None
        if step is not None:
            state, meta = ckpt.restore(step, state, fp)
            first = int(meta["chunk"]) + 1
            store = ResultsStore.load(out)
            store.truncate(int(meta["chunk"]))
    done_eps = sum(c.n for c in chunks[:first] if c.kind == "train")
    bar = tqdm(
        total=cfg.protocol.episodes,
        initial=done_eps,
        disable=not progress,
        unit="ep",
        desc=f"{cfg.agent} {cfg.env.name}/{cfg.env.modes} x{cfg.runs}",
    )
    try:
        for k in range(first, len(chunks)):
            c = chunks[k]
            t = time.time()
            state, m = run_chunk(agent, cfg, state, c, modes)
            check_finite(m, c, cfg.seeds)  # before anything of this chunk is written
            if c.kind == "train" and state.tracker is not None:
                check_finite({"detector.lam": np.asarray(state.tracker.lam)[None]}, c, cfg.seeds)
            if c.kind == "train":
                store.add("train", train_rows(m, cfg.seeds, c.start, k))
                store.add("windows", window_rows(m, cfg.seeds, c.start, k))
                bar.update(c.n)
                bar.set_postfix(eps_s=f"{c.n / (time.time() - t):.1f}", train_succ=f"{m['success'].mean():.2f}")
            else:
                store.add("tests", test_rows(m, cfg.seeds, c.n, c.start, k))
                bar.set_postfix(test_succ=f"{m['success'].mean():.2f}")
            store.flush()
            if ckpt is not None and ((k + 1) % checkpoint_every == 0 or k == len(chunks) - 1):
                ckpt.save(k, state, {"chunk": k, "fingerprint": fp})
            if on_chunk is not None:
                on_chunk(k, c, m)
    finally:
        bar.close()
        if ckpt is not None:
            ckpt.close()
        _unlock(lock)
    summary = summarize(store, cfg.env.n_modes)
    summary.update(
        agent=cfg.agent,
        env=cfg.env.name,
        modes=cfg.env.modes,
        seeds=list(cfg.seeds),
        device=jax.devices()[0].device_kind,
        wall_s=round(time.time() - t0, 2),
    )
    if out is not None:
        atomic_write_json(os.path.join(out, "summary.json"), summary)
    return {
        "state": state,
        "summary": summary,
        "wall_s": time.time() - t0,
        **{t: store.frame(t) for t in ("tests", "train", "windows")},
    }


def _lock(out: str):
    """An exclusive lock on `out` so two runs never write one directory (fcntl; released at exit)."""
    import fcntl

    os.makedirs(out, exist_ok=True)
    f = open(os.path.join(out, ".lock"), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise RunDirError(f"{out} is in use by another run (locked); choose another output directory") from None
    return f


def _unlock(f) -> None:
    if f is not None:
        import fcntl

        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
