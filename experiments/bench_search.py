"""Search throughput: trials per minute for population batch sizes 1, 8, 32 (`cohac_jax.search`, in memory).

For each batch size B, one search of B trials (the first batch: compiles), then more batches on the same
study (steady state: the compiled programs are reused). Every batch is one population of B settings x the
seeds; the config is the same for every B: `tune_detector.py`'s shrunk quick-preset cohac, with 40 training
episodes. `init s` is the part of a steady batch spent building the initial state (`experiment.programs.init_state`).

    python experiments/bench_search.py                       # B = 1, 8, 32; 2 seeds per trial
    python experiments/bench_search.py --batch-sizes 1,8 --episodes 20 --json runs/bench_search.json
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

import jax
import optuna

import cohac_jax
from cohac_jax.experiment import loop as protocol_loop  # `experiment.loop.run` lives there and calls its init_state
from cohac_jax.experiment import programs

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tune_detector import SPACE, base_config  # noqa: E402


def bench(base: cohac_jax.Config, batch: int, steady_batches: int, seeds: tuple[int, ...]) -> dict:
    init_times: list[float] = []
    real_init = programs.init_state

    def timed_init(agent, cfg):
        t = time.perf_counter()
        state = jax.block_until_ready(real_init(agent, cfg))
        init_times.append(time.perf_counter() - t)
        return state

    protocol_loop.init_state = timed_init
    try:
        storage = optuna.storages.InMemoryStorage()
        kw = dict(objective="matched_accuracy", batch_size=batch, seeds=seeds, storage=storage, study_name=f"b{batch}")
        t0 = time.perf_counter()
        cohac_jax.search(base, SPACE, n_trials=batch, sampler_seed=0, **kw)
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        study = cohac_jax.search(base, SPACE, n_trials=batch * (1 + steady_batches), sampler_seed=0, **kw)
        steady = (time.perf_counter() - t1) / steady_batches
    finally:
        protocol_loop.init_state = real_init
    states = [t.state.name for t in study.trials]
    return {
        "batch_size": batch,
        "runs_per_batch": batch * len(seeds),
        "first_batch_s": round(first, 2),
        "compile_s": round(first - steady, 2),  # the first batch minus a steady one
        "steady_s_per_batch": round(steady, 2),
        "init_s_per_steady_batch": round(sum(init_times[1:]) / max(1, len(init_times) - 1), 2),
        "trials_per_min": round(60 * batch / steady, 1),
        "trials": len(states),
        "failed": states.count("FAIL"),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", default="1,8,32")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--steady-trials", type=int, default=8, help="at least this many steady-state trials per B")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    base = base_config()
    base = base.replace(protocol=base.protocol.replace(episodes=a.episodes, test_every=a.episodes))
    print("$", shlex.join(["python", *sys.argv]))
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
    print(f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} cores; persistent compilation cache: {cache}")
    print(f"config: {base.agent}, {a.episodes} episodes x {base.env.max_actions} steps, {a.seeds} seeds per trial")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    seeds = tuple(range(a.seeds))
    cols = [("B", 4), ("runs", 5), ("first s", 8), ("compile s", 10), ("steady s/batch", 15), ("init s", 7)]
    print(" ".join(f"{c:>{w}}" for c, w in cols), f"{'trials/min':>11}", flush=True)
    records = []
    for b in [int(x) for x in a.batch_sizes.split(",")]:
        r = bench(base, b, max(2, -(-a.steady_trials // b)), seeds)
        records.append(r)
        print(
            f"{b:>4} {r['runs_per_batch']:>5} {r['first_batch_s']:>8.1f} {r['compile_s']:>10.1f} "
            f"{r['steady_s_per_batch']:>15.2f} {r['init_s_per_steady_batch']:>7.2f} {r['trials_per_min']:>11.1f}",
            flush=True,
        )
        assert r["failed"] == 0, r
    if a.json:
        from cohac_jax.results import atomic_write_json

        atomic_write_json(a.json, records)
    return records


if __name__ == "__main__":
    main()
