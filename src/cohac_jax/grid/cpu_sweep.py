"""The CPU-size grid: every pendulum `-cpu` preset's agents, each distinct run trained once, resumable.

The ant's `-cpu` presets (fig5_4-cpu) stay out of the grid: one of their runs costs days on a CPU, so each is
trained on its own (`cohac train --preset fig5_4-cpu --resume`).

Presets share agents (fig5_3's cohac is fig5_6's, fig5_12's `cohac_linear`, fig5_13's and beyond's cohac), so
the unit of work is a *job*: one distinct run config with the (preset, label) pairs that use it. A job trains
into `<out>/agents/<label>-<key>/`; every use is a symlink `<out>/<preset>/<label>` to it, so `cohac plot
<out>/<preset>` reads a preset as if it had trained alone. The key ignores the detector section for agents
without a detector (hac, ddpg, oracle, onehot): their runs do not read it (a test checks it).

Order: the detector-free jobs first, then the detector agents (whose defaults may still change: the `-cpu`
presets spell the detector settings out), each group in figure order. Each job is its own process (`python -m
cohac_jax.grid.cpu_sweep job ...`), `jobs` at a time; a failed job is reported and the others go on. Every job always
runs with `resume`, so the same command continues an interrupted grid where each job stopped. With `collect`, a job
whose tables are already there with the same config counts as done (`adopt_collected`: the committed tables
survive a new machine, `runs/` does not).

After each job: `<out>/grid.json` (status, wall time and projection per job), and with `collect` the finished
jobs' tables copied to `<collect>/<preset>/<label>/` and the finished presets' figures drawn into `figures`.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from cohac_jax.checkpoint import fingerprint
from cohac_jax.experiment.agents import DETECTOR_AGENTS, canonical
from cohac_jax.experiment.config import ExperimentConfig
from cohac_jax.experiment.loop import _lock
from cohac_jax.experiment.programs import plan

SUFFIX = "-cpu"
TIMING = "chunks.jsonl"  # one line per finished chunk: {"chunk", "kind", "start", "n", "wall_s", "cpu_s", "t"}
COPIED = ("tests.csv", "train.csv", "windows.csv", "summary.json", "config.json", TIMING)
# a collected table over this size is stored gzipped (`results.load` reads either form), so the committed tree
# stays small enough to travel to a device beside the wheels; a job's collected folder holds one form of each
GZIP_ABOVE = 100_000
UNTIMED = "done (untimed here)"  # a job adopted from collected tables that came without their timing


@dataclass
class Job:
    key: str
    label: str  # the label of its first use
    preset: str  # the preset of its first use (the job process resolves its config from it)
    cfg: ExperimentConfig
    uses: list[tuple[str, str]] = field(default_factory=list)  # (preset, label)

    @property
    def dirname(self) -> str:
        return f"{self.label}-{self.key}"

    @property
    def uses_detector(self) -> bool:
        return self.cfg.agent in DETECTOR_AGENTS


def job_key(cfg: ExperimentConfig) -> str:
    """What makes two runs the same (`cohac grid`'s rule, `experiment.agents.canonical`): the fingerprint of the config
    with the sections its agent never reads at their defaults."""
    return fingerprint(canonical(cfg).to_dict())[:8]


def _figure_order(name: str) -> tuple:
    """fig5_3 < fig5_5 < fig5_11 < ... < beyond (figures by number, then the rest by name)."""
    m = re.fullmatch(r"fig(\d+)_(\d+)" + SUFFIX, name)
    return (0, int(m[1]), int(m[2]), name) if m else (1, 0, 0, name)


def cpu_presets() -> list[str]:
    """The grid's presets: the `-cpu` presets whose every run is on the pendulum under the thesis's protocol (modes
    switching between episodes: not `switch-step-cpu`, whose record is its own), in figure order."""
    from cohac_jax.experiment import presets

    def on_the_pendulum(name: str) -> bool:
        return all(cfg.env.name == "pendulum" and not cfg.env.in_episode for _, cfg in presets.get(name).runs)

    return sorted((n for n in presets.names() if n.endswith(SUFFIX) and on_the_pendulum(n)), key=_figure_order)


def make_jobs(names: list[str] | None = None) -> list[Job]:
    """The grid's distinct runs in training order (detector-free first, then by figure, then by label order)."""
    from cohac_jax.experiment import presets

    jobs: dict[str, Job] = {}
    for name in sorted(names or cpu_presets(), key=_figure_order):
        for label, cfg in presets.get(name).runs:
            k = job_key(cfg)
            jobs.setdefault(k, Job(k, label, name, cfg)).uses.append((name, label))
    return sorted(jobs.values(), key=lambda j: j.uses_detector)  # stable: figure order within each group


# ----------------------------------------------------------------------------------------------
# Progress and timing of one job directory
# ----------------------------------------------------------------------------------------------
def finished(run_dir: str) -> bool:
    """protocol.run writes summary.json only once every chunk is done."""
    return os.path.exists(os.path.join(run_dir, "summary.json"))


def chunk_walls(run_dir: str) -> dict[int, dict]:
    """The newest timing record per chunk (a resumed run repeats the chunks after its last checkpoint)."""
    path = os.path.join(run_dir, TIMING)
    out: dict[int, dict] = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:  # a line cut by a kill
                    continue
                out[int(r["chunk"])] = r
    return out


def job_status(job: Job, out: str) -> dict:
    """Episodes done, wall time so far (summed over its resumed runs) and the projected total for the whole job."""
    d = os.path.join(out, "agents", job.dirname)
    walls = chunk_walls(d)
    chunks = plan(job.cfg.protocol)
    n_tests = sum(c.kind == "test" for c in chunks)
    train = [r for r in walls.values() if r["kind"] == "train"]
    tests = [r for r in walls.values() if r["kind"] == "test"]
    eps = sum(r["n"] for r in train)
    wall = sum(r["wall_s"] for r in walls.values())
    cpu = sum(r.get("cpu_s", 0.0) for r in walls.values())
    if finished(d) and not walls:  # adopted from collected tables (`adopt_collected`) without its timing
        state, projected, eps, tests = UNTIMED, None, job.cfg.protocol.episodes, [None] * n_tests
    elif finished(d):
        state, projected = "done", wall
    else:
        state = "running" if walls else "pending"
        projected = None
        if train and tests:  # the rates so far, applied to what is left
            per_ep = sum(r["wall_s"] for r in train) / eps
            per_test = sum(r["wall_s"] for r in tests) / len(tests)
            projected = wall + per_ep * (job.cfg.protocol.episodes - eps) + per_test * (n_tests - len(tests))
    return {
        "job": job.dirname,
        "agent": job.cfg.agent,
        "uses": [f"{p}/{lbl}" for p, lbl in job.uses],
        "detector": job.uses_detector,
        "state": state,
        "episodes": eps,
        "of": job.cfg.protocol.episodes,
        "test_phases": len(tests),
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "projected_s": None if projected is None else round(projected, 1),
        "projected_cpu_s": None if projected is None or not wall else round(projected * cpu / wall, 1),
    }


def _hours(s: float | None) -> str:
    return "?" if s is None else f"{s / 3600:.2f}"


def status_table(rows: list[dict]) -> str:
    """A markdown table of `job_status` rows with the grid's totals (wall: on the loaded machine as it was; CPU:
    the processes' own CPU time, all threads, which the other users' load does not inflate)."""
    cols = ("wall so far", "CPU so far", "projected wall", "projected CPU")
    lines = ["| job | used by | state | episodes | " + " | ".join(f"{c} (h)" for c in cols) + " |"]
    lines.append("|" + " --- |" * (4 + len(cols)))
    for r in rows:
        hours = " | ".join(_hours(r[k]) for k in ("wall_s", "cpu_s", "projected_s", "projected_cpu_s"))
        lines.append(f"| {r['job']} | {', '.join(r['uses'])} | {r['state']} | {r['episodes']} / {r['of']} | {hours} |")
    for key, so_far, what in (("projected_s", "wall_s", "wall"), ("projected_cpu_s", "cpu_s", "CPU")):
        known = [r[key] for r in rows if r[key] is not None]
        if known:
            total = sum(known) + (len(rows) - len(known)) * sum(known) / len(known)
            lines.append(
                f"\nGrid {what}: {_hours(sum(r[so_far] for r in rows))} h so far, projected "
                f"{_hours(total)} h one job at a time ({len(rows) - len(known)} of {len(rows)} jobs without a "
                "projection yet, counted at the mean of the others)"
            )
    return "\n".join(lines)


def preset_table(rows: list[dict]) -> str:
    """Per preset, what its jobs cost if it were trained alone (a shared job counts in every preset that uses it):
    wall and CPU hours summed over its jobs, and how many of them have no timing here (adopted untimed)."""
    per: dict[str, list[dict]] = {}
    for r in rows:
        for use in r["uses"]:
            per.setdefault(use.split("/")[0], []).append(r)
    lines = ["| preset | jobs | done | wall of its timed jobs (h) | CPU of its timed jobs (h) | jobs without timing |"]
    lines.append("|" + " --- |" * 6)
    for name in sorted(per, key=_figure_order):
        rs = per[name]
        timed = [r for r in rs if r["state"] != UNTIMED]
        wall, cpu = (_hours(sum(r[k] for r in timed)) if timed else "-" for k in ("wall_s", "cpu_s"))
        done = sum(r["state"].startswith("done") for r in rs)
        lines.append(f"| {name} | {len(rs)} | {done} | {wall} | {cpu} | {len(rs) - len(timed)} |")
    return "\n".join(lines)


def report(rows: list[dict]) -> str:
    """The per-job table with the grid's totals, then the per-preset one."""
    return status_table(rows) + "\n\n" + preset_table(rows)


# ----------------------------------------------------------------------------------------------
# Results: symlinks per preset, copies of finished tables, figures
# ----------------------------------------------------------------------------------------------
def link_uses(job: Job, out: str) -> None:
    """`<out>/<preset>/<label>` -> `../agents/<job>` for every use, and each preset's preset.json."""
    from cohac_jax.experiment import presets
    from cohac_jax.results import atomic_write_json

    for name, label in job.uses:
        pdir = os.path.join(out, name)
        os.makedirs(pdir, exist_ok=True)
        if not os.path.exists(os.path.join(pdir, "preset.json")):
            p = presets.get(name)
            meta = {"name": p.name, "figure": p.figure, "title": p.title, "labels": [lbl for lbl, _ in p.runs]}
            atomic_write_json(os.path.join(pdir, "preset.json"), meta)
        link = os.path.join(pdir, label)
        if not os.path.lexists(link):
            os.symlink(os.path.join("..", "agents", job.dirname), link)


def _copy_atomic(src: str, dst: str) -> None:
    tmp = dst + ".tmp"
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _gzip_atomic(src: str, dst: str) -> None:
    tmp = dst + ".tmp"
    with open(src, "rb") as fi, open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as fo:
        shutil.copyfileobj(fi, fo)  # mtime 0 (gzip -n): the same table gives the same bytes
    os.replace(tmp, dst)


def _link_atomic(target: str, dst: str) -> None:
    tmp = dst + ".tmp"
    if os.path.lexists(tmp):
        os.remove(tmp)
    os.symlink(target, tmp)
    os.replace(tmp, dst)


def collect(jobs: list[Job], out: str, dest: str, figures: str | None = None) -> list[str]:
    """Copy every finished job's tables to `<dest>/<preset>/<label>/` (preset without the -cpu suffix), and draw
    the figures of every preset whose jobs have all finished into `<figures>/<preset>/`. Returns the presets
    finished.

    A job that several presets share is copied once, into its first use's folder; the other uses get relative
    symlinks to those files: the committed tree stays small enough to travel to a device with the wheels (a shared
    cohac's tables copied five times were 24 of the tree's 29 MB)."""
    from cohac_jax import plots

    done = [j for j in jobs if finished(os.path.join(out, "agents", j.dirname))]
    for j in done:
        first = None
        for name, label in j.uses:
            pdir = os.path.join(dest, name.removesuffix(SUFFIX))
            os.makedirs(os.path.join(pdir, label), exist_ok=True)
            for f in COPIED:
                src = os.path.join(out, "agents", j.dirname, f)
                if not os.path.exists(src):
                    src += ".gz"  # a job adopted from gzipped collected tables
                    if not f.endswith(".csv") or not os.path.exists(src):
                        continue
                packed = f.endswith(".csv") and (src.endswith(".gz") or os.path.getsize(src) > GZIP_ABOVE)
                name_f = f + ".gz" if packed else f
                dst = os.path.join(pdir, label, name_f)
                stale = os.path.join(pdir, label, f if packed else f + ".gz")
                if os.path.lexists(stale):
                    os.remove(stale)
                if first is None:
                    _gzip_atomic(src, dst) if packed and not src.endswith(".gz") else _copy_atomic(src, dst)
                else:
                    _link_atomic(os.path.relpath(os.path.join(first, name_f), os.path.dirname(dst)), dst)
            first = first or os.path.join(pdir, label)
            _copy_atomic(os.path.join(out, name, "preset.json"), os.path.join(pdir, "preset.json"))
    done_uses = {u for j in done for u in j.uses}
    presets = dict.fromkeys(name for j in jobs for name, _ in j.uses)
    complete = [p for p in presets if all(u in done_uses for j in jobs for u in j.uses if u[0] == p)]
    if figures is not None:
        for name in complete:
            short = name.removesuffix(SUFFIX)
            plots.draw_all(os.path.join(dest, short), os.path.join(figures, short))
    return complete


def adopt_collected(jobs: list[Job], out: str, dest: str) -> list[str]:
    """Mark as done every job that `out` has not finished but whose tables `collect` already copied to `dest`
    with the same config (a new machine: `runs/` is gone, the committed tables are not). The tables are copied
    back into the job's directory, so `collect` and the figures read them as before; a job whose collected
    config differs from the preset's now is left to train again. Returns the jobs adopted."""
    adopted = []
    for j in jobs:
        run_dir = os.path.join(out, "agents", j.dirname)
        name, label = j.uses[0]
        src = os.path.join(dest, name.removesuffix(SUFFIX), label)
        if finished(run_dir) or not os.path.exists(os.path.join(src, "summary.json")):
            continue
        try:
            with open(os.path.join(src, "config.json")) as f:
                same = fingerprint(json.load(f)) == fingerprint(j.cfg.to_dict())
        except (OSError, json.JSONDecodeError):
            same = False
        if not same:
            continue
        os.makedirs(run_dir, exist_ok=True)
        # summary.json last: it is what marks the job finished, so an interrupted copy is not taken for done
        for f in sorted(COPIED, key=lambda f: f == "summary.json"):
            for g in (f, f + ".gz") if f.endswith(".csv") else (f,):
                if os.path.exists(os.path.join(src, g)):
                    _copy_atomic(os.path.join(src, g), os.path.join(run_dir, g))
        link_uses(j, out)
        adopted.append(j.dirname)
    return adopted


def write_status(jobs: list[Job], out: str) -> list[dict]:
    from cohac_jax.results import atomic_write_json

    rows = [job_status(j, out) for j in jobs]
    atomic_write_json(os.path.join(out, "grid.json"), {"updated": time.strftime("%Y-%m-%d %H:%M:%S"), "jobs": rows})
    return rows


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------
def run_job(preset: str, label: str, run_dir: str, progress: bool = True) -> None:
    """Train one job (resuming whatever `run_dir` holds), appending one timing line per chunk; `progress`: print a
    line per chunk too (episodes, the newest test success per mode, the detector's live modules)."""
    from cohac_jax import progress as P
    from cohac_jax.experiment import loop, presets

    cfg = dict(presets.get(preset).runs)[label]
    os.makedirs(run_dir, exist_ok=True)
    log = open(os.path.join(run_dir, TIMING), "a")
    last = [time.time(), time.process_time()]  # the first chunk's includes building, restoring and compiling
    shown: dict = {}

    def on_chunk(k, c, m) -> None:
        now, cpu = time.time(), time.process_time()  # process time: all threads, the cost apart from the load
        rec = {"chunk": k, "kind": c.kind, "start": c.start, "n": c.n, "wall_s": round(now - last[0], 2)}
        rec.update(cpu_s=round(cpu - last[1], 2), t=now)
        log.write(json.dumps(rec) + "\n")
        log.flush()
        last[:] = now, cpu
        live = P.live_from_windows(m) if c.kind == "train" else None
        if live is not None:  # a chunk that closed no window in some run keeps the previous count
            shown["live"] = live
        if c.kind == "test":
            shown["test"] = P.test_success(m)
        what = f"episodes {c.start}-{c.start + c.n}" if c.kind == "train" else f"test phase after {c.start}"
        what += f" of {cfg.protocol.episodes}"
        line = " | ".join([f"[{time.strftime('%H:%M:%S')}] {preset}/{label}: {what} in {rec['wall_s']:.0f} s"]
                          + P.status_parts(**shown))  # fmt: skip
        if progress:
            print(line, flush=True)

    try:
        loop.run(cfg, out=run_dir, resume=True, progress=False, on_chunk=on_chunk)
    finally:
        log.close()


def sweep(
    out: str,
    jobs: int = 1,
    collect_to: str | None = None,
    figures: str | None = None,
    names: list[str] | None = None,
    progress: bool = True,
) -> list[str]:
    """Train the grid's jobs, `jobs` processes at a time, in order; returns the jobs that failed. `progress`: the
    jobs print a line per chunk (False: only the start, end and status table of each job)."""
    grid = make_jobs(names)
    os.makedirs(os.path.join(out, "agents"), exist_ok=True)
    lock = _lock(out)  # noqa: F841 (held for the sweep's lifetime: a second sweep of `out` is refused)
    if collect_to is not None:
        adopted = adopt_collected(grid, out, collect_to)
        if adopted:
            print(f"adopted {len(adopted)} jobs finished in {collect_to}: {adopted}", flush=True)
    pending = [j for j in grid if not finished(os.path.join(out, "agents", j.dirname))]
    running: list[tuple[Job, subprocess.Popen]] = []
    failed: list[str] = []
    print(f"grid: {len(grid)} jobs, {len(pending)} to train, {jobs} at a time", flush=True)

    def after_job() -> None:
        rows = write_status(grid, out)
        if collect_to is not None:
            collect(grid, out, collect_to, figures)
        print(report(rows), flush=True)

    def stop(signum, frame) -> None:  # a killed sweep stops its jobs too (each resumes from its last checkpoint)
        for _, proc in running:
            proc.terminate()
        for _, proc in running:
            proc.wait()
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        after_job()
        while pending or running:
            while pending and len(running) < jobs:
                j = pending.pop(0)
                link_uses(j, out)
                run_dir = os.path.join(out, "agents", j.dirname)
                cmd = [sys.executable, "-m", "cohac_jax.grid.cpu_sweep", "job", j.preset, j.label, run_dir]
                cmd += [] if progress else ["--quiet"]
                print(f"[{time.strftime('%H:%M:%S')}] start {j.dirname} (used by {j.uses})", flush=True)
                running.append((j, subprocess.Popen(cmd)))
            time.sleep(2.0)
            for j, proc in list(running):
                if proc.poll() is None:
                    continue
                running.remove((j, proc))
                if proc.returncode != 0:
                    failed.append(j.dirname)
                    print(f"[{time.strftime('%H:%M:%S')}] FAILED {j.dirname} (exit {proc.returncode})", flush=True)
                else:
                    n_done = sum(finished(os.path.join(out, "agents", g.dirname)) for g in grid)
                    stamp = time.strftime("%H:%M:%S")
                    print(f"[{stamp}] done {j.dirname} ({n_done}/{len(grid)} jobs done)", flush=True)
                after_job()
    finally:
        signal.signal(signal.SIGTERM, previous)
    return failed


def main(argv: list[str]) -> None:
    if len(argv) in (4, 5) and argv[0] == "job" and argv[4:] in ([], ["--quiet"]):
        run_job(*argv[1:4], progress=argv[4:] != ["--quiet"])
    elif len(argv) == 2 and argv[0] == "status":
        print(report(write_status(make_jobs(), argv[1])))
    else:
        raise SystemExit("usage: python -m cohac_jax.grid.cpu_sweep job PRESET LABEL RUN_DIR [--quiet] | status OUT")


if __name__ == "__main__":
    main(sys.argv[1:])
