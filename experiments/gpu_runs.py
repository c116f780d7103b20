"""Train several preset agents side by side on one machine (e.g. one GPU), each in its own process.

A job is PRESET:AGENT, or PRESET:AGENT:LABEL:OVERRIDES (comma-separated `--set` overrides for that job only,
its results under DIR/PRESET-LABEL).

    python experiments/gpu_runs.py --out DIR --limit-s 560 fig5_3:cohac fig5_3:hac fig5_6:oracle ...
    python experiments/gpu_runs.py --out DIR fig5_3:cohac:tuned:detector.phi=0.4,detector.warmup_windows=60

Each job is `cohac train --preset P --agent A --no-checkpoint --out DIR/P` (tables only: they are rewritten
after every chunk, so a job stopped at the time limit leaves the longest prefix it ran). Every process gets
an equal share of GPU memory. Extra `--set` overrides apply to every job. DIR/jobs.json records each job's
command, exit status, wall time and how many training episodes its tables hold.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import pandas as pd


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--limit-s", type=float, default=560)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("jobs", nargs="+", help="PRESET:AGENT[:LABEL:OVERRIDES]")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    procs = []
    t0 = time.time()
    for job in a.jobs:
        preset, agent, *extra = job.split(":")
        label, own = (extra[0], extra[1].split(",")) if extra else ("", [])
        name = preset + ("-smoke" if a.smoke else "")
        folder = f"{preset}-{label}" if label else preset
        cmd = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", name, "--agent", agent]
        cmd += ["--no-checkpoint", "--no-progress", "--out", os.path.join(a.out, folder)]
        for s in own:
            cmd += ["--set", s]
        if a.seeds:
            cmd += ["--seeds", str(a.seeds)]
        if a.episodes:
            cmd += ["--episodes", str(a.episodes)]
        for s in a.sets:
            cmd += ["--set", s]
        log = open(os.path.join(a.out, f"{folder}-{agent}.log"), "w")
        procs.append((job, folder, agent, cmd, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)))
    records = []
    for job, preset, agent, cmd, p in procs:
        left = max(1.0, a.limit_s - (time.time() - t0))
        try:
            rc = p.wait(timeout=left)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                rc = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = p.wait()
            rc = f"stopped at the time limit ({rc})"
        train = os.path.join(a.out, preset, agent, "train.csv")
        has = os.path.exists(train) and os.path.getsize(train) > 1
        eps = int(pd.read_csv(train)["episode"].max()) + 1 if has else 0
        records.append(
            {"job": job, "cmd": " ".join(cmd[1:]), "rc": rc, "wall_s": round(time.time() - t0, 1), "episodes": eps}
        )
        print(json.dumps(records[-1]), flush=True)
    with open(os.path.join(a.out, "jobs.json"), "w") as f:
        json.dump(records, f, indent=2)


if __name__ == "__main__":
    main()
