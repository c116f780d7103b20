"""One preset agent trained for a population of settings x the preset's seeds, in one program, resumable.

    python experiments/population_run.py --preset fig5_3 --agent cohac --out DIR \
        --setting '{}' --setting '{"detector.sigma": 1.0}' [--episodes N] [--resume]

Results and checkpoints go to DIR (DIR/group-g per group of shape-changing settings, see `cohac_jax.train`);
rerun with --resume after an interruption. At the end, DIR/population.json holds each setting's summary.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cohac_jax
from cohac_jax.results import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", required=True)
    ap.add_argument("--agent", required=True, help="an agent or variant label of the preset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--setting", action="append", required=True, help="a JSON dict of SECTION.FIELD -> value")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args()
    preset = cohac_jax.presets.get(a.preset)
    labels = dict(preset.runs)
    if a.agent not in labels:
        raise SystemExit(f"--agent {a.agent!r}: preset {a.preset} has {list(labels)}")
    cfg = labels[a.agent]
    if a.episodes:
        cfg = cfg.replace(protocol=cfg.protocol.replace(episodes=a.episodes))
    population = [json.loads(s) for s in a.setting]
    t = time.time()
    res = cohac_jax.train(cfg, out=a.out, resume=a.resume, progress=False, population=population)
    summary = {
        "preset": a.preset,
        "agent": a.agent,
        "wall_s_this_process": time.time() - t,
        "settings": [
            {"setting": s, "summary": part.summary} for s, part in zip(population, res.settings(), strict=True)
        ],
    }
    atomic_write_json(os.path.join(a.out, "population.json"), summary)
    print(json.dumps(summary, default=str)[:2000])


if __name__ == "__main__":
    main()
