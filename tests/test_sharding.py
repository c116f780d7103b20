"""The runs axis sharded over devices (a 1-D mesh) gives the same results as one device.

Forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=4) must be set before jax starts, so
the sharded run happens in a subprocess."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest
from test_protocol import tiny

from cohac_jax.config import ConfigError
from cohac_jax.experiment import loop
from cohac_jax.experiment import programs as protocol

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# test_protocol's tiny cohac (2 runs), whose programs the suite compiles anyway: the one-device run happens here,
# in the test's process (its XLA flags, one device, are no part of what a program computes), the sharded one in
# a process with 4 forced host devices, where the 2 runs go to a mesh of the largest device count dividing them
SCRIPT = r"""
import json, sys
import jax
sys.path.insert(0, sys.argv[2])
from test_protocol import tiny
from cohac_jax.experiment import loop

assert len(jax.local_devices()) == 4, jax.local_devices()
r = loop.run(tiny(chunk=5), out=f"{sys.argv[1]}/sharded", progress=False, devices=4)
sh = jax.tree_util.tree_leaves(r["state"].agent.levels[0].actor)[0].sharding
print(json.dumps({"summary_devices": r["summary"]["devices"], "n_shards": len(sh.device_set)}))
"""


def test_sharded_runs_equal_single_device(tmp_path):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path), os.path.join(ROOT, "tests")],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    # the state really lives on 2 devices there, on 1 here
    assert json.loads(p.stdout.strip().splitlines()[-1]) == {"summary_devices": 2, "n_shards": 2}
    one = loop.run(tiny(chunk=5), out=str(tmp_path / "one"), progress=False)
    assert one["summary"]["devices"] == 1
    assert len(jax.tree_util.tree_leaves(one["state"].agent.levels[0].actor)[0].sharding.device_set) == 1
    for table in ("train", "tests", "windows"):
        base = pd.read_csv(tmp_path / "one" / f"{table}.csv")
        assert len(base)
        other = pd.read_csv(tmp_path / "sharded" / f"{table}.csv")
        assert list(other.columns) == list(base.columns)
        num = base.select_dtypes("number").columns
        np.testing.assert_allclose(other[num].to_numpy(float), base[num].to_numpy(float), rtol=1e-4, atol=1e-5)


def test_runs_sharding_choices():
    assert protocol.runs_sharding(5) is None  # one local device here: nothing to shard
    with pytest.raises(ConfigError, match="devices"):
        protocol.runs_sharding(4, devices=0)
    with pytest.raises(ConfigError, match="devices"):
        protocol.runs_sharding(4, devices=99)
