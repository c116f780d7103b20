"""CPU time of the random ant stream: session 9's step loop against one `mujoco.rollout` per episode, the same
episodes, interleaved, checked equal (on a loaded CPU compare the ratio only; `docs/design.md`, session 10).

    PYTHONPATH=src python experiments/ant_stream_speed.py
"""

import sys
import time

import numpy as np

sys.path.insert(0, "tests")  # the step-loop reference lives in tests/test_ant_streams.py
from test_ant_streams import _loop_rollouts  # noqa: E402

from cohac_jax import ant_streams  # noqa: E402
from cohac_jax.envs import make_env  # noqa: E402

env = make_env("ant_reacher", 1000)
tl, tr = [], []
for rep in range(3):
    t = time.process_time()
    a = _loop_rollouts(env, "torque_sign", np.array([0]), seed=rep)
    tl.append(time.process_time() - t)
    t = time.process_time()
    b = ant_streams.rollouts(env, "torque_sign", np.array([0]), seed=rep)
    tr.append(time.process_time() - t)
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
print("CPU s per 1000-action episode: loop", np.round(tl, 2), "rollout", np.round(tr, 2))
print("ratio", round(sum(tl) / sum(tr), 3))
