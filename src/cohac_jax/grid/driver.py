"""One job for many presets: every agent of every named preset trains at the same time on one device.

    cohac grid --preset fig5_3 --preset fig5_6 ... --out DIR [--seeds 5] [--episodes 3000] [--budget-s 540]

How the device is shared: every compiled program in one worker process, one thread each (`--procs N`
spreads them over N processes instead). Several processes on one GPU are a loss: four 1-run processes on an
H200 each ran 6.6x slower than one alone, 0.6x the summed throughput (`experiments/gpu_profile.py` share
item, measured 2026-12-16). In one process the programs' kernels share the device's stream, so one program's kernels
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

The stages: what to train (`Spec`, `resolve`, the jobs) is in `grid.plan`, what the driver reads and shows of each
job (`JobState`, table exports, projections, the progress line and grid.json) in `grid.status`; this module is the
driver (directories, worker processes, budget, finish).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from typing import Any

from cohac_jax.config import ConfigError
from cohac_jax.grid.plan import Job, Spec, resolve
from cohac_jax.grid.status import (
    JobState,
    _record,
    progress_bar,
    progress_line,
)


# ----------------------------------------------------------------------------------------------
# The driver: starts the workers, exports tables, prints progress, stops at the budget, finishes
# ----------------------------------------------------------------------------------------------
def _prepare(spec: Spec, jobs: list[Job], out: str, resume: bool) -> None:
    """grid_plan.json, each preset's preset.json and each member's config.json; refuses another grid's DIR."""
    from cohac_jax.experiment import presets
    from cohac_jax.experiment.loop import RunDirError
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
    from cohac_jax.grid import finish as F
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
    states = [JobState(j, out) for j in jobs]
    for s in states:
        if resume:
            s.poll()  # the chunks of earlier runs of this grid count as done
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
        cmd = [sys.executable, "-m", "cohac_jax.grid.worker", "--dir", out, "--jobs", ",".join(names)]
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
                done, parts, finish_t = progress_bar(states, budget_s)
                bar.update(done, parts, finish_t=finish_t, estimate=False)
            elif progress and (low > shown or any(s.status in ("error",) for s in changed)):
                shown = low
                echo(progress_line(states, t0, budget_s))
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
    echo(progress_line(states, t0, budget_s))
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
    """One `grid.worker --precompile` process per job, at most os.cpu_count() at once; returns the wall
    seconds. Past the deadline the rest are terminated (the workers then compile what is missing)."""
    t0, pending, running = time.time(), list(jobs), []
    echo(f"grid: compiling {len(jobs)} programs' sets in processes side by side ({env['JAX_COMPILATION_CACHE_DIR']})")
    while pending or running:
        while pending and len(running) < (os.cpu_count() or 1):
            j = pending.pop(0)
            cmd = [sys.executable, "-m", "cohac_jax.grid.worker", "--dir", out, "--jobs", j.name, "--precompile"]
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
