"""Where the main job's CPU time goes: per agent, the compile and run CPU time of each compiled program.

    python experiments/main_job_cost.py --agent hac [--seeds 3 --episodes 10 --set hac.updates_per_episode=25]

One agent of the preset (`--preset`, default the main job's), its seeds batched as in `cohac run`: the initial
state (`_init_runs`), two training chunks of `--episodes` episodes (the first compiles the chunk program, the
second is steady state) and two test phases (the first compiles). Each stage's process CPU time (every thread)
and wall time, plus the load average, as one JSON line (appended to `--json` if given). The compilation cache is
whatever JAX_COMPILATION_CACHE_DIR names: point it at an empty folder to measure a clean clone's first run.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from cohac_jax.experiment import presets
from cohac_jax.experiment import programs as P


def _load() -> str:
    return open("/proc/loadavg").read().split()[0]


def measure(preset: str, agent: str, seeds: int, episodes: int, overrides: list[str]) -> dict:
    cfg = dict(presets.get(preset).runs)[agent].replace(seeds=tuple(range(seeds)))
    cfg = presets.apply_overrides(cfg, overrides)
    rec: dict = {"preset": preset, "agent": agent, "seeds": seeds, "episodes": episodes, "set": overrides}
    rec["load_start"] = _load()

    def timed(name, fn):
        c, w = time.process_time(), time.time()
        out = fn()
        rec[name] = {"cpu_s": round(time.process_time() - c, 2), "wall_s": round(time.time() - w, 2)}
        return out

    built = P.build_agent(cfg)
    # committed like `experiment.loop.run`'s state (`shard`): else the second chunk compiles again for a committed one
    state = timed("init", lambda: jax.block_until_ready(P.shard(P.init_state(built, cfg), None)))
    modes = P.training_modes(cfg)
    for i in range(2):
        chunk = P.Chunk("train", i * episodes, episodes)
        state, m = timed(f"train_chunk_{i}", lambda s=state, c=chunk: P.run_chunk(built, cfg, s, c, modes))
    rec["train_mean_length"] = float(np.mean(m["length"]))
    for i in range(2):
        _, m = timed(f"test_phase_{i}", lambda i=i: P.run_chunk(built, cfg, state, P.Chunk("test", 0, i), modes))
    rec["test_mean_length"] = float(np.mean(m["length"]))
    rec["load_end"] = _load()
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="main")
    ap.add_argument("--agent", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=10, help="episodes per timed training chunk")
    ap.add_argument("--set", action="append", default=[], help="SECTION.FIELD=VALUE (repeatable)")
    ap.add_argument("--json", default=None, help="append the record to this file (one JSON object a line)")
    a = ap.parse_args()
    rec = measure(a.preset, a.agent, a.seeds, a.episodes, a.set)
    line = json.dumps(rec)
    print(line)
    if a.json:
        with open(a.json, "a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
