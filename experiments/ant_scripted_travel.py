"""Distance to the goal over one full episode (1000 actions), the scripted ant against random actions, both modes of
torque_sign, seeds 0-3 (not the benchmark's seeds); the same start and goal per seed (`docs/design.md`, session 10).

    PYTHONPATH=src python experiments/ant_scripted_travel.py
"""

import numpy as np

from cohac_jax import ant_streams
from cohac_jax.envs import make_env

env = make_env("ant_reacher")
rows = []
for policy in ("scripted", "random"):
    for mode in (0, 1):
        for seed in range(4):
            d = ant_streams.rollouts(env, "torque_sign", np.array([mode]), seed, policy)
            g = d["goal"][0][:2]
            dist = np.linalg.norm(d["next_obs"][:, :2] - g, axis=1)
            d0 = np.linalg.norm(d["obs"][0, :2] - g)
            hit = len(dist) < env.max_actions or dist[-1] <= 0.5
            rows.append((policy, mode, seed, d0, dist[-1], dist.min(), len(dist), hit))
            print(
                f"{policy:8s} mode {mode} seed {seed}: start {d0:5.2f} m, end {dist[-1]:5.2f} m, "
                f"closest {dist.min():5.2f} m, {len(dist):4d} actions, reached {hit}",
                flush=True,
            )
for policy in ("scripted", "random"):
    for mode in (0, 1):
        r = [x for x in rows if x[0] == policy and x[1] == mode]
        gain = np.mean([x[3] - x[4] for x in r])
        print(
            f"{policy} mode {mode}: mean gain {gain:.2f} m, reached {sum(x[7] for x in r)}/{len(r)}, "
            f"mean actions {np.mean([x[6] for x in r]):.0f}"
        )
