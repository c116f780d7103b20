"""One job for many presets: every agent of every named preset trains at the same time on one device.

    cohac grid --preset fig5_3 --preset fig5_6 ... --out DIR [--seeds 5] [--episodes 3000] [--budget-s 540]

How the device is shared: every compiled program in one worker process, one thread each (`--procs N`
spreads them over N processes instead). Several processes on one GPU are a loss: four 1-run processes on an
H200 each ran 6.6x slower than one alone, 0.6x the summed throughput (`experiments/gpu_profile.py` share
item, session 5). In one process the programs' kernels share the device's stream, so one program's kernels
can run while another's host thread waits on its loop predicate (not yet measured on a GPU). Programs are as
large as the grid allows: an agent that several presets share (identical config once the sections it
ignores are normalised: `canonical`) is one program whose tables go to every preset that names it. The
pendulum grid has no two distinct agents of one compiled shape, so there is nothing to merge into
populations.

Layout of DIR (each preset folder is what `cohac train --preset P --out DIR/P` writes, so `cohac plot`,
`experiments/report_runs.py` and `cohac_jax.load` read it unchanged):

    DIR/<preset>/preset.json, DIR/<preset>/<label>/{config.json,tests.csv,train.csv,windows.csv,summary.json}
    DIR/_jobs/<job>/      one program's results directory (tables, checkpoints), progress.jsonl, its worker log
    DIR/figures/<preset>/ the figures;  DIR/claims.md, claims.json: report_runs's table of every agent
    DIR/grid.json         device, wall_s, compile_s, presets, seeds, episodes, finished, per-job progress
    DIR/grid.log          a line per chunk of every job

Tables are rewritten after every chunk (a preset's tables are hard links to its job's, so they cost no
copy and an archive stores them once); a job stopped by the budget or killed keeps its longest prefix.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

from cohac_jax.agents import canonical
from cohac_jax.config import ConfigError
from cohac_jax.protocol import ExperimentConfig

TABLE_FILES = ("tests.csv", "train.csv", "windows.csv")
# the thesis's pendulum grid (fig5_14 is the Ant Reacher: figure 5.14 of the thesis)
PENDULUM_GRID = ("fig5_3", "fig5_5", "fig5_6", "fig5_9", "fig5_11", "fig5_12", "fig5_13", "beyond")


@dataclass(frozen=True)
class Member:
    """One preset label served by a job: its own (preset-resolved) config goes to its folder."""

    preset: str
    label: str
    config: ExperimentConfig


@dataclass(frozen=True)
class Job:
    """One compiled program: the canonical config it trains and every preset label it serves."""

    name: str
    config: ExperimentConfig
    members: tuple[Member, ...]


@dataclass(frozen=True)
class Spec:
    """What the grid was asked for (workers resolve the same jobs from it)."""

    presets: tuple[str, ...]
    seeds: int | None = None
    episodes: int | None = None
    overrides: tuple[str, ...] = ()
    agents: tuple[str, ...] = ()


def resolve(spec: Spec) -> list[Job]:
    """The grid's jobs, in preset order; raises ConfigError naming the preset or option, before any compile."""
    from cohac_jax import presets
    from cohac_jax.checkpoint import fingerprint  # imports orbax: only once a grid is resolved

    if not spec.presets:
        raise ConfigError("grid: name at least one preset (--preset)")
    if len(set(spec.presets)) != len(spec.presets):
        raise ConfigError(f"grid: --preset {list(spec.presets)} names a preset twice")
    if spec.seeds is not None and (not isinstance(spec.seeds, int) or spec.seeds < 1):
        raise ConfigError(f"grid: --seeds = {spec.seeds!r} is invalid: allowed a positive int")
    jobs: dict[str, tuple[str, ExperimentConfig, list[Member]]] = {}
    matched = set()
    for name in spec.presets:
        p = presets.get(name)
        for label, cfg in p.runs:
            if spec.agents and label not in spec.agents:
                continue
            matched.add(label)
            if spec.seeds is not None:
                cfg = cfg.replace(seeds=tuple(range(spec.seeds)))
            if spec.episodes is not None:
                cfg = cfg.replace(protocol=cfg.protocol.replace(episodes=spec.episodes))
            try:
                cfg = presets.apply_overrides(cfg, list(spec.overrides))
            except ConfigError as e:
                raise ConfigError(f"preset {name} agent {label}: {e}") from None
            canon = canonical(cfg)
            key = fingerprint(canon.to_dict())
            jobs.setdefault(key, (f"{p.name}-{label}", canon, []))[2].append(Member(p.name, label, cfg))
    missing = sorted(set(spec.agents) - matched)
    if missing:
        raise ConfigError(f"grid: --agent {missing}: in none of the presets {list(spec.presets)}")
    if not jobs:
        raise ConfigError("grid: no agent to train")
    return [Job(n, c, tuple(m)) for n, c, m in jobs.values()]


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
# The driver: starts the workers, exports tables, prints progress, stops at the budget, finishes
# ----------------------------------------------------------------------------------------------
class _JobState:
    """What the driver knows of one job, from its progress.jsonl."""

    def __init__(self, job: Job, out: str):
        from cohac_jax import protocol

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
        """Point every member's tables at this job's newest ones (hard links; copies across filesystems)."""
        for m in self.job.members:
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


def _prepare(spec: Spec, jobs: list[Job], out: str, resume: bool) -> None:
    """grid_plan.json, each preset's preset.json and each member's config.json; refuses another grid's DIR."""
    from cohac_jax import presets
    from cohac_jax.protocol import RunDirError
    from cohac_jax.results import atomic_write_json

    plan_file = os.path.join(out, "grid_plan.json")
    want = json.loads(json.dumps({"spec": spec.__dict__}, default=list))
    if os.path.exists(plan_file):
        with open(plan_file) as f:
            old = json.load(f)
        if not resume:
            raise RunDirError(f"{out} already holds a grid; pass --resume to continue it, or choose another --out")
        if old.get("spec") != want["spec"]:
            raise RunDirError(f"{out} holds a different grid ({old.get('spec')}); refusing to resume into it")
    os.makedirs(out, exist_ok=True)
    want["jobs"] = {j.name: [f"{m.preset}/{m.label}" for m in j.members] for j in jobs}
    atomic_write_json(plan_file, want)
    labels: dict[str, list[str]] = {}
    for j in jobs:
        for m in j.members:
            labels.setdefault(m.preset, []).append(m.label)
            atomic_write_json(os.path.join(out, m.preset, m.label, "config.json"), m.config.to_dict())
    for name, ls in labels.items():
        p = presets.get(name)
        info = {"name": p.name, "figure": p.figure, "title": p.title, "labels": [lbl for lbl, _ in p.runs if lbl in ls]}
        atomic_write_json(os.path.join(out, name, "preset.json"), info)


def _worker_env() -> dict[str, str]:
    """The workers import this very package and must not grab the whole GPU each (XLA preallocates 75%)."""
    import cohac_jax

    src = os.path.dirname(os.path.dirname(os.path.abspath(cohac_jax.__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def run_grid(
    spec: Spec,
    out: str,
    procs: int | None = None,
    budget_s: float | None = None,
    reserve_s: float = 30.0,
    resume: bool = False,
    checkpoint: bool = True,
    archive: str | None = None,
    archive_every_s: float = 60.0,
    figures: bool = True,
    echo: Any = print,
    poll_s: float = 1.0,
    precompile: bool = False,
    progress: bool = True,
) -> dict:
    """Train every job of `spec` at once into `out` and finish (summaries, figures, claims, grid.json,
    archive). `procs`: worker processes, the jobs dealt round-robin, one thread each (default 1). `budget_s`:
    the whole call's wall time; jobs stop cleanly `reserve_s` before it (the finish's time), and a worker
    still running `0.8 reserve_s` before it is terminated. `precompile`: first compile every job's programs in
    processes of their own, side by side, into JAX's persistent cache (JAX_COMPILATION_CACHE_DIR, default
    `out/_jit_cache`), so that the workers only load them. `progress`: on a terminal a bar over every job's
    episodes, else a status line whenever every job passed another chunk (False: neither). Returns the grid.json
    record."""
    from cohac_jax import grid_finish as F
    from cohac_jax.progress import Progress, on_terminal
    from cohac_jax.results import atomic_write_json

    t0 = time.time()
    jobs = resolve(spec)
    if procs is not None and (not isinstance(procs, int) or procs < 1):
        raise ConfigError(f"grid: --procs = {procs!r} is invalid: allowed a positive int")
    if resume and not checkpoint:
        raise ConfigError("grid: --resume needs checkpoints (the grid to resume must have run without --no-checkpoint)")
    if budget_s is not None and budget_s <= reserve_s:
        raise ConfigError(f"grid: --budget-s = {budget_s} is invalid: allowed more than the reserve {reserve_s} s")
    _prepare(spec, jobs, out, resume)
    states = [_JobState(j, out) for j in jobs]
    for s in states:
        if resume:
            s.poll()  # earlier sessions' chunks count as done
    deadline = t0 + budget_s - reserve_s if budget_s else None
    n = 1 if procs is None else min(procs, len(jobs))
    env, workers = _worker_env(), []
    os.makedirs(os.path.join(out, "_jobs"), exist_ok=True)
    pre_s = None
    if precompile:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(out, "_jit_cache"))
        pre_s = _precompile(jobs, out, env, deadline, echo)
    for i in range(n):
        names = [j.name for j in jobs[i::n]]
        cmd = [sys.executable, "-m", "cohac_jax.grid_worker", "--dir", out, "--jobs", ",".join(names)]
        cmd += ["--deadline", str(deadline)] if deadline else []
        cmd += ["--resume"] if resume else []
        cmd += [] if checkpoint else ["--no-checkpoint"]
        log = open(os.path.join(out, "_jobs", f"worker-{i}.log"), "a")
        workers.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
    gridlog = open(os.path.join(out, "grid.log"), "a")
    echo(f"grid: {len(jobs)} programs for {sum(len(j.members) for j in jobs)} preset agents, {n} processes")
    shown, last_archive, cut_at_budget = -1, time.time(), False
    # on a terminal a bar; off it (a log) the status lines below
    bar = Progress(sum(s.job.config.protocol.episodes for s in states), "grid", enabled=progress and on_terminal())
    try:
        while True:
            alive = [p for p, _ in workers if p.poll() is None]
            changed = []
            for s in states:
                new = s.poll()
                if new:
                    changed.append(s)
                    s.export(out)
                for r in new:
                    what = f"chunk {r['k'] + 1}/{len(s.chunks)} {r['kind']} {r['dur']:.2f} s" if "k" in r else ""
                    gridlog.write(f"{r.get('t', time.time()) - t0:8.1f} s {s.job.name} {r['event']} {what}\n")
            gridlog.flush()
            low = min(s.done_chunks for s in states)
            if bar.mode == "bar":
                done, parts, finish_t = _progress_bar(states, budget_s)
                bar.update(done, parts, finish_t=finish_t, estimate=False)
            elif progress and (low > shown or any(s.status in ("error",) for s in changed)):
                shown = low
                echo(_progress_line(states, t0, budget_s))
            if changed:
                atomic_write_json(os.path.join(out, "grid.json"), _record(spec, states, t0, procs, budget_s, False))
            if not alive:
                break
            now = time.time()
            if budget_s and now > t0 + budget_s - 0.8 * reserve_s:
                cut_at_budget = True
                for p in alive:  # a chunk overran the budget: its job keeps the tables of the chunks before
                    p.send_signal(signal.SIGTERM)
                for p in alive:
                    try:
                        p.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        p.kill()
            if archive and now - last_archive > archive_every_s:
                F.write_archive(out, archive)
                last_archive = now
            time.sleep(poll_s)
    finally:
        bar.close()
        for p, log in workers:
            if p.poll() is None:
                p.kill()
                p.wait()
            log.close()
        gridlog.close()
    rc = {j.name: p.returncode for i, (p, _) in enumerate(workers) for j in jobs[i::n]}
    for s in states:
        s.poll()
        s.export(out)
        if s.status in ("waiting", "running") and cut_at_budget:  # terminated by us: its finished chunks stand
            s.status = "cut"
            s.error = f"terminated at the budget {'while compiling' if s.done_chunks == 0 else 'inside a chunk'}"
        elif s.status in ("waiting", "running"):  # its worker ended without a record: killed or crashed
            s.status, s.error = "error", f"worker ended (exit status {rc[s.job.name]}) without finishing"
    echo(_progress_line(states, t0, budget_s))
    F.finish_members(states, out)
    t_fig = time.time()
    if figures:
        F.figures(out, sorted({m.preset for j in jobs for m in j.members}), echo)
    F.claims(out, states, echo)
    rec = _record(spec, states, t0, procs, budget_s, True)
    rec["finish_s"] = round(time.time() - t_fig, 1)
    if pre_s is not None:
        rec["precompile"] = {"wall_s": pre_s, "jobs": _precompile_records(jobs, out)}
    atomic_write_json(os.path.join(out, "grid.json"), rec)
    if archive:
        files = F.write_archive(out, archive)
        rec["archive"] = {os.path.basename(f): os.path.getsize(f) for f in files}
        atomic_write_json(os.path.join(out, "grid.json"), rec)
        F.write_archive(out, archive)  # again, with the final grid.json (the same files, a few bytes longer)
    return rec


def _precompile(jobs: list[Job], out: str, env: dict, deadline: float | None, echo: Any) -> float:
    """One `grid_worker --precompile` process per job, at most os.cpu_count() at once; returns the wall
    seconds. Past the deadline the rest are terminated (the workers then compile what is missing)."""
    t0, pending, running = time.time(), list(jobs), []
    echo(f"grid: compiling {len(jobs)} programs' sets in processes side by side ({env['JAX_COMPILATION_CACHE_DIR']})")
    while pending or running:
        while pending and len(running) < (os.cpu_count() or 1):
            j = pending.pop(0)
            cmd = [sys.executable, "-m", "cohac_jax.grid_worker", "--dir", out, "--jobs", j.name, "--precompile"]
            log = open(os.path.join(out, "_jobs", f"precompile-{j.name}.log"), "a")
            running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
        for p, log in [r for r in running if r[0].poll() is not None]:
            running.remove((p, log))
            log.close()
        if deadline is not None and time.time() > deadline:
            for p, log in running:
                p.kill()
                p.wait()
                log.close()
            break
        time.sleep(0.5)
    wall = round(time.time() - t0, 1)
    echo(f"grid: precompiled in {wall} s")
    return wall


def _precompile_records(jobs: list[Job], out: str) -> dict:
    recs = {}
    for j in jobs:
        f = os.path.join(out, "_jobs", j.name, "precompile.json")
        if os.path.exists(f):
            with open(f) as fh:
                recs[j.name] = json.load(fh)
    return recs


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


def _facts(states: list[_JobState]) -> _Facts:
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


def _progress_line(states: list[_JobState], t0: float, budget_s: float | None) -> str:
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


def _progress_bar(states: list[_JobState], budget_s: float | None) -> tuple[int, list[str], float | None]:
    """The grid bar's episodes done (all jobs), its facts and the projected finish (unix time; None while a job
    has no measured chunk)."""
    f = _facts(states)
    parts = [f"jobs done {f.done}/{f.jobs}", f"slowest {f.slowest}"]
    if f.finish_t is None:
        parts.append("projected finish: compiling")
    elif not f.tested:
        parts.append("no test phase measured yet")
    return sum(s.episodes_done for s in states), parts + _tail(f, budget_s), f.finish_t


def _record(spec: Spec, states: list[_JobState], t0: float, procs, budget_s, final: bool) -> dict:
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
