"""Fingerprints are what resumes and `cohac sweep --cpu`'s job keys compare: none may change silently.

`tests/data/preset_fingerprints.json` holds, for every preset's every run, `fingerprint(cfg.to_dict())` and the
fingerprint of its canonical config (`experiment.agents.canonical`, what `cohac grid` and the CPU sweep key on), as
main's code computed them before `checkpoint.NEUTRAL_FIELDS` existed. A change to a preset or a config field that
alters one is deliberate: regenerate with `python tests/test_fingerprint.py --write` and say so in the commit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cohac_jax import checkpoint
from cohac_jax.checkpoint import fingerprint
from cohac_jax.experiment import presets
from cohac_jax.experiment.agents import canonical
from cohac_jax.experiment.config import ExperimentConfig

GOLDEN = Path(__file__).parent / "data" / "preset_fingerprints.json"


def current() -> dict[str, list[str]]:
    out = {}
    for name in presets.names():
        for label, cfg in presets.get(name).runs:
            canon = canonical(cfg) if isinstance(cfg, ExperimentConfig) else cfg
            out[f"{name}/{label}"] = [fingerprint(cfg.to_dict()), fingerprint(canon.to_dict())]
    return out


def test_every_preset_run_keeps_its_fingerprint():
    golden, now = json.loads(GOLDEN.read_text()), current()
    missing = sorted(set(golden) - set(now))
    changed = sorted(k for k in golden if k in now and now[k] != golden[k])
    assert not missing and not changed, f"runs gone: {missing[:5]}; fingerprints changed: {changed[:5]}"


def test_a_field_at_its_neutral_value_is_not_hashed(monkeypatch):
    d = ExperimentConfig(agent="hac").to_dict()
    before = fingerprint(d)
    monkeypatch.setitem(checkpoint.NEUTRAL_FIELDS, ("detector", "new_field"), (1, 2))
    monkeypatch.setitem(checkpoint.NEUTRAL_FIELDS, ("detector", "new_flag"), False)
    neutral = {**d, "detector": {**d["detector"], "new_field": (1, 2), "new_flag": False}}
    assert fingerprint(neutral) == before  # tuples compare as their JSON lists
    for other in ((1, 3), None, 0):
        assert fingerprint({**d, "detector": {**d["detector"], "new_field": other}}) != before
    assert fingerprint({**d, "detector": {**d["detector"], "new_flag": 0}}) != before  # a bool is not a number
    assert fingerprint({**d, "detector": {**d["detector"], "new_flag": True}}) != before


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        pytest.exit("usage: python tests/test_fingerprint.py --write")
    GOLDEN.write_text(json.dumps(current(), indent=1, sort_keys=True) + "\n")
