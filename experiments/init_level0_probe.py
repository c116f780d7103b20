"""`protocol._init_runs` at XLA's backend optimisation level 0 with an explicit fused multiply-add in the output layers'
init, against main's form at the default level: compile CPU-s and leaves differing (session 8; not adopted).

    JAX_COMPILATION_CACHE_DIR=$(mktemp -d) python experiments/init_level0_probe.py cohac

The main job's agent (3 seeds); each variant compiled in this process after `jax.clear_caches()`. The default level
contracts the old `uniform * 6e-3 - 3e-3` into a fused multiply-add in these programs, but not in every program
(docs/performance.md, session 8), which is why the route is a proposal.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax import networks, presets
from cohac_jax import protocol as P


def main() -> None:
    cfg = dict(presets.get("main").runs)[sys.argv[1]].replace(seeds=(0, 1, 2))
    agent = P.build_agent(cfg)
    hac_hp, det_hp = P.run_hypers(cfg)
    seeds = jnp.asarray(cfg.run_seeds)

    def compiled(opts: dict):
        jax.clear_caches()
        t = time.process_time()
        c = jax.jit(P._init_runs.__wrapped__, static_argnums=(0,)).lower(agent, seeds, hac_hp, det_hp).compile(opts)
        return time.process_time() - t, jax.tree_util.tree_leaves(c(seeds, hac_hp, det_hp))

    fma = lambda key, shape, dtype=jnp.float32: jax.lax.fma(
        jax.random.uniform(key, shape, dtype), jnp.asarray(6e-3, dtype), jnp.asarray(-3e-3, dtype)
    )
    out = {"main's form, default level": compiled({})}
    networks._shifted = lambda init: fma  # `MLP` reads the module global when traced
    out["explicit fma, level 0"] = compiled({"xla_backend_optimization_level": 0})
    ref = out["main's form, default level"][1]
    for name, (cpu_s, leaves) in out.items():
        d = sum(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(ref, leaves, strict=True))
        print(f"{name}: compile {cpu_s:.1f} CPU-s, {d} of {len(ref)} leaves differ", flush=True)


if __name__ == "__main__":
    main()
