"""What packing agents into one program buys: a preset's agents trained alone, one program each, against the same
agents packed into one program (`experiment.packing.pack`), one training chunk each, in one process.

    python experiments/packing_bench.py --preset fig5_3 --agents cohac,cohac_action [--seeds 5] [--episodes 5]
        [--json FILE]

For each program: compile seconds and the steady seconds of a chunk of `--episodes` training episodes per run
after a warm-up chunk (`bench.training.time_chunk`), with its primitive steps. Printed: the packed chunk's
seconds against the sum of the agents' own (the grid's cost one program after another on one device), as a ratio.
A packed chunk's episodes last as long as its longest run's: early in training every episode runs the whole
budget, so this measures the packing's cost where it is largest relative to the work.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from cohac_jax.bench.training import time_chunk
from cohac_jax.experiment import packing, presets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="fig5_3")
    ap.add_argument("--agents", default="cohac,cohac_action")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    runs = dict(presets.get(a.preset).runs)
    labels = a.agents.split(",")
    cfgs = []
    for label in labels:
        c = runs[label].replace(seeds=tuple(range(a.seeds)))
        cfgs.append(c.replace(protocol=c.protocol.replace(episodes=a.episodes, test_every=a.episodes)))
    packed = packing.pack(cfgs)  # fails here, before any compile, if the agents cannot share a program
    rows = []
    for name, cfg in [*zip(labels, cfgs, strict=True), ("packed", packed)]:
        t = time.perf_counter()
        compile_s, secs, steps, episodes = time_chunk(cfg)
        rows.append(
            dict(program=name, runs=cfg.runs, compile_s=compile_s, chunk_s=secs, steps=steps, episodes=episodes)
        )
        print(
            f"{name:>14}: {cfg.runs:3d} runs, compile {compile_s:6.1f} s, chunk {secs:7.2f} s "
            f"({steps / secs:,.0f} steps/s), {time.perf_counter() - t:.0f} s in all",
            flush=True,
        )
    alone = sum(r["chunk_s"] for r in rows[:-1])
    ratio = rows[-1]["chunk_s"] / alone
    print(f"packed / alone summed: {ratio:.2f} ({rows[-1]['chunk_s']:.2f} s against {alone:.2f} s)")
    out = dict(
        device=f"{jax.default_backend()}:{jax.devices()[0].device_kind}",
        preset=a.preset,
        agents=labels,
        seeds=a.seeds,
        episodes=a.episodes,
        rows=rows,
        packed_over_alone=ratio,
        command="python experiments/packing_bench.py "
        + " ".join(
            f"--{k} {v}"
            for k, v in (("preset", a.preset), ("agents", a.agents), ("seeds", a.seeds), ("episodes", a.episodes))
        ),
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
