"""The protocol's host loop: `run` slices a config's protocol (`programs.plan`) into the compiled chunks of
`experiment.programs`, writes the results tables and checkpoints after each, and resumes from them; `finish` and the
results directory's lock and config.json (`open_dir`) serve `experiment.brax_agents` too.

The last stage of a run (config in `experiment.config` -> compiled programs in `experiment.programs` -> this loop).
`run` calls the programs through this module's names: to swap one of those (`init_state`, `run_chunk`, ...) for
`run`, patch it here; `run_chunk`'s own callees (`train_chunk`) are `experiment.programs`'.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from cohac_jax.config import ConfigError
from cohac_jax.experiment.config import ExperimentConfig
from cohac_jax.experiment.programs import (
    Chunk,
    build_agent,
    check,
    check_finite,
    init_state,
    plan,
    run_chunk,
    runs_sharding,
    shard,
    training_modes,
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
    checkpoint: bool = True,
    on_chunk: Callable[[int, Chunk, dict], None] | None = None,
    check_divergence: bool = True,
    devices: int | None = None,
) -> dict[str, Any]:
    """Run the whole protocol of `cfg` for all its seeds; write results (and checkpoints) under `out`.

    `check_divergence`: raise DivergenceError at the first non-finite metric (default). Off, a diverged run
    keeps its NaN metrics and the others go on (runs are independent): a search marks that trial failed.
    `checkpoint`: False writes only the tables (a run that cannot resume, e.g. to bring results back from a
    remote machine without the replay rings). `devices`: local devices to shard the runs over (None: all; see
    `runs_sharding`); results do not depend on it.

    Returns {'state': final batched TrainState, 'tests'/'train'/'windows': DataFrames, 'summary': dict,
    'wall_s': float}. With `resume`, continues from the newest valid checkpoint in `out`.
    """
    from cohac_jax import progress as P
    from cohac_jax.checkpoint import Checkpointer, fingerprint
    from cohac_jax.results import ResultsStore, summarize, test_rows, train_rows, window_rows

    check(cfg)
    if resume and not checkpoint:
        raise RunDirError("resume needs checkpoints: run without checkpoint=False (--no-checkpoint)")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every = {checkpoint_every!r} is invalid: allowed a positive int")
    t0 = time.time()
    sharding = runs_sharding(cfg.runs, devices)
    agent = build_agent(cfg)
    modes = training_modes(cfg)
    chunks = plan(cfg.protocol)
    state = shard(init_state(agent, cfg), sharding)
    seeds = cfg.run_seeds
    store = ResultsStore(out)
    first, ckpt, fp = 0, None, fingerprint(cfg.to_dict())
    lock = None
    if out is not None:
        lock = open_dir(out, cfg, resume)
        if checkpoint:
            ckpt = Checkpointer(os.path.join(out, "checkpoints"))
        step = ckpt.latest() if (resume and ckpt is not None) else None
        if step is not None:
            state, meta = ckpt.restore(step, state, fp)
            state = shard(state, sharding)
            first = int(meta["chunk"]) + 1
            store = ResultsStore.load(out)
            store.truncate(int(meta["chunk"]))
    done_eps = sum(c.n for c in chunks[:first] if c.kind == "train")
    # what a user watches (`progress`): episodes done, the newest test success per mode, the detector's live modules
    bar = P.Progress(
        cfg.protocol.episodes,
        f"{cfg.agent} {cfg.env.name}/{cfg.env.modes} x{cfg.runs}",
        enabled=progress,
        initial=done_eps,
        status_path=None if out is None else os.path.join(out, P.STATUS_FILE),
    )
    shown: dict[str, Any] = {}
    bar.note(["compiling, then the first chunk"])
    try:
        for k in range(first, len(chunks)):
            c = chunks[k]
            state, m = run_chunk(agent, cfg, state, c, modes, sharding)
            if check_divergence:  # before anything of this chunk is written
                check_finite(m, c, seeds)
                if c.kind == "train" and state.tracker is not None:
                    check_finite({"detector.lam": np.asarray(state.tracker.lam)[None]}, c, seeds)
            if c.kind == "train":
                store.add("train", with_setting(train_rows(m, seeds, c.start, k), cfg))
                store.add("windows", with_setting(window_rows(m, seeds, c.start, k), cfg))
                shown.update(live=P.live_modules(state.tracker), train=float(m["success"].mean()))
                bar.update(c.start + c.n, P.status_parts(**shown))
            else:
                store.add("tests", with_setting(test_rows(m, seeds, c.n, c.start, k), cfg))
                compiled = "test" not in shown  # this process's first test phase paid its compile
                shown["test"] = P.test_success(m)
                bar.update(c.start, P.status_parts(**shown), force=True, compiled=compiled)
            store.flush()
            if ckpt is not None and ((k + 1) % checkpoint_every == 0 or k == len(chunks) - 1):
                # the resolved mode table rides along: a checkpoint alone tells which physics its agents met
                ckpt.save(k, state, {"chunk": k, "fingerprint": fp, "mode_table": cfg.env.table.to_dict()})
            if on_chunk is not None:
                on_chunk(k, c, m)
    finally:
        bar.close()
        if ckpt is not None:
            ckpt.close()
        unlock(lock)
    summary = summarize(store, cfg.env.n_modes)
    if cfg.population:
        summary["settings"] = [
            {"setting": k, "values": cfg.population[k], **summarize(store, cfg.env.n_modes, setting=k)}
            for k in range(cfg.n_settings)
        ]
    return finish(cfg, store, summary, out, state, t0, 1 if sharding is None else sharding.mesh.size)


def finish(cfg, store, summary: dict, out: str | None, state: Any, t0: float, devices: int) -> dict[str, Any]:
    """A run's facts added to its summary, summary.json written, and `run`'s return value (also the Brax agents',
    experiment.brax_agents)."""
    from cohac_jax.results import atomic_write_json

    summary.update(
        agent=cfg.agent,
        env=cfg.env.name,
        modes=cfg.env.modes,
        **({"mode_table": cfg.env.table.to_dict()} if cfg.env.mode_table is not None else {}),
        seeds=list(cfg.seeds),
        device=jax.devices()[0].device_kind,
        devices=devices,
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


def with_setting(rows, cfg: ExperimentConfig):
    """Tag table rows with the population setting of their run."""
    if len(rows):
        rows.insert(rows.columns.get_loc("run") + 1, "setting", np.asarray(cfg.run_settings)[rows["run"].to_numpy()])
    return rows


def open_dir(out: str, cfg, resume: bool):
    """Lock `out` and check (resume) or write its config.json; returns the lock (release it with `unlock`)."""
    lock = _lock(out)
    try:
        _prepare_dir(out, cfg, resume)
    except BaseException:
        unlock(lock)
        raise
    return lock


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


def unlock(f) -> None:
    if f is not None:
        import fcntl

        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
