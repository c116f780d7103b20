"""Copy the small records of a (possibly still running) results directory into the repository.

    python experiments/snapshot_run.py RUN_DIR OUT_DIR [--upto EPISODES]

OUT_DIR gets config.json, tests.csv (test phases after at most EPISODES training episodes), report.json and
report.md (`cohac_jax.grid.report`'s rows and table over those phases) and spawns.json: per run, the
episodes at which the detector spawned a module and how many episodes each module was active per block of
`switch_every` episodes. Checkpoints, train.csv and windows.csv stay behind (large).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

import numpy as np

from cohac_jax import results as R
from cohac_jax.grid import report as report_runs


def spawns(d: dict, upto: int) -> dict:
    cfg, train, windows = d["config"], d["train"], d["windows"]
    every = cfg["env"]["switch_every"]
    train = train[train["episode"] < upto]
    out = []
    for run in sorted(train["run"].unique()):
        tr = train[train["run"] == run]
        w = windows[(windows["run"] == run) & (windows["episode"] < upto)]
        blocks = {}
        for b in range(0, upto, every):
            part = tr[(tr["episode"] >= b) & (tr["episode"] < b + every)]
            if len(part):
                mode = int(part["true_mode"].iloc[0])
                counts = part["active_module"].value_counts().sort_index()
                blocks[f"{b}-{b + every - 1} (mode {mode})"] = {str(k): int(v) for k, v in counts.items()}
        out.append(
            {
                "run": int(run),
                "setting": int(tr["setting"].iloc[0]) if "setting" in tr else 0,
                "seed": int(tr["seed"].iloc[0]),
                "spawn_episodes": [int(e) for e in w.loc[w["spawned"].astype(bool), "episode"]],
                "episodes_by_active_module_per_block": blocks,
                "train_success_last_50": float(np.mean(tr.sort_values("episode")["success"].iloc[-50:])),
            }
        )
    return {"episodes_done": upto, "runs": out}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("out_dir")
    ap.add_argument("--upto", type=int, default=None, help="only test phases after at most this many episodes")
    a = ap.parse_args()
    d = R.load(a.run_dir)
    done = int(d["train"]["episode"].max()) + 1 if len(d["train"]) else 0
    upto = a.upto or int(d["tests"]["after_episodes"].max())
    if upto > done:
        raise SystemExit(f"--upto {upto}: the run has only {done} episodes")
    os.makedirs(a.out_dir, exist_ok=True)
    shutil.copyfile(os.path.join(a.run_dir, "config.json"), os.path.join(a.out_dir, "config.json"))
    tests = d["tests"][d["tests"]["after_episodes"] <= upto]
    R.atomic_write_text(os.path.join(a.out_dir, "tests.csv"), tests.to_csv(index=False))
    # the report over the same prefix of the run's tables
    prefix = {**d, "tests": tests}
    for name in ("train", "windows"):
        prefix[name] = d[name][d[name]["episode"] < upto]
    rows = report_runs.rows_of(prefix, os.path.basename(os.path.normpath(a.run_dir)))
    R.atomic_write_json(os.path.join(a.out_dir, "report.json"), rows)
    R.atomic_write_text(os.path.join(a.out_dir, "report.md"), report_runs.table(rows) + "\n")
    R.atomic_write_text(os.path.join(a.out_dir, "spawns.json"), json.dumps(spawns(d, upto), indent=1) + "\n")
    print(report_runs.table(rows))


if __name__ == "__main__":
    main()
