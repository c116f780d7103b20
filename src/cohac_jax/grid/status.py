"""What a grid's driver knows of each job while the grid runs (`cohac grid`): its chunk records read from its
progress.jsonl, its tables linked into every member's folder, time estimates and projections (which a worker's
budget stop reads too), the progress line and bar, and the grid.json record.

Apart from the driver (`grid.driver`: processes, budget, finish) because this is the collecting stage: it reads what the
workers write and computes what is shown, and nothing here starts or stops a process.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import dataclass

from cohac_jax.experiment.config import ExperimentConfig
from cohac_jax.grid.plan import Job, Spec

TABLE_FILES = ("tests.csv", "train.csv", "windows.csv")


# ----------------------------------------------------------------------------------------------
# Time estimates from a job's chunk records (the worker's budget stop and the parent's projection)
# ----------------------------------------------------------------------------------------------
def chunk_costs(records: list[dict]) -> dict[str, float | None]:
    """Seconds per training episode and per test phase, from chunk records {kind, n, dur}: the median
    over chunks after the first of each kind (the first pays the compile) when there are such chunks."""
    out: dict[str, float | None] = {}
    for kind in ("train", "test"):
        rs = [r for r in records if r["kind"] == kind]
        steady = rs[1:] or rs
        per = [r["dur"] / (r["n"] if kind == "train" else 1) for r in steady]
        out[kind] = statistics.median(per) if per else None
    return out


def remaining_s(chunks: list, done: int, costs: dict[str, float | None]) -> tuple[float, bool]:
    """Projected seconds for chunks[done:], and whether every kind in it has a measured cost."""
    total, known = 0.0, True
    for c in chunks[done:]:
        cost = costs.get(c.kind)
        if cost is None:
            known = False
            continue
        total += cost * (c.n if c.kind == "train" else 1)
    return total, known


# ----------------------------------------------------------------------------------------------
# One job as the driver sees it: its records, its tables exported to its members
# ----------------------------------------------------------------------------------------------
class JobState:
    """What the driver knows of one job, from its progress.jsonl."""

    def __init__(self, job: Job, out: str):
        from cohac_jax.experiment import programs as protocol

        self.job = job
        self.dir = os.path.join(out, "_jobs", job.name)
        self.log = os.path.join(self.dir, "progress.jsonl")
        self.chunks = protocol.plan(job.config.protocol)
        self.offset = 0
        self.records: list[dict] = []  # chunk records since the newest start (the costs' sample)
        self.done_chunks = 0
        self.episodes_done = 0
        self.status = "waiting"
        self.device: str | None = None
        self.compile_s = 0.0
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.error: str | None = None

    def poll(self) -> list[dict]:
        """Read new records; returns them (empty: nothing changed)."""
        if not os.path.exists(self.log):
            return []
        with open(self.log) as f:
            f.seek(self.offset)
            text = f.read()
        lines = text.split("\n")
        complete, rest = lines[:-1], lines[-1]  # a line without its newline is still being written
        self.offset += len(text) - len(rest)
        new = [json.loads(line) for line in complete if line.strip()]
        for r in new:
            ev = r["event"]
            if ev == "start":
                self.records, self.status, self.device = [], "running", r.get("device")
                self.t_start = self.t_start or r["t"]
            elif ev == "chunk":
                self.records.append(r)
                self.done_chunks = r["k"] + 1
                self.episodes_done = r["start"] + (r["n"] if r["kind"] == "train" else 0)
                self.compile_s = r.get("compile_s", self.compile_s)
            else:  # done | stopped | error
                self.status, self.t_end, self.error = ev, r.get("t"), r.get("error")
                self.compile_s = r.get("compile_s", self.compile_s)
        return new

    def finish_at(self) -> tuple[float | None, bool]:
        """Projected unix time this job finishes its whole protocol, and whether every cost was measured."""
        if self.done_chunks >= len(self.chunks) and self.records:
            return self.records[-1]["t"], True
        if not self.records:
            return None, False
        rem, known = remaining_s(self.chunks, self.done_chunks, chunk_costs(self.records))
        return self.records[-1]["t"] + rem, known

    def export(self, out: str) -> None:
        """Point every member's tables at this job's newest ones (hard links; copies across filesystems); a packed
        job's member gets its own setting's rows (`results.write_setting`)."""
        from cohac_jax.results import write_setting

        for m in self.job.members:
            if m.setting is not None:
                dst = os.path.join(out, m.preset, m.label)
                write_setting(self.dir, dst, m.setting, len(self.job.config.seeds))
                continue
            for name in TABLE_FILES:
                src = os.path.join(self.dir, name)
                if os.path.exists(src):
                    link_file(src, os.path.join(out, m.preset, m.label, name))


def link_file(src: str, dst: str) -> None:
    import shutil

    tmp = dst + ".tmp-link"
    if os.path.exists(tmp):
        os.unlink(tmp)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


# ----------------------------------------------------------------------------------------------
# What the driver shows and records: the progress line and bar, grid.json
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Facts:
    """What the grid's progress line and bar both show, computed once."""

    done: int  # jobs finished
    jobs: int
    low_chunks: int  # chunks every job has passed
    chunks: int  # of the job with the fewest
    slowest: str  # "name done/total" of the job furthest behind
    finish_t: float | None  # projected finish (unix time); None while a job has no measured chunk
    tested: bool  # every job has a measured test phase (else the projection is a lower bound)
    failed: list[str]
    cut: list[str]


def _facts(states: list[JobState]) -> _Facts:
    low = min(states, key=lambda s: (s.episodes_done / s.job.config.protocol.episodes, s.done_chunks))
    least = min(states, key=lambda s: s.done_chunks)
    ends = [s.finish_at() for s in states]
    return _Facts(
        done=sum(s.status == "done" for s in states),
        jobs=len(states),
        low_chunks=least.done_chunks,
        chunks=len(least.chunks),
        slowest=f"{low.job.name} {low.episodes_done}/{low.job.config.protocol.episodes}",
        finish_t=None if any(e is None for e, _ in ends) else max(e for e, _ in ends),
        tested=all(k for _, k in ends),
        failed=[s.job.name for s in states if s.status == "error"],
        cut=[s.job.name for s in states if s.status == "cut"],
    )


def _tail(f: _Facts, budget_s: float | None) -> list[str]:
    return (
        ([f"budget {budget_s:.0f} s"] if budget_s else [])
        + ([f"FAILED: {f.failed}"] if f.failed else [])
        + ([f"cut at the budget: {f.cut}"] if f.cut else [])
    )


def progress_line(states: list[JobState], t0: float, budget_s: float | None) -> str:
    f = _facts(states)
    proj = "compiling" if f.finish_t is None else f"{f.finish_t - t0:.0f} s"
    if f.finish_t is not None and not f.tested:
        proj = f">= {proj} (no test phase measured yet)"
    return " | ".join(
        [
            f"grid {time.time() - t0:7.1f} s",
            f"jobs done {f.done}/{f.jobs}",
            f"every job past chunk {f.low_chunks}/{f.chunks} (slowest {f.slowest} episodes)",
            f"projected finish {proj}",
        ]
        + _tail(f, budget_s)
    )


def progress_bar(states: list[JobState], budget_s: float | None) -> tuple[int, list[str], float | None]:
    """The grid bar's episodes done (all jobs), its facts and the projected finish (unix time; None while a job
    has no measured chunk)."""
    f = _facts(states)
    parts = [f"jobs done {f.done}/{f.jobs}", f"slowest {f.slowest}"]
    if f.finish_t is None:
        parts.append("projected finish: compiling")
    elif not f.tested:
        parts.append("no test phase measured yet")
    return sum(s.episodes_done for s in states), parts + _tail(f, budget_s), f.finish_t


def _record(spec: Spec, states: list[JobState], t0: float, procs, budget_s, final: bool) -> dict:
    ends = [s.finish_at() for s in states]
    presets_seen: dict[str, ExperimentConfig] = {}
    for s in states:
        for m in s.job.members:
            presets_seen.setdefault(m.preset, m.config)
    return {
        "device": sorted({s.device for s in states if s.device}),
        "wall_s": round(time.time() - t0, 1),
        # a process's summed compile durations (its threads compile side by side, so this can exceed the wall
        # time spent compiling): the largest over processes
        "compile_s": round(max(s.compile_s for s in states), 1),
        "presets": list(spec.presets),
        "seeds": {p: list(c.seeds) for p, c in presets_seen.items()},
        "episodes": {p: c.protocol.episodes for p, c in presets_seen.items()},
        "finished": all(s.status == "done" for s in states),
        "final": final,
        "stopped": [s.job.name for s in states if s.status == "stopped"],
        "cut": {s.job.name: s.error for s in states if s.status == "cut"},  # terminated at the budget by the driver
        "failed": {s.job.name: s.error for s in states if s.status == "error"},
        "projected_wall_s": None if any(e is None for e, _ in ends) else round(max(e for e, _ in ends) - t0, 1),
        "projection_complete": all(k for _, k in ends),
        "procs": min(procs or 1, len(states)),
        "budget_s": budget_s,
        "spec": spec.__dict__,
        "jobs": {
            s.job.name: {
                "members": [f"{m.preset}/{m.label}" for m in s.job.members],
                "status": s.status,
                "chunks_done": s.done_chunks,
                "chunks": len(s.chunks),
                "episodes_done": s.episodes_done,
                "runs": s.job.config.runs,
                "compile_s": s.compile_s,
                "started_s": None if s.t_start is None else round(s.t_start - t0, 1),
                "projected_finish_s": None if e is None else round(e - t0, 1),
            }
            for s, (e, _) in zip(states, ends, strict=True)
        },
    }
