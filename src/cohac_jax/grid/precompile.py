"""Compile a run's programs ahead of time, without running them, into JAX's persistent compilation cache.

`cohac grid --precompile` starts one process per job doing this before the grid's own process starts: XLA
compiles on host threads, and a dozen programs lowered and compiled from the threads of one process took
about 480 s on an H200 machine's 16 cores (measured 2026-12-16), while separate processes compile side by side. The
grid's process then finds every program in the cache (`JAX_COMPILATION_CACHE_DIR`) and only loads it.

The programs are lowered from the same arguments `experiment.loop.run` passes (the initial state, each distinct
training chunk's mode array, a test phase's keys), so their cache keys are the ones the run looks up.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig


def precompile(cfg: ExperimentConfig) -> dict[str, float]:
    """Lower and compile every distinct program of `cfg`'s protocol (initial state, each training-chunk
    length, the test phase). Returns the seconds each took, keyed by program. Nothing is trained."""
    protocol.check(cfg)
    times: dict[str, float] = {}
    t = time.time()
    sharding = protocol.runs_sharding(cfg.runs)
    agent = protocol.build_agent(cfg)
    state = protocol.shard(protocol.init_state(agent, cfg), sharding)  # runs _init_runs: compiles and caches it
    jax.block_until_ready(state)
    times["init"] = time.time() - t
    modes = protocol.training_modes(cfg)
    p = cfg.protocol
    seen: set = set()
    for c in protocol.plan(p):
        key = (c.kind, c.n if c.kind == "train" else None)
        if key in seen:
            continue
        seen.add(key)
        t = time.time()
        if c.kind == "train":
            chunk_modes = protocol.shard(jnp.asarray(modes[:, c.start : c.start + c.n]), sharding)
            protocol.train_chunk.lower(agent, cfg.env.table, p.envs_per_run, state, chunk_modes).compile()
            times[f"train_{c.n}"] = time.time() - t
        else:
            keys = protocol.shard(protocol.test_keys(cfg, c.n), sharding)
            args = (agent, cfg.env.table, cfg.env.n_modes, p.test_episodes_per_mode, protocol.parallel_tests(p))
            protocol.test_phase.lower(*args, state, keys).compile()
            times["test"] = time.time() - t
    return times
