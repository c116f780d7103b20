"""One level's minibatch update alone (`bench.training.bench_update_roofline`: the reference workload's bottom level, a
scan of 200 updates on a full random ring, the raveled form `learn` carries) timed in CPU-s of this process instead of
wall seconds, to set beside the CPU-us per update, level and run inside the main job's chunk (`runs_layout_bench.py`).

    python experiments/update_cpu_calibration.py

Measured 2026-12-16: this program at 178.5 us per update (wall, idle 2-core CPU, the params-tree form then).
"""

from __future__ import annotations

import json
import os
import time

from cohac_jax.bench import training as bench


def main() -> None:
    time.perf_counter = time.process_time  # bench's best-of timer: CPU-s of the process (every thread)
    r = bench.bench_update_roofline("reference-pendulum")
    r.update(timer="process_time", load=os.getloadavg()[0])
    print(json.dumps(r))


if __name__ == "__main__":
    main()
