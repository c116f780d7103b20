"""The same training chunk under several XLA_FLAGS settings, each in its own process (flags are read once, at
backend start), as ratios to the first setting.

    python experiments/flag_bench.py --out FILE [--workload thesis-pendulum --runs 1 --episodes 2] \
        --flags= --flags=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUSTOM_CALL,WHILE,CONDITIONAL

Write `--flags=VALUE`: a value starting with "--" is otherwise read as an option. A setting whose process
fails (an unknown flag aborts XLA) is recorded with its error output, not raised.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from cohac_jax.results import atomic_write_json

CHILD = """
import json, sys
from cohac_jax import bench
r = bench.bench_training(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), update_share=False)
print("RESULT " + json.dumps(r))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--workload", default="thesis-pendulum")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--flags", action="append", required=True, help="one XLA_FLAGS setting (repeat)")
    ap.add_argument("--timeout-s", type=float, default=240)
    a = ap.parse_args()
    records = []
    for flags in a.flags:
        env = {**os.environ, "XLA_FLAGS": " ".join(x for x in (os.environ.get("XLA_FLAGS", ""), flags) if x)}
        cmd = [sys.executable, "-c", CHILD, a.workload, str(a.runs), str(a.episodes)]
        try:
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=a.timeout_s)
            lines = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
            rec = json.loads(lines[-1][7:]) if lines else {"error": (p.stderr or p.stdout)[-600:]}
        except subprocess.TimeoutExpired:
            rec = {"error": f"timed out after {a.timeout_s} s"}
        rec["xla_flags"] = flags
        if records and "steps_per_s_per_run" in rec and "steps_per_s_per_run" in records[0]:
            rec["vs_first"] = rec["steps_per_s_per_run"] / records[0]["steps_per_s_per_run"]
        records.append(rec)
        atomic_write_json(a.out, records)
        print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
