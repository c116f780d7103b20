"""What packing agents into one program buys: a preset's agents trained alone, one program each, against the same
agents packed into one program (`experiment.packing.pack`), in one process.

    python experiments/packing_bench.py --preset fig5_3 --agents cohac,cohac_action [--seeds 5] [--episodes 2]
        [--reps 5] [--json FILE]

Each program is compiled and runs a warm-up chunk of `--episodes` training episodes per run; then `--reps` rounds
each run every program's next chunk in turn, timed. The packed program's runs train exactly as the programs alone
(`tests/test_grid.py`), so every round does the same work both ways. Printed: compile seconds, each program's chunk
seconds (min and median over rounds) and the packed program's seconds against the alone ones' sum, per round (the
median of those ratios): the grid's cost one program after another on one device. A packed chunk's episodes last
as long as its longest run's: early in training every episode runs the whole budget.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import numpy as np

from cohac_jax.bench.training import compiled_chunk
from cohac_jax.experiment import packing, presets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="fig5_3")
    ap.add_argument("--agents", default="cohac,cohac_action")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    runs = dict(presets.get(a.preset).runs)
    labels = a.agents.split(",")
    cfgs = []
    for label in labels:
        c = runs[label].replace(seeds=tuple(range(a.seeds)))
        episodes = a.episodes * (a.reps + 1)
        cfgs.append(
            c.replace(protocol=c.protocol.replace(episodes=episodes, test_every=episodes, chunk_episodes=a.episodes))
        )
    packed = packing.pack(cfgs)  # fails here, before any compile, if the agents cannot share a program
    names = [*labels, "packed"]
    progs = {}
    for name, cfg in zip(names, [*cfgs, packed], strict=True):
        progs[name] = list(compiled_chunk(cfg))
        print(f"{name:>14}: {cfg.runs:3d} runs, compile {progs[name][3]:6.1f} s", flush=True)
    secs: dict[str, list[float]] = {n: [] for n in names}
    steps: dict[str, list[int]] = {n: [] for n in names}
    for _ in range(a.reps):
        for name in names:
            compiled, modes, state, _ = progs[name]
            t = time.perf_counter()
            state, m = compiled(state, modes)
            jax.block_until_ready(m)
            secs[name].append(time.perf_counter() - t)
            steps[name].append(int(np.asarray(m["length"]).sum()))
            progs[name][2] = state
    ratios = [secs["packed"][r] / sum(secs[n][r] for n in labels) for r in range(a.reps)]
    rows = []
    for name, cfg in zip(names, [*cfgs, packed], strict=True):
        row = dict(program=name, runs=cfg.runs, compile_s=progs[name][3], chunk_s=secs[name], steps=steps[name])
        rows.append(row)
        print(
            f"{name:>14}: chunk min {min(secs[name]):7.3f} s, median {statistics.median(secs[name]):7.3f} s "
            f"({sum(steps[name]) / sum(secs[name]):,.0f} steps/s)",
            flush=True,
        )
    ratio = statistics.median(ratios)
    each = ", ".join(f"{r:.2f}" for r in ratios)
    print(f"packed / alone summed, median of {a.reps} rounds: {ratio:.2f} (rounds {each})")
    out = dict(
        device=f"{jax.default_backend()}:{jax.devices()[0].device_kind}",
        load_avg_1min=os.getloadavg()[0],
        preset=a.preset,
        agents=labels,
        seeds=a.seeds,
        episodes=a.episodes,
        reps=a.reps,
        rows=rows,
        packed_over_alone_per_round=ratios,
        packed_over_alone=ratio,
        command="python experiments/packing_bench.py "
        + " ".join(
            f"--{k} {v}"
            for k, v in (
                ("preset", a.preset),
                ("agents", a.agents),
                ("seeds", a.seeds),
                ("episodes", a.episodes),
                ("reps", a.reps),
            )
        ),
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
