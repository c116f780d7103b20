"""Is `lax.map` over runs of the minibatch updates bit-identical to today's vmap on the test suite's tiny runs?

    python experiments/map_updates_identity.py

`tests/test_step_identical.py`'s tiny 3-level HAC and 2-level CoHAC runs (2 seeds batched), trained and tested with
`hac.learn_runs` replaced by `runs_layout_bench.learn_runs_map`, against that test's recorded digests: prints how many
leaves differ and the first few paths (session 7 found 9 of 135 for this HAC with its own `lax.map` form).
"""

from __future__ import annotations

import json
import os
import sys

import jax

from cohac_jax import hac

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(HERE, "..", "tests"), HERE]

import test_step_identical as T  # noqa: E402
from runs_layout_bench import learn_runs_map  # noqa: E402


def main() -> None:
    hac.learn_runs = learn_runs_map  # `train_episode` looks `learn_runs` up when the chunk is traced
    with open(T.PATH) as f:
        want = json.load(f)["digests"]
    for agent in T.AGENTS:
        jax.clear_caches()
        got = T.digests(agent)
        differ = [p for p in want[agent] if got.get(p) != want[agent][p]]
        print(f"{agent}: {len(differ)} of {len(want[agent])} leaves differ {differ[:6]}", flush=True)


if __name__ == "__main__":
    main()
