"""The detector's spawn behaviour at full size, a population of detector settings in one program.

    python experiments/detector_population.py --out DIR [--episodes 100 --switch 60 --seeds 0,2]

The fig5_3 CoHAC config (SPEC networks and updates) for a short protocol: mode 0 for `--switch` training
episodes, then mode 1. For every setting and seed: the episode of each spawn (a module going live), whether
one happened inside the first mode block (premature), and the detector's matched accuracy. Writes
DIR/population.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cohac_jax
from cohac_jax.results import atomic_write_json

SETTINGS = [
    {},
    {"detector.warmup_windows": 60},
    {"detector.warmup_windows": 60, "detector.phi": 0.4},
    {"detector.phi": 0.4},
    {"detector.lr": 1e-3},
    {"detector.lr": 1e-3, "detector.warmup_windows": 60},
    {"detector.sigma": 1.0},
    {"detector.sigma": 1.0, "detector.warmup_windows": 60, "detector.phi": 0.4},
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--switch", type=int, default=60)
    ap.add_argument("--seeds", default="0,2")
    ap.add_argument("--settings", default=None, help="indices into SETTINGS, comma-separated (default all)")
    a = ap.parse_args()
    settings = SETTINGS if a.settings is None else [SETTINGS[int(i)] for i in a.settings.split(",")]
    base = cohac_jax.presets.get("fig5_3").runs[0][1]
    assert base.agent == "cohac"
    cfg = base.replace(
        env=base.env.replace(switch_every=a.switch),
        protocol=base.protocol.replace(episodes=a.episodes, test_every=a.episodes, test_episodes_per_mode=0),
        seeds=tuple(int(s) for s in a.seeds.split(",")),
    )
    t = time.time()
    res = cohac_jax.train(cfg, population=settings)
    out = []
    for k, r in enumerate(res.settings()):
        w = r.windows
        per_seed = []
        for seed, g in w.groupby("seed"):
            spawns = g[g["spawned"].astype(bool)]["episode"].tolist()
            per_seed.append(
                {"seed": int(seed), "spawn_episodes": spawns, "premature": any(e < a.switch for e in spawns)}
            )
        out.append(
            {
                "setting": settings[k],
                "matched_accuracy": r.summary.get("detector_matched_accuracy"),
                "per_seed": per_seed,
            }
        )
        print(json.dumps(out[-1]), flush=True)
    os.makedirs(a.out, exist_ok=True)
    atomic_write_json(
        os.path.join(a.out, "population.json"),
        {
            "config": "fig5_3 cohac",
            "episodes": a.episodes,
            "switch": a.switch,
            "wall_s": time.time() - t,
            "results": out,
        },
    )
    print(f"wall {time.time() - t:.0f} s")


if __name__ == "__main__":
    main()
