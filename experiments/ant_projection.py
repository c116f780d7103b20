"""The ant's wall time per training episode at envs_per_run N, and the projected cost of a full ant run.

    python experiments/ant_projection.py --out FILE [--n 1,16,64] [--max-actions A] [--wide-runs R --wide-actions A]

One run of the fig5_4 cohac agent at SPEC size (3 levels, 3 x 128 networks, 40 x 1024 updates per level per
episode, 1000-action budget), one timed training chunk of N episodes collected side by side (`envs_per_run`
= N) after a warm-up chunk. The 3000-episode training wall time is projected as 3000 / N chunks; an untrained
agent's episodes run to the action budget, so that is an upper bound (trained agents end episodes sooner).
At N = 1 the same chunk is also timed without updates, which gives the cost per action of the agent acting
alone: the thesis protocol's 15 test phases x 2 modes x 200 greedy episodes are projected from it (upper
bound again, every episode at the budget). With --wide-runs R, the ant's env step and the cohac agent acting are
also timed against raw `mjx.step` at R runs (the 80% target at 4096 runs; `bench.training.bench_ant_step`,
`bench.training.bench_ant_collect`). FILE is rewritten after each measurement.
"""

from __future__ import annotations

import argparse
import time

from cohac_jax.bench import training as B
from cohac_jax.results import atomic_write_json

EPISODES, TEST_EPISODES = 3000, 15 * 2 * 200


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", default="1,16,64", help="envs_per_run values, comma-separated")
    ap.add_argument("--max-actions", type=int, default=None, help="shorter episodes (a quick check only)")
    ap.add_argument("--wide-runs", type=int, default=None, help="also time the ant step and acting at R runs")
    ap.add_argument("--wide-actions", type=int, default=2, help="actions per run in those timings")
    a = ap.parse_args()
    records = []
    if a.wide_runs:
        for fn in (B.bench_ant_step, B.bench_ant_collect):
            t = time.time()
            r = {"kind": fn.__name__, **fn(a.wide_runs, actions=a.wide_actions)}
            r["measure_wall_s"] = time.time() - t
            records.append(r)
            atomic_write_json(a.out, records)
            print({k: v for k, v in r.items() if not k.endswith("compile_s")}, flush=True)
    for n in (int(x) for x in a.n.split(",")):
        t = time.time()
        r = B.bench_training("ant", 1, n, envs_per_run=n, max_actions=a.max_actions, update_share=(n == 1))
        r = {"kind": "bench_training", **r}
        chunk_s = r["wall_s"]
        r["projected_train_3000_s"] = EPISODES / n * chunk_s
        if n == 1 and r.get("update_share") is not None:
            per_step_acting = (1.0 - r["update_share"]) / r["steps_per_s_per_run"]
            budget = a.max_actions or 1000
            r["acting_s_per_action"] = per_step_acting
            r["projected_tests_s_sequential"] = TEST_EPISODES * budget * per_step_acting
        r["measure_wall_s"] = time.time() - t
        records.append(r)
        atomic_write_json(a.out, records)
        tests = r.get("projected_tests_s_sequential")
        print(
            f"N={n}: chunk of {r['episodes']} episodes ({r['steps_per_s_per_run'] * chunk_s:.0f} actions) in "
            f"{chunk_s:.1f} s; 3000 training episodes ~ {r['projected_train_3000_s'] / 3600:.2f} h"
            + (f"; tests ~ {tests / 3600:.2f} h" if tests is not None else ""),
            flush=True,
        )


if __name__ == "__main__":
    main()
