"""The one-rollout random ant episodes against session 9's cached seed files (made by the step loop): the first 2
episodes of seed 100 and the first 11 of seed 101 (mode 0's block and mode 1's first episode) must equal them byte
for byte (`docs/design.md`, session 10).

    PYTHONPATH=src python experiments/ant_stream_identity.py [CACHE_DIR]
"""

import sys

import jax
import numpy as np

from cohac_jax import ant_streams
from cohac_jax.detector_bench import StreamSpec
from cohac_jax.envs import make_env, mode_schedule

cache = sys.argv[1] if len(sys.argv) > 1 else "/work/main/runs/detector_bench"
spec = StreamSpec.parse("ant_reacher/torque_sign:random", switch_every=10)
env = make_env("ant_reacher")
for seed, n_ep in ((100, 2), (101, 11)):
    # the benchmark's schedule (`detector_streams._generate`): 6 blocks of 10 episodes, cyclic
    m = np.asarray(mode_schedule(jax.random.PRNGKey(seed + 7919), 60, 10, 2, "cyclic"))[:n_ep]
    d = ant_streams.rollouts(env, "torque_sign", m, seed)
    c = np.load(f"{cache}/{spec.key()}_{seed}.npz")
    n = len(d["mode"])
    same = {k: c[k][:n].tobytes() == d[k].tobytes() and c[k].dtype == d[k].dtype for k in c.files}
    print(seed, "episodes", n_ep, "modes", m.tolist(), "steps", n, "identical:", same, flush=True)
