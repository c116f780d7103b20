"""Measurements of the library: training speed, the detector alone on cached transition streams, the streams.

`training` (compiled training chunks timed), `detector` (the `cohac detector-bench` arms), `streams` (the cached
streams of primitive transitions), `ant_streams` (the ant's, from MuJoCo's C engine), `pendulum_physics` (a
controller that knows the physics: what the pendulum's modes allow).
"""

from cohac_jax.bench.streams import StreamSpec, make_stream
from cohac_jax.bench.training import bench_training, workload_config

__all__ = ["bench_training", "make_stream", "StreamSpec", "workload_config"]
