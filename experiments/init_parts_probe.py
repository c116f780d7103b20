"""Compile CPU-s of the parts of one level's `LevelNets.init` (hidden (16, 16), vmapped over 3 keys): the actor's and
the critic's flax `init`, the actor's Adam state, the whole; with the optimised HLO's line and while-loop counts.

    JAX_COMPILATION_CACHE_DIR=$(mktemp -d) python experiments/init_parts_probe.py

(session 9, `docs/results/runs_layout.md`: where `_init_runs`' compile goes, not settled.)
"""

import time

import jax
import jax.numpy as jnp

from cohac_jax import ddpg, hac_structure
from cohac_jax.config import HacConfig
from cohac_jax.envs import make_env

h = hac_structure.build(make_env("pendulum", 200), HacConfig(levels=2, hidden=(16, 16)))
nets = h.levels[0].nets
keys = jax.random.split(jax.random.PRNGKey(0), 3)
o, g, a = jnp.zeros(nets.obs_dim), jnp.zeros(nets.goal_dim), jnp.zeros(nets.action_dim)
hr, off = jnp.ones(nets.action_dim), jnp.zeros(nets.action_dim)
parts = {
    "actor.init": lambda k: nets.actor.init(k, o, g, hr, off),
    "critic.init": lambda k: nets.critic.init(k, o, a, g),
    "actor+adam": lambda k: ddpg.ADAM.init(nets.actor.init(k, o, g, hr, off)),
    "whole": nets.init,
}
for name, f in parts.items():
    jax.clear_caches()
    t = time.process_time()
    c = jax.jit(jax.vmap(f)).lower(keys).compile()
    print(
        name,
        round(time.process_time() - t, 2),
        len(c.as_text().splitlines()),
        "HLO lines",
        c.as_text().count(" while("),
        "whiles",
        flush=True,
    )
