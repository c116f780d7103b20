"""The runs axis sharded over devices (a 1-D mesh) gives the same results as one device.

Forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=4) must be set before jax starts, so
the sharded run happens in a subprocess."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cohac_jax import protocol
from cohac_jax.config import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import json, sys
import jax
from cohac_jax import protocol
from cohac_jax.config import EnvConfig, HacConfig
from cohac_jax.detector import DetectorConfig
from cohac_jax.protocol import ExperimentConfig, ProtocolConfig

assert len(jax.local_devices()) == 4, jax.local_devices()
cfg = ExperimentConfig(
    agent="cohac",
    env=EnvConfig(modes="torque_sign", max_actions=40, switch_every=3),
    hac=HacConfig(levels=2, horizon=7, hidden=(16,), batch_size=32, updates_per_episode=2, buffer_episodes=3),
    detector=DetectorConfig(max_modules=2, known_modes=2, window=15, batch_size=10, warmup_windows=1),
    protocol=ProtocolConfig(episodes=6, test_every=3, test_episodes_per_mode=2, chunk_episodes=3),
    seeds=(0, 1, 2, 3),
)
out = {}
for devices in (4, 1):
    r = protocol.run(cfg, out=f"{sys.argv[1]}/d{devices}", progress=False, devices=devices)
    leaf = r["state"].agent.levels[0].actor
    sh = jax.tree_util.tree_leaves(leaf)[0].sharding
    out[devices] = {"summary_devices": r["summary"]["devices"], "n_shards": len(sh.device_set)}
print(json.dumps(out))
"""


def test_sharded_runs_equal_single_device(tmp_path):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stderr[-3000:]
    info = json.loads(p.stdout.strip().splitlines()[-1])
    # the state really lives on 4 / 2 / 1 devices
    assert info["4"] == {"summary_devices": 4, "n_shards": 4}
    assert info["1"] == {"summary_devices": 1, "n_shards": 1}
    for table in ("train", "tests", "windows"):
        base = pd.read_csv(tmp_path / "d1" / f"{table}.csv")
        assert len(base)
        for d in (4,):
            other = pd.read_csv(tmp_path / f"d{d}" / f"{table}.csv")
            assert list(other.columns) == list(base.columns)
            num = base.select_dtypes("number").columns
            np.testing.assert_allclose(other[num].to_numpy(float), base[num].to_numpy(float), rtol=1e-4, atol=1e-5)


def test_runs_sharding_choices():
    assert protocol.runs_sharding(5) is None  # one local device here: nothing to shard
    with pytest.raises(ConfigError, match="devices"):
        protocol.runs_sharding(4, devices=0)
    with pytest.raises(ConfigError, match="devices"):
        protocol.runs_sharding(4, devices=99)
