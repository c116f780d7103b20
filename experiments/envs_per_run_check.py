"""Does collecting N episodes per run side by side (`protocol.envs_per_run`) learn as well per episode as N = 1?

    python experiments/envs_per_run_check.py --out DIR [--episodes 800 --n 1,4,16 --seeds 0,1,2]

Plain HAC on the stationary pendulum with the reference workload (2 levels, H = 20, 2 x 64 networks, 100
updates of batch 100 per level per episode, gamma 0.95: cheap enough for a CPU). Test success (50 greedy
episodes) every 100 training episodes, for each N; writes DIR/envs_per_run.json and prints a table.
"""

from __future__ import annotations

import argparse
import os
import time

import cohac_jax
from cohac_jax.bench.training import workload_config
from cohac_jax.results import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=800)
    ap.add_argument("--n", default="1,4,16")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--test-every", type=int, default=100)
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    base = workload_config("reference-pendulum", len(seeds), a.episodes).replace(seeds=tuple(seeds))
    out = {"workload": "reference-pendulum (plain HAC, stationary pendulum)", "seeds": seeds, "runs": {}}
    for n in (int(x) for x in a.n.split(",")):
        cfg = base.replace(
            protocol=base.protocol.replace(
                test_every=a.test_every, test_episodes_per_mode=50, chunk_episodes=a.test_every, envs_per_run=n
            )
        )
        t = time.time()
        r = cohac_jax.train(cfg)
        curve = r.tests.groupby("after_episodes")["success"].mean()
        out["runs"][n] = {
            "wall_s": round(time.time() - t, 1),
            "after_episodes": curve.index.tolist(),
            "success": [round(float(v), 3) for v in curve],
            "final_per_seed": r.summary["final_success"]["per_seed"],
        }
        print(
            f"N={n:>3} wall {out['runs'][n]['wall_s']:>7.1f} s  success by episode: "
            + " ".join(f"{e}:{s:.2f}" for e, s in zip(curve.index, curve, strict=True)),
            flush=True,
        )
        os.makedirs(a.out, exist_ok=True)
        atomic_write_json(os.path.join(a.out, "envs_per_run.json"), out)


if __name__ == "__main__":
    main()
