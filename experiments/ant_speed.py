"""Milliseconds per agent action (0.3 s of simulated time) of the ant reacher at one run, `physics="thesis"` vs
`"fast"`: the env's own `step` under MJX (jit of a vmap over 1 run, this process's JAX backend), MuJoCo's C
`mj_step` on one thread (the reference), and optionally the cohac agent acting in its training episode (networks,
detector and env; `bench.bench_ant_collect`). Writes runs/ant_speed.json; docs/results/ant_speed.json keeps an earlier
run of it as `earlier_env_only` beside the `cohac bench --workload ant --physics P` records that replaced it.

    PYTHONPATH=src python experiments/ant_speed.py [--actions=200] [--physics=thesis,fast] [--agent=fast]
        [--out=runs/ant_speed.json]

Times are medians of per-action wall times after a warm-up (a shared machine: the median resists other jobs)."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from importlib import metadata

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cohac_jax.envs import make_env, mode_params

args = dict(a[2:].split("=", 1) if "=" in a else (a[2:], "1") for a in sys.argv[1:])
A = int(args.get("actions", 200))
OUT = args.get("out", "runs/ant_speed.json")
PHYS = args.get("physics", "thesis,fast").split(",")


def mjx_env(physics: str) -> dict:
    env = make_env("ant_reacher", physics=physics)
    params = jax.vmap(lambda m: mode_params(env.mode_table("torque_sign"), m))(jnp.zeros((1,), jnp.int32))
    state = jax.jit(jax.vmap(env.reset))(params, jax.random.split(jax.random.PRNGKey(0), 1), jnp.zeros((1, 3)))
    step = jax.jit(jax.vmap(env.step))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (A + 10, 1, 8), minval=-1.0, maxval=1.0)
    t = time.perf_counter()
    state = jax.block_until_ready(step(params, state, acts[0]))
    compile_s = time.perf_counter() - t
    for i in range(10):
        state = step(params, state, acts[i])
    jax.block_until_ready(state)
    ts = []
    for i in range(A):
        t = time.perf_counter()
        state = jax.block_until_ready(step(params, state, acts[10 + i]))
        ts.append(time.perf_counter() - t)
    finite = bool(np.isfinite(np.asarray(state.qpos)).all())
    return dict(
        ms_per_action=1e3 * float(np.median(ts)),
        ms_p10=1e3 * float(np.percentile(ts, 10)),
        compile_s=compile_s,
        finite=finite,
        device=str(jax.devices()[0]),
    )


def mujoco_c(physics: str) -> dict:
    env = make_env("ant_reacher", physics=physics)
    m = env.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    from cohac_jax.envs.ant_reacher import INIT_JOINTS, INIT_QUAT, INIT_Z

    d.qpos[:] = np.r_[0.0, 0.0, INIT_Z, INIT_QUAT, INIT_JOINTS]
    ts = []
    for _ in range(A + 10):
        d.ctrl[:] = rng.uniform(-1, 1, 8)
        t = time.perf_counter()
        for _ in range(env.frame_skip):
            mujoco.mj_step(m, d)
        ts.append(time.perf_counter() - t)
    return dict(
        ms_per_action=1e3 * float(np.median(ts[10:])),
        ms_p10=1e3 * float(np.percentile(ts[10:], 10)),
        device="cpu: 1 thread",
    )


def agent(physics: str, actions: int = 200) -> dict:
    """The cohac agent's training episode of `actions` actions at 1 run, no updates (`bench.bench_ant_collect`)."""
    from cohac_jax.bench import training as B

    r = B.bench_ant_collect(1, actions, physics=physics)
    fs = make_env("ant_reacher", physics=physics).frame_skip
    return dict(
        ms_per_action=1e3 * fs / r["agent_physics_steps_per_s_total"],
        raw_mjx_ms_per_action=1e3 * fs / r["raw_mjx_physics_steps_per_s_total"],
        compile_s=r["agent_compile_s"],
        device=r["device"],
    )


if __name__ == "__main__":
    versions = dict(
        mujoco=mujoco.__version__,
        mujoco_mjx=metadata.version("mujoco-mjx"),
        jax=jax.__version__,
        cpu=platform.processor() or platform.machine(),
        cores=os.cpu_count(),
        loadavg_start=os.getloadavg()[0],
    )
    rows = {}
    for p in PHYS:
        rows[p] = {"mujoco_c": mujoco_c(p), "mjx_env": mjx_env(p)}
        if p in args.get("agent", "").split(","):
            rows[p]["mjx_env_plus_agent"] = agent(p)
        print(p, json.dumps(rows[p]), flush=True)
    versions["loadavg_end"] = os.getloadavg()[0]
    os.makedirs(os.path.dirname(OUT) or ".", exist_ok=True)
    json.dump(dict(versions=versions, actions=A, physics=rows), open(OUT, "w"), indent=1)
