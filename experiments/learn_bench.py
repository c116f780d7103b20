"""The reference workload's training chunk with `hac.learn`'s fast form against its plain form, in one process.

Both programs are `protocol.train_chunk` of `bench.workload_config("reference-pendulum", R, E)` (what
`cohac bench --workload reference-pendulum --runs R` times), compiled once with `learn_plain` (the code before
session 7, as revision e8bce60 kept it) and once with `hac_learning.learn`. (Session 7's `--seq`, `learn` under
`COHAC_SEQUENTIAL_UPDATES=1`, went with that knob in session 8: not adopted.) Each is warmed up by one
chunk from the same initial state; the warm states are compared leaf by leaf (plain vs fast must be equal); then
the same warm state is trained again, variants alternating, `--reps` times (min and median reported). `--torch DIR`
times the public PyTorch HAC port's pendulum once per run count in the same process's run (DIR's `bench_ref.py`;
the port's files live outside this repository, see docs/performance.md) with `--torch-python`.

    python experiments/learn_bench.py --out runs/learn_bench.json --runs 1,5 --reps 5 \
        --torch /work/wt/perf/runs/torch_ref --torch-python /work/wt/perf/runs/torchvenv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np
from module_update_bench import old_learning

from cohac_jax import bench, hac_learning, protocol


def _compile(cfg, agent, modes, learn):
    fast = hac_learning.learn
    hac_learning.learn = learn  # `learn_runs` looks `learn` up when the chunk is traced
    try:
        jax.clear_caches()
        state = protocol.init_state(agent, cfg)
        return protocol.train_chunk.lower(agent, cfg.env.modes, 1, state, modes).compile()
    finally:
        hac_learning.learn = fast


def _torch(directory: str, python: str, episodes: int) -> float:
    p = subprocess.run([python, "bench_ref.py", "1", str(episodes)], cwd=directory, capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RECORD ")]
    if p.returncode or not line:
        raise RuntimeError(f"bench_ref.py failed ({p.returncode}): {p.stderr[-2000:]}")
    return float(dict(kv.split("=") for kv in line[-1].split()[2:])["steps_per_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--runs", default="1,5")
    ap.add_argument("--episodes", type=int, default=2, help="training episodes per chunk")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--torch", default=None)
    ap.add_argument("--torch-python", default="python")
    ap.add_argument("--torch-episodes", type=int, default=3)
    a = ap.parse_args()
    out = {"device": bench._device(), "episodes": a.episodes, "results": []}

    def save() -> None:
        with open(a.out + ".tmp", "w") as f:
            json.dump(out, f, indent=1)
        os.replace(a.out + ".tmp", a.out)

    variants = {"plain": old_learning("e8bce60").learn_plain, "fast": hac_learning.learn}
    for n in [int(x) for x in a.runs.split(",")]:
        cfg = bench.workload_config("reference-pendulum", n, a.episodes)
        agent = protocol.build_agent(cfg)
        modes = jnp.asarray(protocol.training_modes(cfg))
        compiled, warm, times, steps = {}, {}, {}, {}
        for name, learn in variants.items():
            t = time.perf_counter()
            compiled[name] = _compile(cfg, agent, modes, learn)
            print(f"runs {n} {name}: compiled in {time.perf_counter() - t:.1f} s", flush=True)
            warm[name] = jax.block_until_ready(compiled[name](protocol.init_state(agent, cfg), modes)[0])
        leaves = {k: jax.tree_util.tree_leaves(v) for k, v in warm.items()}
        same = {
            k: sum(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves["plain"], v, strict=True))
            for k, v in leaves.items()
        }
        for _ in range(a.reps):
            for name, c in compiled.items():
                state = jax.tree_util.tree_map(jnp.copy, warm[name])  # the chunk donates its state
                jax.block_until_ready(state)
                t = time.perf_counter()
                _, m = c(state, modes)
                jax.block_until_ready(m)
                times.setdefault(name, []).append(time.perf_counter() - t)
                steps[name] = int(np.asarray(m["length"]).sum())
        torch_s = _torch(a.torch, a.torch_python, a.torch_episodes) if a.torch else None
        for name in compiled:
            best, med = min(times[name]), statistics.median(times[name])
            r = {
                "runs": n,
                "variant": name,
                "leaves_differing_from_plain": same[name],
                "of_leaves": len(leaves["plain"]),
                "steps": steps[name],
                "min_s": best,
                "median_s": med,
                "steps_per_s_per_run": steps[name] / best / n,
                "speedup_vs_plain_min": min(times["plain"]) / best * steps[name] / steps["plain"],
                "speedup_vs_plain_median": statistics.median(times["plain"]) / med * steps[name] / steps["plain"],
                "torch_steps_per_s": torch_s,
            }
            out["results"].append(r)
            vs = f", {r['steps_per_s_per_run'] / torch_s:.1f}x the PyTorch port ({torch_s:.0f})" if torch_s else ""
            print(
                f"runs {n} {name:8}: {r['steps_per_s_per_run']:7.0f} steps/s per run, {r['speedup_vs_plain_min']:.2f}x "
                f"plain (min; median {r['speedup_vs_plain_median']:.2f}x), {same[name]} of {len(leaves['plain'])} "
                f"leaves differ from plain{vs}",
                flush=True,
            )
        save()


if __name__ == "__main__":
    main()
