"""The main job's update step: CPU cost vs minibatch size, in one process.

    python experiments/batch_cost_bench.py --out runs/batch_cost.json [--agents hac,cohac] [--batches 100,200,400,800]

For each agent of the main preset and each `hac.batch_size`, `hac.learning.learn_runs` of the preset's 3 runs on
full random rings (every module trains: the dearest case; `--one-module` for one module per run), `--updates`
update steps per call, jitted once per batch size; then the calls alternate over batch sizes, `--reps` times.
Reported: CPU seconds of this process (every thread) per update step (all levels, all runs), min and median, and
each batch's cost relative to batch 100 (per update and per sample). The load average is recorded: on the shared
machine the absolute figures are inflated, the ratios are what to read.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
from module_update_bench import random_rings

from cohac_jax import results
from cohac_jax.bench import training as bench
from cohac_jax.experiment import presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.hac import learning as hac_learning


def _setup(agent_name: str, batch: int, updates: int, one_module: bool):
    cfg = dict(presets.get("main").runs)[agent_name]
    cfg = presets.apply_overrides(cfg, [f"hac.batch_size={batch}", f"hac.updates_per_episode={updates}"])
    agent = protocol.build_agent(cfg)
    h = agent.hac
    state = random_rings(protocol.init_state(agent, cfg).agent)
    runs = len(cfg.run_seeds)
    trains = tuple(
        jax.nn.one_hot(jnp.arange(runs) % lv.n_modules, lv.n_modules, dtype=bool)
        if one_module and lv.n_modules > 1
        else jnp.ones((runs, lv.n_modules), bool)
        for lv in h.levels
    )
    keys = jax.random.split(jax.random.PRNGKey(3), runs)
    fn = jax.jit(lambda s, t, k: hac_learning.learn_runs(h, s, t, k))
    c = time.process_time()
    jax.block_until_ready(fn(state, trains, keys))
    return fn, (state, trains, keys), time.process_time() - c, runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--agents", default="hac,cohac")
    ap.add_argument("--batches", default="100,200,400,800")
    ap.add_argument("--updates", type=int, default=25, help="update steps per timed call")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--one-module", action="store_true")
    a = ap.parse_args()
    batches = [int(x) for x in a.batches.split(",")]
    out = {"device": bench._device(), "load_start": os.getloadavg()[0], "updates": a.updates, "rows": []}
    for name in a.agents.split(","):
        setups = {b: _setup(name, b, a.updates, a.one_module) for b in batches}
        times: dict = {b: [] for b in batches}
        for _ in range(a.reps):
            for b, (fn, args, _, _) in setups.items():
                c = time.process_time()
                jax.block_until_ready(fn(*args))
                times[b].append((time.process_time() - c) / a.updates)
        base = statistics.median(times[batches[0]])
        for b in batches:
            med = statistics.median(times[b])
            row = {
                "agent": name,
                "batch": b,
                "runs": setups[b][3],
                "compile_and_first_cpu_s": round(setups[b][2], 2),
                "cpu_s_per_update_min": min(times[b]),
                "cpu_s_per_update_median": med,
                "per_update_vs_first": med / base,
                "per_sample_vs_first": med / base * batches[0] / b,
            }
            out["rows"].append(row)
            print(
                f"{name:6} batch {b:4}: {med * 1e3:6.2f} ms per update step (median; min {min(times[b]) * 1e3:.2f}), "
                f"{row['per_update_vs_first']:.2f}x batch {batches[0]}'s per update, "
                f"{row['per_sample_vs_first']:.2f}x per sample",
                flush=True,
            )
    out["load_end"] = os.getloadavg()[0]
    results.atomic_write_json(a.out, out)


if __name__ == "__main__":
    main()
