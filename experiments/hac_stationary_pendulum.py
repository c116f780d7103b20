"""The HAC learning bar: 3-level HAC on the stationary pendulum (mode 0, SPEC defaults).

Trains `--seeds` runs for `--episodes` training episodes in one compiled program per chunk, with a
greedy test phase of `--test-episodes` episodes every `--test-every` training episodes, prints the
test success table and writes it (after every phase, atomically) to `--out`.

    python experiments/hac_stationary_pendulum.py                 # the bar: 5 seeds, 1000 episodes
    python experiments/hac_stationary_pendulum.py --episodes 200 --test-every 50 --seeds 1   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cohac_jax.config import EnvConfig, HacConfig, TrainConfig
from cohac_jax.hac import episode as H
from cohac_jax.hac import structure


def atomic_json(path: str, obj: dict) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--test-every", type=int, default=100)
    p.add_argument("--test-episodes", type=int, default=100)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--buffer-episodes", type=int, default=200)
    p.add_argument("--out", default="docs/results/hac_stationary_pendulum.json")
    p.add_argument("--matmul-precision", default=None, help="hac.matmul_precision: float32 | tf32 | bfloat16")
    args = p.parse_args(argv)
    if args.episodes % args.test_every:
        p.error("--episodes must be a multiple of --test-every")

    cfg = TrainConfig(
        env=EnvConfig(modes="stationary"),
        hac=HacConfig(levels=args.levels, buffer_episodes=args.buffer_episodes, matmul_precision=args.matmul_precision),
        episodes=args.episodes,
    )
    hac = H.setup(cfg)
    seeds = list(range(args.seeds))
    state = jax.vmap(lambda s: structure.init_train_state(hac, jax.random.PRNGKey(s)))(jnp.asarray(seeds))
    modes_train = jnp.zeros((len(seeds), args.test_every), jnp.int32)
    modes_test = jnp.zeros((len(seeds),), jnp.int32)

    t0 = time.time()
    train_c = H.train_chunk.lower(hac, state, args.test_every, "stationary", modes_train).compile()
    key = jax.random.split(jax.random.PRNGKey(10_000), len(seeds))
    eval_c = H.evaluate.lower(hac, state.agent, key, args.test_episodes, "stationary", modes_test).compile()
    compile_s = time.time() - t0

    record = {
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "seeds": seeds,
        "episodes": args.episodes,
        "test_every": args.test_every,
        "test_episodes": args.test_episodes,
        "levels": args.levels,
        "matmul_precision": structure.matmul_precision(cfg.hac),
        "config": cfg.to_dict(),
        "compile_s": round(compile_s, 2),
        "command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
        "after_episodes": [],
        "success": [],
        "success_per_seed": [],
        "mean_test_length": [],
    }
    train_s, train_steps = 0.0, 0
    print(f"compile {compile_s:.1f} s on {record['device']}; {len(seeds)} seeds")
    print(f"{'episodes':>9} {'success':>8} {'per seed':<40} {'train len':>9} {'s':>7}")
    for phase in range(args.episodes // args.test_every):
        t = time.time()
        state, m = train_c(state, modes_train)
        jax.block_until_ready(m)
        train_s += time.time() - t
        train_steps += int(m["length"].sum())
        key = jax.random.split(jax.random.PRNGKey(10_000 + phase), len(seeds))
        test = eval_c(state.agent, key, modes_test)
        per_seed = np.asarray(test["success"]).mean(axis=0)
        record["after_episodes"].append((phase + 1) * args.test_every)
        record["success"].append(float(per_seed.mean()))
        record["success_per_seed"].append([round(float(x), 3) for x in per_seed])
        record["mean_test_length"].append(float(np.asarray(test["length"]).mean()))
        record["final_success"] = record["success"][-1]
        record["wall_s"] = round(time.time() - t0, 1)
        record["train_s"] = round(train_s, 1)
        record["steps_per_s_per_run"] = round(train_steps / train_s / len(seeds), 1)
        record["steps_per_s_total"] = round(train_steps / train_s, 1)
        atomic_json(args.out, record)
        print(
            f"{record['after_episodes'][-1]:>9} {record['success'][-1]:>8.3f} "
            f"{str(record['success_per_seed'][-1]):<40} {float(m['length'].mean()):>9.1f} {record['wall_s']:>7.1f}",
            flush=True,
        )
    print(
        f"final success {record['final_success']:.3f}; training {record['steps_per_s_per_run']:.0f} primitive "
        f"steps/s per run, {record['steps_per_s_total']:.0f} summed; wall {record['wall_s']} s"
    )
    return record


if __name__ == "__main__":
    main()
