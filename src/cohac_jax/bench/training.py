"""Benchmarks: what one compiled training chunk costs, per run and summed over runs.

Workloads:
  thesis-pendulum     3-level CoHAC, SPEC defaults, 2-mode pendulum
  reference-pendulum  the public PyTorch HAC port's pendulum example: 2 levels, H = 20, 2 x 64 networks,
                      100 updates of batch 100 per level per episode, gamma 0.95 (plain HAC)
  ant                 Ant Reacher (3-level CoHAC, the ant's HAC settings, 2 modes), `physics` "thesis" or "fast";
                      the CLI also times our env step alone vs raw `mjx.step` of the same model

`ms_per_action` (`bench_training`): wall time of the timed update-free chunk (env plus the agent acting: networks,
detector, transitions stored, no updates) divided by the agent actions (primitive actions, one env step each) of
one env stream, i.e. by the chunk's actions / (runs x envs_per_run): the streams step in lockstep, so this is the
latency of one action as each stream sees it. `ms_per_action_all_streams` divides by all the chunk's actions
(the inverse of the summed throughput); `ms_per_action_training` is `ms_per_action` of the chunk with its updates.

Every figure is a steady-state timing of an already compiled program (compile time is reported
apart); `update_share` comes from timing the same program with and without its updates, in the same
process, as a ratio.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.config import EnvConfig, HacConfig
from cohac_jax.detector.config import DetectorConfig
from cohac_jax.experiment import programs as protocol
from cohac_jax.experiment.config import ExperimentConfig, ProtocolConfig

WORKLOADS = ("thesis-pendulum", "reference-pendulum", "ant")
# the env each workload runs: its `physics` is one of `envs.PHYSICS[env]`
WORKLOAD_ENV = {"thesis-pendulum": "pendulum", "reference-pendulum": "pendulum", "ant": "ant_reacher"}


def workload_config(
    name: str, runs: int, episodes: int, envs_per_run: int = 1, physics: str = "thesis"
) -> ExperimentConfig:
    """The named workload's experiment: `runs` seeds, one training chunk of `episodes` episodes per run."""
    if name not in WORKLOADS:
        raise ValueError(f"bench: unknown workload '{name}'; allowed: {list(WORKLOADS)}")
    proto = ProtocolConfig(
        episodes=episodes,
        test_every=episodes,
        test_episodes_per_mode=0,
        chunk_episodes=episodes,
        envs_per_run=envs_per_run,
    )
    seeds = tuple(range(runs))
    # a mode switch must fall between chunks of N parallel episodes: the thesis's 200, rounded up to a multiple of N
    switch = -(-200 // envs_per_run) * envs_per_run
    if name == "thesis-pendulum":
        return ExperimentConfig(
            agent="cohac",
            env=EnvConfig(modes="torque_sign", switch_every=switch, physics=physics),
            protocol=proto,
            seeds=seeds,
            detector=DetectorConfig(max_modules=2, known_modes=2),
        )
    if name == "reference-pendulum":
        hac = HacConfig(levels=2, horizon=20, hidden=(64, 64), batch_size=100, updates_per_episode=100, gamma=0.95)
        env = EnvConfig(modes="stationary", switch_every=switch, physics=physics)
        return ExperimentConfig(agent="hac", env=env, hac=hac, protocol=proto, seeds=seeds)
    hac = HacConfig.for_env("ant_reacher", pretrain_episodes=0)
    return ExperimentConfig(
        agent="cohac",
        env=EnvConfig(name="ant_reacher", modes="torque_sign", switch_every=switch, physics=physics),
        hac=hac,
        protocol=proto,
        seeds=seeds,
        detector=DetectorConfig(max_modules=2, known_modes=2),
    )


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"


def _peak_memory() -> int | None:
    stats = jax.devices()[0].memory_stats() if hasattr(jax.devices()[0], "memory_stats") else None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def _load() -> float:
    return os.getloadavg()[0]


def compiled_chunk(cfg: ExperimentConfig) -> tuple[Any, jax.Array, Any, float]:
    """`cfg`'s training chunk compiled and run once (the warm-up: buffers fill, every code path runs once):
    (compiled program, its modes argument, the state after the warm-up, compile seconds)."""
    agent = protocol.build_agent(cfg)
    modes = jnp.asarray(protocol.training_modes(cfg))
    state = protocol.init_state(agent, cfg)
    t = time.perf_counter()
    compiled = protocol.train_chunk.lower(agent, cfg.env.modes, cfg.protocol.envs_per_run, state, modes).compile()
    compile_s = time.perf_counter() - t
    state, m = compiled(state, modes)
    jax.block_until_ready(m)
    return compiled, modes, state, compile_s


def _time_chunk(cfg: ExperimentConfig) -> tuple[float, float, int, int]:
    """(compile_s, steady-state seconds, primitive steps, episodes) of one training chunk of `cfg`."""
    compiled, modes, state, compile_s = compiled_chunk(cfg)
    t = time.perf_counter()
    state, m = compiled(state, modes)
    jax.block_until_ready(m)
    return compile_s, time.perf_counter() - t, int(np.asarray(m["length"]).sum()), int(np.asarray(m["length"]).size)


def bench_training(
    name: str,
    runs: int,
    episodes: int,
    envs_per_run: int = 1,
    max_actions: int | None = None,
    update_share: bool = True,
    stage: Callable[[str], None] | None = None,
    physics: str = "thesis",
) -> dict[str, Any]:
    """One timed chunk of `episodes` training episodes per run (`envs_per_run` of them side by side).

    `max_actions` shortens episodes (a CPU check of the ant); `update_share=False` skips the second,
    update-free compile and timing (then `ms_per_action`, which it gives, is None). `stage(what)` is called as
    each of the two timings starts (progress). The load average (1 min) is recorded before and after."""
    cfg = workload_config(name, runs, episodes, envs_per_run, physics)
    if max_actions is not None:
        cfg = cfg.replace(env=cfg.env.replace(max_actions=max_actions))
    load0 = _load()
    if stage is not None:
        stage(f"runs {runs}: compile and time a chunk")
    compile_s, secs, steps, eps = _time_chunk(cfg)
    streams = runs * envs_per_run
    share = ms_per_action = ms_all = None
    if update_share:
        if stage is not None:
            stage(f"runs {runs}: the same without updates")
        no_upd = cfg.replace(hac=cfg.hac.replace(updates_per_episode=0))
        _, secs0, steps0, _ = _time_chunk(no_upd)
        # the no-update variant may run episodes of other lengths: compare time per primitive step
        share = max(0.0, 1.0 - (secs0 / max(steps0, 1)) / (secs / max(steps, 1)))
        ms_per_action = 1e3 * secs0 * streams / max(steps0, 1)
        ms_all = 1e3 * secs0 / max(steps0, 1)
    return {
        "workload": name,
        "physics": cfg.env.physics,
        "runs": runs,
        "episodes": episodes,
        "envs_per_run": envs_per_run,
        "max_actions": cfg.env.max_actions,
        "device": _device(),
        "ms_per_action": ms_per_action,
        "ms_per_action_all_streams": ms_all,
        "ms_per_action_training": 1e3 * secs * streams / max(steps, 1),
        "load_avg_1min": [load0, _load()],
        "steps_per_s_per_run": steps / secs / runs,
        "steps_per_s_total": steps / secs,
        "episodes_per_s": eps / secs,
        "compile_s": compile_s,
        "update_share": share,
        "peak_bytes": _peak_memory(),
        "wall_s": secs,
    }


def bench_ant_step(runs: int, actions: int = 5, physics: str = "thesis") -> dict[str, Any]:
    """Our ant env step (frame skip, mode sign, clipping) vs raw `mjx.step` x frame skip, same model, `runs` envs
    side by side; each action is its own jitted call (host dispatch included)."""
    from mujoco import mjx

    from cohac_jax.envs import make_env
    from cohac_jax.envs.base import mode_params

    env = make_env("ant_reacher", physics=physics)
    params = jax.vmap(lambda m: mode_params(env.mode_table("torque_sign"), m))(jnp.zeros((runs,), jnp.int32))
    goals = jnp.zeros((runs, 3))
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    states = jax.jit(jax.vmap(env.reset))(params, keys, goals)
    a = jnp.zeros((runs, env.action_dim))
    ours = jax.jit(jax.vmap(env.step))
    model = env.mjx_model

    def raw_one(d, act):
        d = d.replace(ctrl=act)
        return jax.lax.fori_loop(0, env.frame_skip, lambda _, x: mjx.step(model, x), d)

    raw = jax.jit(jax.vmap(raw_one))
    out = {"workload": "ant-step", "physics": physics, "runs": runs, "device": _device()}
    for label, fn, args in (("ours", ours, (params, states, a)), ("raw_mjx", raw, (states, a))):
        t = time.perf_counter()
        s = fn(*args)
        jax.block_until_ready(s)
        out[f"{label}_compile_s"] = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(actions):
            s = fn(*args)
        jax.block_until_ready(s)
        secs = time.perf_counter() - t
        out[f"{label}_physics_steps_per_s_total"] = actions * env.frame_skip * runs / secs
        out[f"{label}_ms_per_action"] = 1e3 * secs / actions
    out["ours_vs_raw"] = out["ours_physics_steps_per_s_total"] / out["raw_mjx_physics_steps_per_s_total"]
    return out


def bench_ant_collect(runs: int, actions: int = 10, physics: str = "thesis") -> dict[str, Any]:
    """The cohac agent acting on the ant (networks + detector scoring + env, one training episode of `actions`
    primitive actions per run, no updates) vs raw `mjx.step` x frame skip of the same model and run count.

    The full training program cannot hold replay rings for thousands of runs, so this is the part of the agent
    that runs beside the physics at every step."""
    from mujoco import mjx

    from cohac_jax.envs.base import mode_params
    from cohac_jax.hac import acting

    cfg = workload_config("ant", runs, 1, physics=physics)
    cfg = cfg.replace(env=cfg.env.replace(max_actions=actions), hac=cfg.hac.replace(buffer_episodes=1, batch_size=8))
    agent = protocol.build_agent(cfg)
    env = agent.hac.env
    state = protocol.init_state(agent, cfg)
    modes = jnp.zeros((runs,), jnp.int32)
    params = jax.vmap(lambda m: mode_params(env.mode_table("torque_sign"), m))(modes)
    keys = jax.random.split(jax.random.PRNGKey(1), runs)

    @jax.jit
    def act(state, keys):
        ep = acting.collect(agent.hac, state.agent, params, keys, True, None, None, agent.detector, state.tracker, 0)
        return ep.core.steps

    model = env.mjx_model

    @jax.jit
    def raw(keys):
        goals = jnp.zeros((runs, 3))
        d = jax.vmap(env.reset)(params, keys, goals)

        def one(d):
            return jax.lax.fori_loop(0, actions * env.frame_skip, lambda _, x: mjx.step(model, x), d)

        return jax.vmap(one)(d)

    out = {"workload": "ant-collect", "physics": physics, "runs": runs, "actions": actions, "device": _device()}
    for label, fn, args in (("agent", act, (state, keys)), ("raw_mjx", raw, (keys,))):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out[f"{label}_compile_s"] = time.perf_counter() - t
        t = time.perf_counter()
        r = fn(*args)
        jax.block_until_ready(r)
        secs = time.perf_counter() - t
        steps = int(np.asarray(r).sum()) if label == "agent" else runs * actions
        out[f"{label}_physics_steps_per_s_total"] = steps * env.frame_skip / secs
    out["agent_vs_raw"] = out["agent_physics_steps_per_s_total"] / out["raw_mjx_physics_steps_per_s_total"]
    return out


def bench_test_phase(runs: int, per_mode: int, agent: str = "cohac") -> dict[str, Any]:
    """One test phase of the thesis pendulum agent (untrained: episodes run to the 1000-action budget), its
    episodes side by side vs one after another, in the same process."""
    cfg = workload_config("thesis-pendulum", runs, 1).replace(agent=agent)
    a = protocol.build_agent(cfg)
    state = protocol.init_state(a, cfg)
    keys = protocol.test_keys(cfg, 0)
    out = {"workload": "test-phase", "agent": agent, "runs": runs, "per_mode": per_mode, "device": _device()}
    for parallel in (True, False):
        args = (a, cfg.env.modes, cfg.env.n_modes, per_mode, parallel)
        t = time.perf_counter()
        compiled = protocol.test_phase.lower(*args, state, keys).compile()
        out[f"compile_s_{'parallel' if parallel else 'sequential'}"] = time.perf_counter() - t
        jax.block_until_ready(compiled(state, keys))
        t = time.perf_counter()
        m = compiled(state, keys)
        jax.block_until_ready(m)
        secs = time.perf_counter() - t
        key = "parallel" if parallel else "sequential"
        out[f"{key}_s"] = secs
        out[f"{key}_steps_per_s_total"] = float(np.asarray(m["length"]).sum()) / secs
    out["speedup"] = out["sequential_s"] / out["parallel_s"]
    return out


def bench_mujoco_c(seconds: float = 3.0, physics: str = "thesis") -> dict[str, Any]:
    """MuJoCo's C simulator stepping the same ant reacher model on one CPU thread: the reference that a single
    MJX env's latency is compared with."""
    import mujoco

    from cohac_jax.envs import make_env

    env = make_env("ant_reacher", physics=physics)
    model = env.mj_model
    data = mujoco.MjData(model)
    data.ctrl[:] = 0.5  # a pushing ant, so contacts are solved
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        for _ in range(1000):
            mujoco.mj_step(model, data)
        n += 1000
    rate = n / (time.perf_counter() - t)
    return {
        "workload": "mujoco-c",
        "physics": physics,
        "physics_steps_per_s": rate,
        "ms_per_action": 1e3 * env.frame_skip / rate,
        "device": "cpu:1 thread",
    }


def bench_update_roofline(name: str = "reference-pendulum", n: int = 200) -> dict[str, Any]:
    """Is the update near what this device's matmuls allow? The bottom level's DDPG minibatch update of the
    workload in a scan of `n`, each on a fresh minibatch sampled from a full ring (as in training), against a
    plain (batch x hidden) @ (hidden x hidden) matmul chain of the same shape, both as FLOP/s (XLA's own
    count of one update's FLOPs).

    A fixed minibatch would flatter the update: XLA hoists out of the loop whatever depends on the batch
    alone (input concatenations, transposes for the weight gradients)."""
    from cohac_jax import replay
    from cohac_jax.hac import structure

    cfg = workload_config(name, 1, 1)
    hac = protocol.build_agent(cfg).hac
    st = structure.init_agent(hac, jax.random.PRNGKey(0))
    nets, B = hac.levels[0].nets, cfg.hac.batch_size
    ring = st.buffers[0]
    ring = ring.replace(
        data=jax.tree_util.tree_map(lambda x: jax.random.normal(jax.random.PRNGKey(3), x.shape), ring.data),
        size=jnp.full_like(ring.size, ring.capacity),
    )
    ac = jax.tree_util.tree_map(lambda x: x[0], st.levels[0])
    batch = replay.sample(ring, jax.random.PRNGKey(0), B, 0)
    one = jax.jit(lambda ac, b: nets.update(ac, b, st.hp.ddpg)[0]).lower(ac, batch).compile()
    cost = one.cost_analysis()
    flops = float((cost[0] if isinstance(cost, list) else cost)["flops"])

    def best_of(fn, *args) -> float:
        jax.block_until_ready(fn(*args))
        ts = []
        for _ in range(5):
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t)
        return min(ts) / n

    def loop(ac, ring, hp, key):
        # the scan carries the raveled form, as `hac.learning.learn` does
        def body(a, k):
            return nets.update_flat(a, replay.sample(ring, k, B, 0), hp)[0], None

        return nets.unflatten(jax.lax.scan(body, nets.flatten(ac), jax.random.split(key, n))[0])

    upd_s = best_of(jax.jit(loop), ac, ring, st.hp.ddpg, jax.random.PRNGKey(1))
    h = cfg.hac.hidden[0]
    w = jax.random.normal(jax.random.PRNGKey(1), (h, h)) / h
    x = jax.random.normal(jax.random.PRNGKey(2), (B, h))
    mm = jax.jit(lambda x: jax.lax.scan(lambda y, _: (jnp.tanh(y @ w), None), x, None, n)[0])
    mm_s = best_of(mm, x)
    return {
        "workload": f"update-roofline:{name}",
        "device": _device(),
        "update_flops": flops,
        "update_us": upd_s * 1e6,
        "update_gflops_per_s": flops / upd_s / 1e9,
        "matmul_shape": f"({B}x{h})@({h}x{h})",
        "matmul_gflops_per_s": 2 * B * h * h / mm_s / 1e9,
        "update_vs_matmul": (flops / upd_s) / (2 * B * h * h / mm_s),
    }


# ---- HLO op counts: what a compiled step launches, countable on any backend ----

_TRIVIAL_OPS = frozenset({"parameter", "get-tuple-element", "tuple", "constant", "bitcast"})


def hlo_op_counts(text: str) -> dict[str, Any]:
    """Op counts per computation of an optimized HLO module's text, and per while-loop body.

    On a GPU every non-trivial op of a loop body (a fusion, a cuBLAS custom call, a copy, a nested loop)
    is at least one kernel launch per iteration, so a body's count is the per-step launch floor."""
    import re

    comps: dict[str, dict[str, int]] = {}
    whiles: list[tuple[str, str, str, int | None]] = []  # (computation holding it, condition, body, trip count)
    branches: list[tuple[str, list[str]]] = []
    calls: dict[str, list[str]] = {}  # XLA's CPU backend outlines parts of a body (a nested loop, say) into calls
    cur = None
    head = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{$")
    opcode = re.compile(r"\s([a-z][a-z0-9\-]*)\(")
    for line in text.splitlines():
        s = line.strip()
        if cur is None:
            m = head.match(s)
            if m and "->" in s:
                cur = m.group(1)
                comps[cur] = {}
            continue
        if s == "}":
            cur = None
            continue
        if "=" not in s:
            continue
        m = opcode.search(" " + s.split("=", 1)[1])
        if not m:
            continue
        op = m.group(1)
        comps[cur][op] = comps[cur].get(op, 0) + 1
        if op == "while":
            c = re.search(r"condition=%?([\w.\-]+)", s)
            b = re.search(r"body=%?([\w.\-]+)", s)
            t = re.search(r'known_trip_count":\{"n":"(\d+)"', s)
            if c and b:
                whiles.append((cur, c.group(1), b.group(1), int(t.group(1)) if t else None))
        elif op == "call":
            t = re.search(r"to_apply=%?([\w.\-]+)", s)
            if t:
                calls.setdefault(cur, []).append(t.group(1))
        elif op == "conditional":
            bc = re.search(r"branch_computations=\{([^}]*)\}", s)
            names = [x.strip().lstrip("%") for x in bc.group(1).split(",")] if bc else []
            tc = re.search(r"true_computation=%?([\w.\-]+)", s)
            fc = re.search(r"false_computation=%?([\w.\-]+)", s)
            names += [x.group(1) for x in (tc, fc) if x]
            branches.append((cur, names))

    def kernels(name: str) -> int:
        return sum(n for op, n in comps.get(name, {}).items() if op not in _TRIVIAL_OPS)

    nested: dict[str, list[tuple[str, str, int | None]]] = {}
    for parent, cond, body, trip in whiles:
        nested.setdefault(parent, []).append((cond, body, trip))

    def per_iteration(name: str, seen: frozenset = frozenset()) -> int:
        # ops one execution of `name` runs, nested loops included (times their trip count, 1 if unknown); a
        # conditional's branches are left out (the detector's window update runs once per window, not per step)
        if name in seen:
            return 0
        seen = seen | {name}
        n = kernels(name)
        for callee in calls.get(name, []):
            n += per_iteration(callee, seen) - 1  # the callee's ops stand for the call op
        for cond, body, trip in nested.get(name, []):
            n += (trip or 1) * (per_iteration(body, seen) + per_iteration(cond, seen))
        return n

    def reached(name: str, seen: frozenset = frozenset()) -> set[str]:
        # computations that run as part of `name` through calls (not through loops or branches)
        out = {name}
        for callee in calls.get(name, []):
            if callee not in seen:
                out |= reached(callee, seen | {name})
        return out

    loops = []
    for parent, cond, body, trip in whiles:
        ops = {op: n for op, n in comps.get(body, {}).items() if op not in _TRIVIAL_OPS}
        ops["while"] = sum(len(nested.get(c, [])) for c in reached(body)) or ops.get("while", 0)
        if not ops["while"]:
            del ops["while"]
        loops.append(
            {
                "body": body,
                "in": parent,
                "trip_count": trip,  # None: a data-dependent while (the episode loop)
                "body_ops": kernels(body),
                "body_ops_inclusive": per_iteration(body),
                "condition_ops": kernels(cond),
                "fusions": ops.get("fusion", 0),
                "custom_calls": ops.get("custom-call", 0),
                "nested_whiles": ops.get("while", 0),
                "conditionals": ops.get("conditional", 0),
                "by_op": dict(sorted(ops.items(), key=lambda kv: -kv[1])),
            }
        )
    summary = {
        "computations": len(comps),
        "while_loops": len(loops),
        "conditionals": len(branches),
        "max_body_ops": max((lp["body_ops"] for lp in loops), default=0),
        "total_ops": sum(kernels(c) for c in comps),
    }
    return {
        "summary": summary,
        "loops": loops,
        "branches": [{"in": p, "ops": [kernels(n) for n in names]} for p, names in branches],
    }


def hlo_stats(cfg: ExperimentConfig) -> dict[str, Any]:
    """`hlo_op_counts` of one compiled training chunk of `cfg` on the default backend."""
    agent = protocol.build_agent(cfg)
    modes = jnp.asarray(protocol.training_modes(cfg))
    state = protocol.init_state(agent, cfg)
    compiled = protocol.train_chunk.lower(agent, cfg.env.modes, cfg.protocol.envs_per_run, state, modes).compile()
    out = hlo_op_counts(compiled.as_text())
    step = [lp for lp in out["loops"] if lp["trip_count"] is None]
    # the episode's while loop is the only data-dependent one: its body is one primitive step of every run
    out["summary"]["step_body_ops"] = max((lp["body_ops_inclusive"] for lp in step), default=0)
    out["device"] = _device()
    out["agent"] = cfg.agent
    out["runs"] = len(cfg.seeds)
    return out


def format_hlo_stats(stats: dict[str, Any], top: int = 8) -> str:
    """The loops of `hlo_stats` as a table, costliest per iteration first (what `cohac bench --hlo-stats` prints)."""
    s = stats["summary"]
    lines = [
        f"{stats['agent']} x {stats['runs']} runs on {stats['device']}: {s['while_loops']} while loops, "
        f"{s['total_ops']} ops in all; one primitive step runs {s['step_body_ops']} ops",
        f"{'trip':>6} {'ops/iter':>9} {'body':>6} {'fusions':>8} {'copies':>7} {'dots':>5} {'custom':>7}  body",
    ]
    for lp in sorted(stats["loops"], key=lambda lp: -lp["body_ops_inclusive"])[:top]:
        trip = "step" if lp["trip_count"] is None else str(lp["trip_count"])
        ops = lp["by_op"]
        lines.append(
            f"{trip:>6} {lp['body_ops_inclusive']:>9} {lp['body_ops']:>6} {lp['fusions']:>8} {ops.get('copy', 0):>7} "
            f"{ops.get('dot', 0):>5} {lp['custom_calls']:>7}  {lp['body'][:48]}"
        )
    return "\n".join(lines)
