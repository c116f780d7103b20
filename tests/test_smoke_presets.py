"""A preset named `-smoke` trains in at most 3 minutes on a 2-core CPU: checked against the measured table
`docs/results/smoke_presets.json` (`python experiments/smoke_times.py --json docs/results/smoke_presets.json`, every
smoke preset from a cold compile cache). A preset whose tiny variant takes longer names it `-tiny`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cohac_jax.config import ConfigError
from cohac_jax.experiment import presets

TABLE = Path(__file__).resolve().parents[1] / "docs" / "results" / "smoke_presets.json"
LIMIT_S = 180.0


def measured() -> dict[str, dict]:
    return {r["preset"]: r for r in json.loads(TABLE.read_text())["presets"]}


def test_every_smoke_preset_was_measured_within_three_minutes():
    table = measured()
    smoke = [n for n in presets.names() if n.endswith("-smoke")]
    assert smoke
    missing = [n for n in smoke if n not in table]
    assert not missing, f"not in {TABLE.name}: {missing} (run experiments/smoke_times.py --only ...)"
    slow = {n: table[n]["wall_s"] for n in smoke if table[n]["status"] != "ok" or table[n]["wall_s"] > LIMIT_S}
    assert not slow, f"named -smoke but over {LIMIT_S:.0f} s (or not finished) on a 2-core CPU: {slow}"


def test_a_measured_tiny_variant_is_one_that_took_longer():
    table = measured()
    tiny = [n for n in presets.names() if n.endswith("-tiny")]
    assert any(n in table for n in tiny)
    for n in (n for n in tiny if n in table):
        r = table[n]
        assert r["status"] != "ok" or r["wall_s"] > LIMIT_S, f"{n}: measured quick, name it -smoke"


def test_the_smoke_name_of_a_tiny_preset_says_where_it_went():
    with pytest.raises(ConfigError, match="baselines-tiny"):
        presets.get("baselines-smoke")
    assert "baselines-tiny" in presets.names() and "baselines-smoke" not in presets.names()
