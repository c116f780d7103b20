"""A grid worker: trains some of a grid's jobs (one thread each) in this process (see `cohac_jax.grid`).

    python -m cohac_jax.grid.worker --dir DIR --jobs A,B [--deadline UNIX_T] [--resume] [--no-checkpoint]

It resolves the jobs from DIR/grid_plan.json (the grid's spec), trains each into DIR/_jobs/<job> with
`experiment.loop.run`, and appends a record per chunk to DIR/_jobs/<job>/progress.jsonl after the chunk's tables
are written: the driver reads these for progress, exports and projections. With a deadline, a job stops
cleanly after the chunk before the one that would end past it (its tables are the longest prefix).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from typing import Any

from cohac_jax.grid.plan import Job, Spec, resolve
from cohac_jax.grid.status import chunk_costs


# ----------------------------------------------------------------------------------------------
class _Stop(Exception):
    """Raised from a chunk callback when the next chunk would end past the deadline."""


_COMPILE_S = [0.0]


def _count_compiles() -> None:
    import jax

    def listen(event: str, duration: float, **_: Any) -> None:
        if event.startswith("/jax/core/compile/"):
            _COMPILE_S[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)


def _append(path: str, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")
        f.flush()


def run_job(job: Job, out: str, deadline: float | None, resume: bool, checkpoint: bool) -> str:
    """Train one job into DIR/_jobs/<name>; returns 'done' or 'stopped' (deadline). Every chunk appends a
    record to progress.jsonl after its tables are written."""
    import jax
    import numpy as np

    from cohac_jax.experiment import loop
    from cohac_jax.experiment import programs as protocol

    d = os.path.join(out, "_jobs", job.name)
    os.makedirs(d, exist_ok=True)
    log = os.path.join(d, "progress.jsonl")
    chunks = protocol.plan(job.config.protocol)
    records: list[dict] = []
    last = [time.time()]
    _append(log, {"event": "start", "t": last[0], "pid": os.getpid(), "device": jax.devices()[0].device_kind})

    def on_chunk(k: int, c, m: dict) -> None:
        now = time.time()
        rec = {"event": "chunk", "k": k, "kind": c.kind, "n": c.n, "start": c.start, "t": now}
        rec.update(dur=now - last[0], compile_s=round(_COMPILE_S[0], 2), success=float(np.mean(m["success"])))
        last[0] = now
        records.append(rec)
        _append(log, rec)
        if deadline is not None and k + 1 < len(chunks):
            nxt = chunks[k + 1]
            cost = chunk_costs(records).get(nxt.kind)
            est = cost * (nxt.n if nxt.kind == "train" else 1) if cost else max(r["dur"] for r in records)
            if now + est > deadline:
                raise _Stop

    try:
        loop.run(job.config, out=d, resume=resume, progress=False, checkpoint=checkpoint, on_chunk=on_chunk)
    except _Stop:
        _append(log, {"event": "stopped", "t": time.time(), "compile_s": round(_COMPILE_S[0], 2)})
        return "stopped"
    _append(log, {"event": "done", "t": time.time(), "compile_s": round(_COMPILE_S[0], 2)})
    return "done"


def precompile_jobs(jobs: list[Job], out: str) -> int:
    """Compile each job's programs into the persistent cache (`cohac_jax.precompile`); write
    DIR/_jobs/<job>/precompile.json with each program's seconds. Jobs of other config kinds are skipped."""
    from cohac_jax.experiment.config import ExperimentConfig
    from cohac_jax.grid.precompile import precompile
    from cohac_jax.results import atomic_write_json

    for job in jobs:
        d = os.path.join(out, "_jobs", job.name)
        os.makedirs(d, exist_ok=True)
        if not isinstance(job.config, ExperimentConfig):
            continue
        t = time.time()
        times = precompile(job.config)
        atomic_write_json(os.path.join(d, "precompile.json"), {"wall_s": round(time.time() - t, 1), "programs": times})
    return 0


def worker_main(argv: list[str] | None = None) -> int:
    """`python -m cohac_jax.grid.worker --dir DIR --jobs A,B [--deadline T] [--resume] [--no-checkpoint]`."""
    ap = argparse.ArgumentParser(prog="cohac_jax.grid.worker")
    ap.add_argument("--dir", required=True)
    ap.add_argument("--jobs", required=True)
    ap.add_argument("--deadline", type=float, default=0.0)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-checkpoint", action="store_true")
    ap.add_argument("--precompile", action="store_true", help="only compile the jobs' programs into the cache")
    a = ap.parse_args(argv)
    _count_compiles()
    with open(os.path.join(a.dir, "grid_plan.json")) as f:
        spec = Spec(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.load(f)["spec"].items()})
    jobs = {j.name: j for j in resolve(spec)}
    if a.precompile:
        return precompile_jobs([jobs[n] for n in a.jobs.split(",")], a.dir)
    failed: list[str] = []

    def one(name: str) -> None:
        try:
            run_job(jobs[name], a.dir, a.deadline or None, a.resume, not a.no_checkpoint)
        except BaseException as e:  # recorded for the parent; the other threads go on
            failed.append(name)
            _append(os.path.join(a.dir, "_jobs", name, "progress.jsonl"), {"event": "error", "error": repr(e)})
            raise

    threads = [threading.Thread(target=one, args=(n,), name=n) for n in a.jobs.split(",")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(worker_main())
