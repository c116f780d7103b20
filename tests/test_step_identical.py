"""Speed changes to the acting loop keep every result bit for bit (HOUSE rule: identical where the math is unchanged).

`tests/data/step_digests.json` holds a digest of every leaf (by path) of the final training state, the training
metrics and one test phase's metrics of tiny runs of several agents, written by this file at the commit named in it,
before the acting loop's speed changes (batched random draws, packed episode rows, unrolled pendulum substeps, several
steps per loop iteration): `python tests/test_step_identical.py --write --at COMMIT` runs this file on that commit's
`src` (git archive). A change that alters the math on purpose regenerates it and says why.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from cohac_jax import protocol
from cohac_jax.config import EnvConfig, HacConfig
from cohac_jax.detector import DetectorConfig
from cohac_jax.protocol import ExperimentConfig, ProtocolConfig

PATH = os.path.join(os.path.dirname(__file__), "data", "step_digests.json")
AGENTS = ("hac", "cohac")  # 3-level plain HAC; 2-level cohac with its detector and moduled level


def tiny(agent: str, **hac) -> ExperimentConfig:
    levels = 3 if agent == "hac" else 2
    return ExperimentConfig(
        agent=agent,
        env=EnvConfig(modes="torque_sign", max_actions=60, switch_every=2),
        hac=HacConfig(
            levels=levels,
            horizon=4,
            hidden=(16,),
            batch_size=16,
            updates_per_episode=2,
            buffer_episodes=2,
            **hac,
        ),
        detector=DetectorConfig(max_modules=2, known_modes=2, window=15, batch_size=10, warmup_windows=1),
        protocol=ProtocolConfig(episodes=4, test_every=4, test_episodes_per_mode=2, chunk_episodes=4),
        seeds=(0, 1),
    )


# leaves the state gained after the recorded commit, per agent: path -> the commit that added it (not compared)
ADDED_LEAVES = {
    "cohac": {"state.tracker.loss_scale": "67ca4e1: the detector's window loss scale (detector.normalise = window)"},
}


def leaf_digests(name: str, tree) -> dict[str, str]:
    """Path -> digest of dtype, shape and bytes, for every leaf of `tree` (paths prefixed by `name`)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        h = hashlib.sha256(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
        out[name + jax.tree_util.keystr(path)] = h.hexdigest()[:16]
    return out


def digests(agent: str, **hac) -> dict[str, str]:
    cfg = tiny(agent, **hac)
    a = protocol.build_agent(cfg)
    state = protocol.init_state(a, cfg)
    modes = np.asarray(protocol.training_modes(cfg))
    state, train_m = protocol.train_chunk(a, cfg.env.modes, 1, state, modes)
    test_m = protocol.test_phase(a, cfg.env.modes, cfg.env.n_modes, 2, False, state, protocol.test_keys(cfg, 0))
    return {**leaf_digests("state", state), **leaf_digests("train", train_m), **leaf_digests("test", test_m)}


@pytest.mark.parametrize(("agent", "steps_per_iteration"), [("hac", 1), ("cohac", 1), ("cohac", 3)])
def test_training_and_testing_are_bit_identical_to_the_recorded_digests(agent, steps_per_iteration):
    with open(PATH) as f:
        want = json.load(f)["digests"][agent]
    # 3 steps per loop iteration: a finished run stands still, so the extra steps at an episode's end change nothing
    got = digests(agent, steps_per_iteration=steps_per_iteration)
    assert sorted(set(got) - set(want)) == sorted(ADDED_LEAVES.get(agent, {})), "leaves added or lost"
    differ = [p for p in want if got.get(p) != want[p]]
    assert not differ, f"{len(differ)} of {len(want)} leaves differ from the recorded commit's: {differ[:6]}"


def test_matmul_precision_is_validated_and_reaches_the_compiled_program():
    from cohac_jax import hac as H
    from cohac_jax.config import ConfigError

    with pytest.raises(ConfigError, match="matmul_precision"):
        HacConfig(matmul_precision="fp16")
    with pytest.raises(ConfigError, match="steps_per_iteration"):
        HacConfig(steps_per_iteration=0)
    assert H.matmul_precision(HacConfig()) == H.MATMUL_DEFAULTS[jax.default_backend()]
    cfg = tiny("hac", matmul_precision="bfloat16")
    a = protocol.build_agent(cfg)
    state = jax.eval_shape(lambda: protocol.init_state(a, cfg))  # lowering needs the state's shapes only
    modes = np.asarray(protocol.training_modes(cfg))[:, :1]
    text = protocol.train_chunk.lower(a, cfg.env.modes, 1, state, modes).as_text()
    # every matmul of the program (acting, updates) carries the bfloat16 algorithm
    dots = [ln for ln in text.splitlines() if "stablehlo.dot_general" in ln]
    assert dots and all("lhs_precision_type = bf16" in ln for ln in dots)


def _write(commit: str) -> None:
    out = {"commit": commit, "jax": jax.__version__, "digests": {a: digests(a) for a in AGENTS}}
    with open(PATH + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(PATH + ".tmp", PATH)


def _write_at(commit: str) -> None:
    """Run `_write` in a subprocess on `commit`'s src (its package, this file's harness)."""
    import tempfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = lambda *a: subprocess.run(["git", "-C", root, *a], check=True, capture_output=True).stdout
    commit = git("rev-parse", commit).decode().strip()
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["tar", "-x", "-C", tmp], input=git("archive", commit, "src"), check=True)
        env = {**os.environ, "PYTHONPATH": os.path.join(tmp, "src")}
        subprocess.run([sys.executable, os.path.abspath(__file__), "--write-as", commit], env=env, check=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--write"]:
        # --write: this checkout's code; --write --at COMMIT: that commit's code (the reference before a speed change)
        if sys.argv[2:3] == ["--at"]:
            _write_at(sys.argv[3])
        else:
            _write(subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip())
    elif sys.argv[1:2] == ["--write-as"]:
        _write(sys.argv[2])
