"""The performance figures of docs/performance.md in one process (meant for one GPU call).

    python experiments/gpu_bench.py --out DIR [--quick] [--first N] [--only KIND[:NAME],...]

Writes DIR/bench.json after every measurement (a killed call keeps what it measured) and prints a line each.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from cohac_jax.bench import training as B
from cohac_jax.results import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a CPU check of the script)")
    ap.add_argument("--first", type=int, default=None, help="only the first N measurements of the plan")
    ap.add_argument(
        "--only",
        default=None,
        help="only these measurements, comma-separated KIND or KIND:NAME (e.g. ant_step,mujoco_c,training:ant)",
    )
    args = ap.parse_args()
    q = args.quick
    ant_a = 20 if q else None  # the CPU check shortens ant episodes
    plan = [
        ("training", dict(name="thesis-pendulum", runs=1, episodes=3)),
        ("training", dict(name="thesis-pendulum", runs=64, episodes=3)),
        ("training", dict(name="reference-pendulum", runs=1, episodes=3)),
        ("ant_step", dict(runs=1)),
        ("mujoco_c", dict()),
        ("ant_step", dict(runs=8 if q else 4096)),
        ("ant_collect", dict(runs=1, actions=10)),
        ("ant_collect", dict(runs=8 if q else 4096, actions=10)),
        # the ant's wall time per training episode at envs_per_run N: one run, N episodes side by side
        *[
            ("training", dict(name="ant", runs=1, episodes=n, envs_per_run=n, update_share=False, max_actions=ant_a))
            for n in ((1, 2) if q else (1, 16, 64))
        ],
        ("test_phase", dict(runs=5, per_mode=5 if q else 50, agent="cohac")),
        ("test_phase", dict(runs=5, per_mode=5 if q else 50, agent="hac")),
        ("training", dict(name="thesis-pendulum", runs=8, episodes=3)),
        ("training", dict(name="reference-pendulum", runs=64, episodes=3)),
        ("training", dict(name="thesis-pendulum", runs=256, episodes=3)),
    ]
    if q:
        plan = [(k, {**a, "runs": min(a["runs"], 2)} if "runs" in a else a) for k, a in plan]
        plan = [(k, a) for k, a in plan if k != "training" or a["runs"] <= 8]
    plan = plan[: args.first] if args.first else plan
    if args.only:
        wanted = set(args.only.split(","))
        plan = [(k, a) for k, a in plan if k in wanted or f"{k}:{a.get('name')}" in wanted]
        if not plan:
            raise SystemExit(f"--only {args.only}: no measurement of the plan matches")
    fns = {
        "training": B.bench_training,
        "test_phase": B.bench_test_phase,
        "ant_step": B.bench_ant_step,
        "ant_collect": B.bench_ant_collect,
        "mujoco_c": B.bench_mujoco_c,
    }
    os.makedirs(args.out, exist_ok=True)
    records, t0 = [], time.time()
    for kind, kw in plan:
        t = time.time()
        try:
            r = fns[kind](**kw)
        except Exception as e:  # e.g. out of memory at the largest run count: record it and go on
            r = {"kind": kind, **kw, "error": f"{type(e).__name__}: {str(e)[:300]}"}
        r["measure_wall_s"] = round(time.time() - t, 1)
        records.append({"kind": kind, **r})
        atomic_write_json(os.path.join(args.out, "bench.json"), records)
        print(json.dumps(records[-1], default=str), flush=True)
    print(f"total {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
