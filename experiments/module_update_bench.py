"""A moduled level's updates: every module computed and masked (main's `hac.learning`) against only the modules that
train (this tree's), in one process, on the main job's agent.

    python experiments/module_update_bench.py --out runs/module_update_bench.json [--agent cohac] [--reps 5]
        [--chunk-episodes 4] [--base main]

The old form is `hac_learning.py` as git revision `--base` has it, loaded as a module of its own. Two measurements:
- `learn` alone (3 runs of the main preset's agent, full random rings): one module trains per run (an episode
  in one mode) and both train (an episode with a detector switch inside it);
- a whole training chunk (`experiment.programs.train_chunk`, `--chunk-episodes` episodes, mode 0) from the same
  warm state (one chunk after init, so the rings hold batches).
Each pair is compared leaf by leaf (they must be equal), then timed alternately, `--reps` times; CPU seconds of
this process (every thread) per call, min and median, and the old / new ratio.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.bench import training as bench
from cohac_jax.experiment import presets
from cohac_jax.experiment import programs as protocol
from cohac_jax.hac import episode as hac
from cohac_jax.hac import learning as hac_learning


def old_learning(rev: str):
    """`cohac_jax.hac_learning` as git revision `rev` has it, as a module of its own."""
    src = subprocess.run(
        ["git", "show", f"{rev}:src/cohac_jax/hac_learning.py"], capture_output=True, text=True, check=True
    ).stdout
    path = os.path.join(tempfile.mkdtemp(), "hac_learning_old.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("hac_learning_old", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["hac_learning_old"] = mod
    spec.loader.exec_module(mod)
    return mod


def random_rings(state):
    """`state` (an AgentState of runs) with every ring full of random rows."""
    bufs = []
    for i, b in enumerate(state.buffers):
        data = jax.tree_util.tree_map(lambda x, i=i: jax.random.normal(jax.random.PRNGKey(10 + i), x.shape), b.data)
        bufs.append(b.replace(data=data, size=jnp.full_like(b.size, jax.tree_util.tree_leaves(b.data)[0].shape[2])))
    return state.replace(buffers=tuple(bufs))


def _differ(a, b) -> int:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return sum(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def _time(fns: dict, args_of, reps: int) -> dict:
    times: dict = {k: [] for k in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            args = args_of(name)
            jax.block_until_ready(args)
            c = time.process_time()
            jax.block_until_ready(fn(*args))
            times[name].append(time.process_time() - c)
    return times


def _row(what: str, times: dict) -> dict:
    r = {"what": what, **{f"{k}_cpu_s_min": min(v) for k, v in times.items()}}
    r.update({f"{k}_cpu_s_median": statistics.median(v) for k, v in times.items()})
    r["old_over_new_min"] = min(times["old"]) / min(times["new"])
    r["old_over_new_median"] = statistics.median(times["old"]) / statistics.median(times["new"])
    print(
        f"{what}: old {r['old_cpu_s_min']:.3f} / new {r['new_cpu_s_min']:.3f} CPU-s (min): "
        f"{r['old_over_new_min']:.2f}x (median {r['old_over_new_median']:.2f}x)",
        flush=True,
    )
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--agent", default="cohac")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--chunk-episodes", type=int, default=4)
    ap.add_argument("--base", default="main")
    ap.add_argument("--no-chunk", action="store_true")
    a = ap.parse_args()
    old = old_learning(a.base)
    cfg = dict(presets.get("main").runs)[a.agent]
    agent = protocol.build_agent(cfg)
    h = agent.hac
    out = {"device": bench._device(), "agent": a.agent, "base": a.base, "load_start": os.getloadavg()[0], "rows": []}

    # learn alone, on full random rings
    state = random_rings(protocol.init_state(agent, cfg).agent)
    runs = len(cfg.run_seeds)
    keys = jax.random.split(jax.random.PRNGKey(3), runs)
    forms = (("old", old), ("new", hac_learning))
    fns = {k: jax.jit(lambda s, t, k_, m=m: m.learn_runs(h, s, t, k_)) for k, m in forms}
    for case in ("one module", "all modules"):
        trains = tuple(
            jnp.ones((runs, lv.n_modules), bool)
            if case == "all modules" or lv.n_modules == 1
            else jax.nn.one_hot(jnp.arange(runs) % lv.n_modules, lv.n_modules, dtype=bool)
            for lv in h.levels
        )
        res = {k: f(state, trains, keys) for k, f in fns.items()}
        diff = _differ(res["old"], res["new"])
        print(f"learn, {case}: {diff} leaves differ", flush=True)
        times = _time(fns, lambda _, t=trains: (state, t, keys), a.reps)
        row = _row(f"learn ({case} trains per run, {runs} runs)", times)
        out["rows"].append({**row, "leaves_differing": diff})

    if not a.no_chunk:
        modes = jnp.zeros((runs, a.chunk_episodes), jnp.int32)
        compiled, warm = {}, {}
        for name, mod in (("old", old), ("new", hac_learning)):
            hac.learn_runs = mod.learn_runs  # `train_episode` looks `learn_runs` up when the chunk is traced
            jax.clear_caches()
            s0 = protocol.init_state(agent, cfg)
            c = time.process_time()
            compiled[name] = protocol.train_chunk.lower(agent, cfg.env.table, 1, s0, modes).compile()
            print(f"chunk {name}: compiled in {time.process_time() - c:.1f} CPU-s", flush=True)
            warm[name] = jax.block_until_ready(compiled[name](s0, modes)[0])
        hac.learn_runs = hac_learning.learn_runs
        diff = _differ(warm["old"], warm["new"])
        print(f"chunk: {diff} leaves differ after the warm chunk", flush=True)
        copy = lambda name: (jax.tree_util.tree_map(jnp.copy, warm[name]), modes)  # the chunk donates its state
        row = _row(f"train_chunk ({a.chunk_episodes} episodes, {runs} runs)", _time(compiled, copy, a.reps))
        out["rows"].append({**row, "leaves_differing": diff})
    with open(a.out + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(a.out + ".tmp", a.out)


if __name__ == "__main__":
    main()
