"""Checkpoints of the whole program state with orbax-checkpoint.

A checkpoint after chunk k holds the batched TrainState (networks, optimiser states, replay rings,
detector, RNG keys, counters) and a small JSON record (chunk index, config fingerprint). orbax
writes to a temporary directory and renames it when finished, so an interrupted save never looks
like a checkpoint; on top of that we store a fingerprint of the config and refuse a checkpoint made
for a different one, and a checkpoint that fails to restore is reported, not silently skipped.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

PyTree = Any


class CheckpointError(RuntimeError):
    pass


# orbax's save of one CheckpointManager, started from two threads of a process within milliseconds (`cohac grid`
# runs one job per thread), timed out waiting for its own barrier key ('awaitable_signals_contract_N/
# step_directory_creation'; seen 2026-12-16): its signalling is per process, not per manager. Saves are serialised.
_ORBAX = threading.RLock()


def _pack(tree: PyTree) -> PyTree:
    """orbax refuses zero-size arrays (e.g. the goal field of a goal-free DDPG buffer): store 1 element."""
    return jax.tree_util.tree_map(lambda x: jnp.zeros((1,), x.dtype) if x.size == 0 else x, tree)


def _unpack(restored: PyTree, like: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda r, x: x if x.size == 0 else r, restored, like)


# Config fields added after runs existed, with their neutral value (the one that computes what the config did before
# the field existed). A field at its neutral value is dropped before hashing, so adding a field does not change any
# existing run's fingerprint (resumes and `cohac sweep --cpu`'s job keys stay valid). A new field goes here, with
# the value that leaves every computation as it was; tests/test_fingerprint.py pins every preset's fingerprints.
NEUTRAL_FIELDS: dict[tuple[str, str], Any] = {
    ("env", "mode_table"): None,  # a named mode set: as before mode tables existed
    ("env", "switch_steps"): 0,  # modes switch between episodes only
    ("env", "drift"): "off",  # no drift
    ("env", "drift_steps"): 0,
    ("env", "physics"): "thesis",  # the ant's thesis model (envs/ant_reacher.py PHYSICS), the only one before
    ("detector", "spawn_test"): "thesis",  # the thesis's window test (detector.action: the other)
    ("detector", "action_rho"): 0.5,
    ("detector", "action_rows"): (),  # every obs row (the action-response test's rows)
    ("detector", "action_min_rows"): 0,  # the action-response test reads every window, however short
    ("detector", "action_gain_floor"): 0.0,  # rho's denominator without a floor
    ("hac", "lr_decay_updates"): 0,  # constant learning rates
    ("hac", "lr_final"): 0.1,  # read only with a decay
    ("hac", "layer_norm"): "off",  # HAC's plain MLPs
}


def _same(a: Any, b: Any) -> bool:
    """JSON values equal, a bool never equal to a number (False == 0 in Python)."""
    return isinstance(a, bool) == isinstance(b, bool) and a == b


def fingerprint(config_dict: dict) -> str:
    """What must match for a checkpoint to be resumable: the config, except host-side slicing and fields added later
    that sit at their neutral value (`NEUTRAL_FIELDS`)."""
    d = json.loads(json.dumps(config_dict, default=list))
    for host_side in ("chunk_episodes", "test_parallel"):  # how the protocol executes, not what it computes
        d.get("protocol", {}).pop(host_side, None)
    for (section, name), value in NEUTRAL_FIELDS.items():
        sec, value = d.get(section), json.loads(json.dumps(value, default=list))  # tuples as the dict holds them
        if isinstance(sec, dict) and name in sec and _same(sec[name], value):
            sec.pop(name)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


class Checkpointer:
    def __init__(self, directory: str, keep: int = 2):
        self.directory = os.path.abspath(directory)
        with _ORBAX:
            self.manager = ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
            )

    def save(self, step: int, state: PyTree, meta: dict) -> None:
        args = ocp.args.Composite(state=ocp.args.StandardSave(_pack(state)), meta=ocp.args.JsonSave(meta))
        with _ORBAX:
            self.manager.save(step, args=args)
            self.manager.wait_until_finished()

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def restore(self, step: int, like: PyTree, expect_fingerprint: str) -> tuple[PyTree, dict]:
        """Restore checkpoint `step` into the structure of `like`; raise CheckpointError if it is corrupt
        or was made for another config."""
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _pack(like))
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises several types for a damaged directory
            raise CheckpointError(f"checkpoint {step} in {self.directory} is unreadable: {e}") from e
        if meta.get("fingerprint") != expect_fingerprint:
            raise CheckpointError(
                f"checkpoint {step} in {self.directory} was made for a different config "
                f"(fingerprint {meta.get('fingerprint')} != {expect_fingerprint}); refusing to resume"
            )
        try:
            state = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            raise CheckpointError(f"checkpoint {step} in {self.directory} is corrupt: {e}") from e
        return _unpack(state["state"], like), meta

    def close(self) -> None:
        with _ORBAX:
            self.manager.close()
