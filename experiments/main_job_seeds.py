"""The main job's configuration, measured over many seeds: one process per agent, then the table.

    python experiments/main_job_seeds.py train --preset main --seeds 10 --out runs/main10   # background it
        [--set hac.batch_size=400 --set hac.updates_per_episode=25]   # a candidate setting, every agent
    python experiments/main_job_seeds.py table --out runs/main10 --md docs/results/main_job_seeds.md

`train` starts `cohac train --preset P --agent A --seeds N` for every agent of the preset side by side (as
`cohac run` does), niced, and logs each one's wall time, CPU time and the load average (`uptime`) at its start
and end to <out>/timing.json; `--resume` continues after a kill. `table` writes, per agent and mode, the mean
test success with its 95% t-interval over seeds after every test phase, the detector's matched accuracy and
switch delays (`cohac_jax.main_job`), and the timing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from cohac_jax import metrics as M
from cohac_jax.experiment import main_job, presets
from cohac_jax.results import atomic_write_json, atomic_write_text, load


def _load() -> str:
    return open("/proc/loadavg").read().split()[0]


def train(preset: str, seeds: int, out: str, resume: bool, nice: int, overrides: list[str] = ()) -> None:
    p = presets.get(preset)
    labels = [lbl for lbl, _ in p.runs]
    os.makedirs(out, exist_ok=True)
    procs = {}
    for lbl in labels:
        cmd = ["nice", "-n", str(nice), sys.executable, "-m", "cohac_jax.cli", "train", "--preset", preset]
        cmd += ["--agent", lbl, "--seeds", str(seeds), "--out", out, "--no-progress", *(["--resume"] if resume else [])]
        cmd += [x for o in overrides for x in ("--set", o)]
        log = open(os.path.join(out, f"{lbl}.log"), "a")
        procs[lbl] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), time.time(), _load())
    timing = {}
    while procs:
        for lbl, (proc, t0, load0) in list(procs.items()):
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)  # the child's own CPU time comes with its exit
            if pid == 0:
                continue
            timing[lbl] = {
                "rc": os.waitstatus_to_exitcode(status),
                "wall_s": round(time.time() - t0, 1),
                "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
                "load_start": load0,
                "load_end": _load(),
            }
            del procs[lbl]
        time.sleep(1)
    atomic_write_json(os.path.join(out, "preset.json"), {"name": p.name, "figure": p.figure, "labels": labels})
    atomic_write_json(os.path.join(out, "timing.json"), timing)


def table(out: str, md: str | None) -> dict:
    rows, record = [], {}
    for lbl, d in main_job.agent_dirs(out).items():
        r = load(d)
        t = r["tests"]
        n_modes = int(t["mode"].max() + 1)
        per = {}
        for after, g in t.groupby("after_episodes"):
            per[int(after)] = {}
            for mode, gm in g.groupby("mode"):
                mean, half = M.t_interval(gm.groupby("run")["success"].mean().to_numpy())
                per[int(after)][int(mode)] = (round(float(mean), 3), round(float(half), 3))
        rec = {"success": per, "seeds": int(t["run"].nunique()), "wall_s": r["summary"].get("wall_s")}
        if "steps_module_1" in r["train"]:
            rec["detector"] = main_job.detector_quality(r["train"], r["windows"], n_modes)
        record[lbl] = rec
        for after, modes in per.items():
            cells = " | ".join(f"{m:.2f} +- {h:.2f}" for m, h in modes.values())
            rows.append(f"| {lbl} | {after} | {cells} |")
    timing_file = os.path.join(out, "timing.json")
    record["timing"] = json.load(open(timing_file)) if os.path.exists(timing_file) else None
    if md:
        n_modes = max(
            len(m) for r in record.values() if isinstance(r, dict) and "success" in r for m in r["success"].values()
        )
        head = "| agent | after episodes | " + " | ".join(f"mode {m}" for m in range(n_modes)) + " |"
        lines = [head, "|" + " --- |" * (2 + n_modes), *rows, ""]
        for lbl, rec in record.items():
            if isinstance(rec, dict) and "detector" in rec:
                q = rec["detector"]
                lines.append(
                    f"- {lbl} detector: matched accuracy {q['matched_accuracy']:.3f} (per seed "
                    f"{', '.join(f'{a:.3f}' for a in q['matched_accuracy_per_seed'])}); switch delay median "
                    f"{q['delay_median']:.0f}, max {q['delay_max']:.0f} windows over {q['switches']} changes, "
                    f"{q['missed']} missed"
                )
        lines.append(f"- timing: `{json.dumps(record['timing'])}`")
        atomic_write_text(md, "\n".join(lines) + "\n")
        atomic_write_json(os.path.splitext(md)[0] + ".json", record)
    return record


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--preset", default="main")
    t.add_argument("--seeds", type=int, default=10)
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--nice", type=int, default=10)
    t.add_argument("--set", action="append", default=[], help="SECTION.FIELD=VALUE for every agent (repeatable)")
    s = sub.add_parser("table")
    s.add_argument("--out", required=True)
    s.add_argument("--md", default=None)
    a = ap.parse_args()
    if a.cmd == "train":
        train(a.preset, a.seeds, a.out, a.resume, a.nice, a.set)
    else:
        print(json.dumps(table(a.out, a.md), indent=1, default=str))


if __name__ == "__main__":
    main()
