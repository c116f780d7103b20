"""Per-primitive-step cost of one training chunk, for comparing code versions in one GPU call (issue 16).

    PYTHONPATH=OLD/src python experiments/gpu_step_ab.py --label old --out FILE
    PYTHONPATH=src     python experiments/gpu_step_ab.py --label new --k 1,4 --out FILE

Times `bench._time_chunk` of the thesis workload (3-level cohac) at each run count and, where the code has
`hac.steps_per_iteration`, at each k; appends one JSON line per record to FILE. Uses only what both versions have.
"""

from __future__ import annotations

import argparse
import json
import time

from cohac_jax import bench as B


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--label", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--runs", default="1")
    ap.add_argument("--k", default="1", help="steps per loop iteration (new code only)")
    ap.add_argument("--episodes", type=int, default=3)
    a = ap.parse_args()
    for runs in (int(r) for r in a.runs.split(",")):
        for k in (int(x) for x in a.k.split(",")):
            cfg = B.workload_config("thesis-pendulum", runs, a.episodes)
            if k != 1:
                cfg = cfg.replace(hac=cfg.hac.replace(steps_per_iteration=k))
            t = time.time()
            compile_s, secs, steps, eps = B._time_chunk(cfg)
            rec = {
                "label": a.label,
                "device": B._device(),
                "runs": runs,
                "k": k,
                "compile_s": round(compile_s, 2),
                "chunk_s": secs,
                "steps_per_run": steps / runs,
                "us_per_step": 1e6 * secs / (steps / runs),
                "process_item_s": round(time.time() - t, 1),
            }
            print(json.dumps(rec), flush=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
