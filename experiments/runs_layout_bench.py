"""How a job's runs (seeds) execute on a CPU: batched by a vmap in one program (today), one run=1 program called
for each run in turn, or the updates under `lax.map` over runs; and where a chunk's time goes (acting vs learning).

    python experiments/runs_layout_bench.py --out runs/layout_cohac.json --agent cohac [--reps 3]
        [--chunk-episodes 3] [--preset main] [--variants vmap,apart,map_learn,acting_vmap,acting_apart]

One agent of the preset (its seeds batched as `cohac run` batches them). Every variant is
`experiment.programs.train_chunk` (`--chunk-episodes` episodes, mode 0), compiled once:
- `vmap`: today's program, all runs in one vmap;
- `apart`: the same program compiled for 1 run, called once per run, one after another (the host slices each run's
  state off the batched one and stacks them back);
- `map_learn`: the runs' minibatch updates (`hac.learning.learn_runs`) under `lax.map` over runs instead of a vmap, the
  acting still vmapped;
- `acting_vmap` / `acting_apart`: `vmap` / `apart` with the updates left out (`learn_runs` returns the agent
  unchanged): what collecting, hindsight and storing cost; a chunk's learning is the rest.
Every variant starts from the same initial state and runs one warm chunk (so the rings hold batches); its warm state
is compared leaf by leaf with `vmap`'s (the bit-identity question: is a run's result the same alone or in a batch?).
Then each trains `--reps` times from its warm state, variants alternating; CPU seconds of this process (every thread)
per chunk, min and median. The compile of each (its CPU-s: point JAX_COMPILATION_CACHE_DIR at an empty folder for
cold figures) and the warm chunk's mean episode length are recorded too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.bench import training as bench
from cohac_jax.experiment import presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.hac import episode as hac
from cohac_jax.hac import learning as hac_learning

VARIANTS = ("vmap", "apart", "map_learn", "acting_vmap", "acting_apart")


def learn_runs_map(h, agent, trains, keys, n_updates=None):
    """`hac.learning.learn_runs` with `lax.map` over runs: one run's updates after another, unbatched matmuls."""
    return jax.lax.map(lambda x: hac_learning.learn(h, *x, n_updates), (agent, trains, keys))


def learn_runs_none(h, agent, trains, keys, n_updates=None):
    """No updates: the agent unchanged, the metrics zero (their shapes from the real `learn_runs`)."""
    shapes = jax.eval_shape(lambda: hac_learning.learn_runs(h, agent, trains, keys, n_updates))[1]
    return agent, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


LEARN = {
    "vmap": hac_learning.learn_runs,
    "apart": hac_learning.learn_runs,
    "map_learn": learn_runs_map,
    "acting_vmap": learn_runs_none,
    "acting_apart": learn_runs_none,
}


def _split(tree, runs: int) -> list:
    return [jax.tree_util.tree_map(lambda x, r=r: x[r : r + 1], tree) for r in range(runs)]


def _stack(trees: list):
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *trees)


def _differ(a, b) -> tuple[int, int]:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return sum(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)), len(la)


def learn_alone(a) -> None:
    """`learn_runs` alone (one episode's updates of every run, mode 0: the moduled level's module 0 trains) on rings
    filled with random rows, vmapped against `lax.map` over runs: the isolated measurement, on the current code."""
    cfg = dict(presets.get(a.preset).runs)[a.agent]
    agent = protocol.build_agent(cfg)
    h, runs = agent.hac, cfg.runs
    state = protocol.init_state(agent, cfg).agent
    bufs = []
    for i, b in enumerate(state.buffers):
        data = jax.tree_util.tree_map(lambda x, i=i: jax.random.normal(jax.random.PRNGKey(10 + i), x.shape), b.data)
        full = jax.tree_util.tree_leaves(b.data)[0].shape[2]
        bufs.append(b.replace(data=data, size=jnp.full_like(b.size, full)))
    state = jax.block_until_ready(state.replace(buffers=tuple(bufs)))
    trains = tuple(jnp.zeros((runs, lv.n_modules), bool).at[:, 0].set(True) for lv in h.levels)
    keys = jax.random.split(jax.random.PRNGKey(3), runs)
    out: dict = {"device": bench._device(), "preset": a.preset, "agent": a.agent, "runs": runs, "rows": {}}
    out["load_start"] = os.getloadavg()[0]
    fns, res = {}, {}
    for name, fn in (("vmap", hac_learning.learn_runs), ("map", learn_runs_map)):
        c = time.process_time()
        fns[name] = jax.jit(lambda s, t, k, fn=fn: fn(h, s, t, k)).lower(state, trains, keys).compile()
        out["rows"][name] = {"compile_cpu_s": time.process_time() - c}
        res[name] = jax.block_until_ready(fns[name](state, trains, keys))
    out["leaves_differing"], out["leaves"] = _differ(res["vmap"], res["map"])
    times: dict = {k: [] for k in fns}
    for _ in range(a.reps):
        for name, fn in fns.items():
            c = time.process_time()
            jax.block_until_ready(fn(state, trains, keys))
            times[name].append(time.process_time() - c)
    per = h.cfg.updates_per_episode * h.L * runs  # update steps x levels x runs in one call
    for name, t in times.items():
        out["rows"][name].update(cpu_s=t, cpu_s_min=min(t), us_per_update_level_run=1e6 * min(t) / per)
    out["vmap_over_map_min"] = min(times["vmap"]) / min(times["map"])
    out["vmap_over_map_median"] = statistics.median(times["vmap"]) / statistics.median(times["map"])
    out["load_end"] = os.getloadavg()[0]
    print(json.dumps(out), flush=True)
    with open(a.out + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(a.out + ".tmp", a.out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", default="main")
    ap.add_argument("--agent", default="cohac")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--chunk-episodes", type=int, default=3)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--learn-alone", action="store_true", help="time `learn_runs` alone, vmap vs lax.map, instead")
    a = ap.parse_args()
    if a.learn_alone:
        return learn_alone(a)
    variants = a.variants.split(",")
    cfg = dict(presets.get(a.preset).runs)[a.agent]
    agent = protocol.build_agent(cfg)
    runs = cfg.runs
    out: dict = {"device": bench._device(), "preset": a.preset, "agent": a.agent, "runs": runs}
    out.update(chunk_episodes=a.chunk_episodes, reps=a.reps, load_start=os.getloadavg()[0], variants={})
    c = time.process_time()
    s0 = jax.block_until_ready(protocol.shard(protocol.init_state(agent, cfg), None))
    out["init_cpu_s"] = time.process_time() - c
    modes = jnp.zeros((runs, a.chunk_episodes), jnp.int32)
    table = cfg.env.table
    compiled, warm = {}, {}
    for v in variants:
        hac.learn_runs = LEARN[v]  # `train_episode` looks `learn_runs` up when the chunk is traced
        jax.clear_caches()
        apart = v.endswith("apart")
        s, m = (_split(s0, runs)[0], modes[:1]) if apart else (s0, modes)
        s = jax.tree_util.tree_map(jnp.copy, s)
        c = time.process_time()
        compiled[v] = protocol.train_chunk.lower(agent, table, 1, s, m).compile()
        rec = {"compile_cpu_s": time.process_time() - c}
        parts = _split(s0, runs) if apart else [s0]
        ms = modes[:1] if apart else modes
        res = [compiled[v](jax.tree_util.tree_map(jnp.copy, p), ms) for p in parts]
        warm[v] = jax.block_until_ready(_stack([r[0] for r in res]) if apart else res[0][0])
        rec["warm_mean_length"] = float(np.mean([np.asarray(r[1]["length"]) for r in res]))
        if v != "vmap" and "vmap" in warm:
            rec["leaves_differing_from_vmap"], rec["leaves"] = _differ(warm["vmap"], warm[v])
        print(v, {k: round(x, 3) if isinstance(x, float) else x for k, x in rec.items()}, flush=True)
        out["variants"][v] = rec
    hac.learn_runs = hac_learning.learn_runs
    times: dict = {v: [] for v in variants}
    for _ in range(a.reps):
        for v in variants:
            parts = _split(warm[v], runs) if v.endswith("apart") else [warm[v]]
            parts = jax.block_until_ready([jax.tree_util.tree_map(jnp.copy, p) for p in parts])  # donated
            ms = modes[:1] if v.endswith("apart") else modes
            c = time.process_time()
            for p in parts:
                jax.block_until_ready(compiled[v](p, ms))
            times[v].append(time.process_time() - c)
        print({v: round(t[-1], 3) for v, t in times.items()}, flush=True)
    for v in variants:
        r = out["variants"][v]
        r.update(chunk_cpu_s=times[v], chunk_cpu_s_min=min(times[v]), chunk_cpu_s_median=statistics.median(times[v]))
        if "vmap" in times:
            r["vmap_over_this_min"] = min(times["vmap"]) / min(times[v])
            r["vmap_over_this_median"] = statistics.median(times["vmap"]) / statistics.median(times[v])
    for layout in ("vmap", "apart"):
        if layout in times and f"acting_{layout}" in times:
            act, whole = min(times[f"acting_{layout}"]), min(times[layout])
            out[f"{layout}_acting_share"] = act / whole
    out["load_end"] = os.getloadavg()[0]
    print(json.dumps({k: v for k, v in out.items() if k != "variants"}), flush=True)
    for v in variants:
        r = out["variants"][v]
        print(f"{v}: {r['chunk_cpu_s_min']:.3f} CPU-s per chunk (min), vmap/this {r.get('vmap_over_this_min', 1):.2f}x")
    with open(a.out + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(a.out + ".tmp", a.out)


if __name__ == "__main__":
    main()
