"""What quick-smoke's runs cost to compile with 3 levels (the preset's) and with 2 (its smoke table's since
session 10): CPU-s of the first `cohac_jax.train` of one agent (2 seeds) in a fresh process, cold disk cache, at the
test suite's optimisation level (docs/design.md, "Session 10").

    python experiments/smoke_levels_probe.py LEVELS AGENT_INDEX     # AGENT_INDEX 0: cohac, 1: hac
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile

os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"  # what tests/conftest.py sets for the suite

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp())  # cold: nothing to load

import cohac_jax  # noqa: E402


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(levels: int, agent: int) -> None:
    cfg = cohac_jax.presets.get("quick-smoke").runs[agent][1]
    cfg = cfg.replace(hac=cfg.hac.replace(levels=levels), seeds=(0, 1))
    c0 = cpu_s()
    cohac_jax.train(cfg)
    c1 = cpu_s()
    cohac_jax.train(cfg.replace(seeds=(2, 3)))  # the same programs again: what running them costs
    c2 = cpu_s()
    print(f"levels={levels} agent={cfg.agent} first {c1 - c0:.1f} CPU-s, again {c2 - c1:.1f} CPU-s", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
