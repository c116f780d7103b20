"""The main job's cohac over many seeds and candidate settings in one compiled program per shape group: which
setting fails in fewest seeds (a seed fails when CoHAC ends below 0.8 test success in some mode).

    python experiments/main_job_population.py --out DIR [--seeds 24] [--episodes 1200] [--matmul float32]

Every candidate runs with the action-response detector (`spawn_test = "action"`, `close_at_episode_end`),
which removes the thesis detector's premature and missing spawns; the candidates differ in learning. Writes
DIR/population.json: per candidate and test phase, per seed, the success in each mode and the count of
seeds that pass (>= 0.8 in every mode). On a GPU `--matmul float32` keeps the CPU's matmul precision.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import cohac_jax
from cohac_jax.experiment.presets import get
from cohac_jax.results import atomic_write_json

CANDIDATES = {
    "action": {},
    "action_lr3e-4": {"hac.actor_lr": 3e-4, "hac.critic_lr": 3e-4},
    "action_actor_lr3e-4": {"hac.actor_lr": 3e-4},
    "action_noise0.05": {"hac.noise": 0.05},
    "action_gamma0.98": {"hac.gamma": 0.98},
}


def per_seed(tests) -> dict:
    out = {}
    for after, g in tests.groupby("after_episodes"):
        m = g.pivot_table(index="run", columns="mode", values="success")
        ok = (m >= 0.8).all(axis=1)
        out[int(after)] = {"pass": int(ok.sum()), "seeds": int(len(m)), "per_seed": np.round(m.to_numpy(), 3).tolist()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--episodes", type=int, default=1200)
    ap.add_argument("--matmul", default=None)
    ap.add_argument("--smoke", action="store_true", help="the main-smoke preset (a CPU check of this script)")
    ap.add_argument("--target-networks", action="store_true", help="also the candidates with target networks")
    a = ap.parse_args()
    cfg = dict(get("main-smoke" if a.smoke else "main").runs)["cohac"]
    cfg = cfg.replace(
        seeds=tuple(range(a.seeds)),
        protocol=cfg.protocol.replace(episodes=a.episodes, chunk_episodes=min(100, a.episodes)),
        detector=cfg.detector.replace(spawn_test="action", close_at_episode_end=True),
        hac=cfg.hac.replace(matmul_precision=a.matmul),
    )
    groups = {"": cfg}
    if a.target_networks:
        groups["tn"] = cfg.replace(hac=cfg.hac.replace(target_networks=True))
    record = {"seeds": a.seeds, "episodes": a.episodes, "device": None, "candidates": {}}
    for tag, base in groups.items():
        t = time.time()
        names = list(CANDIDATES)
        res = cohac_jax.train(
            base, out=os.path.join(a.out, tag or "plain"), progress=False, population=[CANDIDATES[n] for n in names]
        )
        for n, part in zip(names, res.settings(), strict=True):
            record["candidates"][f"{tag}_{n}" if tag else n] = per_seed(part.tests)
        record[f"wall_s_{tag or 'plain'}"] = round(time.time() - t, 1)
        import jax

        record["device"] = str(jax.devices()[0].device_kind)
        atomic_write_json(os.path.join(a.out, "population.json"), record)
        for n, v in record["candidates"].items():
            print(n, {k: f"{x['pass']}/{x['seeds']}" for k, x in v.items()}, flush=True)


if __name__ == "__main__":
    main()
