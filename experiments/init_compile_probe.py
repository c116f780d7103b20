"""`protocol._init_runs`' compile under XLA compile options that should leave its values alone: compile CPU-s and
leaves differing from the default compile, on the main job's agents and on the small program that broke session 8's
level-0 route.

    JAX_COMPILATION_CACHE_DIR=$(mktemp -d) python experiments/init_compile_probe.py --out runs/init_probe.json \
        [--programs hac,cohac,oracle,level16] [--options disable_expensive]

Programs: the main job's `_init_runs` per agent (3 seeds), `drawsN` / `lecunN` (N uniform / lecun-normal (64, 64)
draws, each its own key: what a compile costs per draw; `v` in front: vmapped over 3 seeds' keys), and `level16`: one
level's `vmap(LevelNets.init)` over 3 keys with hidden (16, 16) (session 8: 1 ulp apart at level 0). Each compiled in
this process after `jax.clear_caches()` with the default options, then with each option set
(`jax.stages.Lowered.compile(options)`); the outputs compared leaf by leaf with the default's. The init program runs
once per job, so only its compile counts.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax import bench, presets, results
from cohac_jax import protocol as P

OPTIONS = {
    "default": {},
    "disable_expensive": {"xla_llvm_disable_expensive_passes": True},
    # not a compile option in jaxlib 0.12.1 ("No such compile option"): XLA_FLAGS only, i.e. a process of its own
    # "no_unroll": {"xla_cpu_disable_loop_unrolling": True},
}


def programs(names: list[str]) -> dict:
    """name -> (jitted fn, args) to lower."""
    out = {}
    for name in names:
        if name.lstrip("v").startswith(("draws", "lecun")):  # N uniform / lecun-normal (64, 64) draws, own keys
            n = int(name.lstrip("v")[5:])
            keys = jax.random.split(jax.random.PRNGKey(0), n)
            draw = jax.random.uniform if "draws" in name else jax.nn.initializers.lecun_normal()
            fn = lambda ks, n=n, draw=draw: [draw(ks[j], (64, 64)) for j in range(n)]
            if name.startswith("v"):  # vmapped over 3 seeds' keys, as `_init_runs` is
                fn, keys = jax.vmap(fn), jax.vmap(lambda k, n=n: jax.random.split(k, n))(jax.random.split(keys[0], 3))
            out[name] = (jax.jit(fn), (keys,))
            continue
        if name == "level16":
            from cohac_jax import hac_structure
            from cohac_jax.config import HacConfig
            from cohac_jax.envs import make_env

            h = hac_structure.build(make_env("pendulum", 200), HacConfig(levels=2, hidden=(16, 16)))
            nets = h.levels[0].nets
            keys = jax.random.split(jax.random.PRNGKey(0), 3)
            out[name] = (jax.jit(jax.vmap(nets.init)), (keys,))
            continue
        cfg = dict(presets.get("main").runs)[name]
        agent = P.build_agent(cfg)
        hac_hp, det_hp = P.run_hypers(cfg)
        fn = jax.jit(lambda s, h, d, agent=agent: P._init_runs.__wrapped__(agent, s, h, d))
        out[name] = (fn, (jnp.asarray(cfg.run_seeds), hac_hp, det_hp))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--programs", default="hac,cohac,oracle,level16")
    ap.add_argument("--options", default="disable_expensive")
    a = ap.parse_args()
    rec: dict = {"device": bench._device(), "load_start": os.getloadavg()[0], "rows": []}
    for name, (fn, args) in programs(a.programs.split(",")).items():
        ref = None
        for opt in ["default", *filter(None, a.options.split(","))]:
            jax.clear_caches()
            t = time.process_time()
            c = fn.lower(*args).compile(OPTIONS[opt] or None)
            cpu_s = time.process_time() - t
            leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(c(*args))]
            ref = leaves if ref is None else ref
            d = sum(not np.array_equal(x, y) for x, y in zip(ref, leaves, strict=True))
            row = {"program": name, "options": opt, "compile_cpu_s": round(cpu_s, 2), "leaves": len(ref), "differ": d}
            print(row, flush=True)
            rec["rows"].append(row)
    rec["load_end"] = os.getloadavg()[0]
    results.atomic_write_json(a.out, rec)


if __name__ == "__main__":
    main()
