"""The main job's cohac over many seeds and candidate learning settings, one compiled program per group of
candidates (a group shares its shapes; candidates inside it differ in traced numbers): which setting fails in
fewest seeds (a seed fails when CoHAC ends below 0.8 test success in some mode).

    python experiments/main_job_population.py --out DIR --group tn [--seeds 24] [--episodes 1200] [--matmul float32]
    python experiments/main_job_population.py --summarize DIR      # DIR/population.json from the tables so far

Every candidate runs with the action-response detector (`spawn_test = "action"`, `close_at_episode_end`),
which removes the thesis detector's premature and missing spawns; the candidates differ in learning. Each
group trains into DIR/<group>/ (its candidate names in DIR/<group>/candidates.json); `--summarize` reads every
group's tests table, also of a run still going, and writes DIR/population.json: per candidate and test phase,
per seed, the success in each mode and the count of seeds that pass (>= 0.8 in every mode). On a GPU
`--matmul float32` keeps the CPU's matmul precision. Several `--group` processes may share one GPU (MPS).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import cohac_jax
from cohac_jax.experiment.presets import apply_overrides, get
from cohac_jax.results import ResultsStore, atomic_write_json

ROUND1 = {
    "action": {},
    "action_lr3e-4": {"hac.actor_lr": 3e-4, "hac.critic_lr": 3e-4},
    "action_actor_lr3e-4": {"hac.actor_lr": 3e-4},
    "action_noise0.05": {"hac.noise": 0.05},
    "action_gamma0.98": {"hac.gamma": 0.98},
}
LR = {"hac.actor_lr": 3e-4, "hac.critic_lr": 3e-4}
LR5 = {"hac.actor_lr": 5e-4, "hac.critic_lr": 5e-4}
LR2 = {"hac.actor_lr": 2e-3, "hac.critic_lr": 2e-3}
LR15 = {"hac.actor_lr": 1.5e-3, "hac.critic_lr": 1.5e-3}
LR3 = {"hac.actor_lr": 3e-3, "hac.critic_lr": 3e-3}
N5 = {"hac.noise": 0.05}
# group -> (overrides of the group's shapes, {candidate: traced settings})
GROUPS: dict[str, tuple[list[str], dict[str, dict]]] = {
    # the 2026-12-23 round (docs/results/gpu_h100_2026-12-23/main_job_population/)
    "plain": ([], ROUND1),
    "tn": (["hac.target_networks=true"], ROUND1),
    # the next round: target networks with less noise, slower targets and rates, larger and fewer minibatches
    "tn2": (
        ["hac.target_networks=true"],
        {
            "noise0.05": N5,
            "noise0.05_tau0.01": {**N5, "hac.tau": 0.01},
            "noise0.05_tau0.02": {**N5, "hac.tau": 0.02},
            "noise0.05_actor_lr3e-4": {**N5, "hac.actor_lr": 3e-4},
            "noise0.05_lr5e-4": {**N5, **LR5},
        },
    ),
    "tn_b256": (
        ["hac.target_networks=true", "hac.batch_size=256", "hac.updates_per_episode=50"],
        {
            "noise0.05": N5,
            "noise0.05_tau0.01": {**N5, "hac.tau": 0.01},
            "noise0.05_lr5e-4": {**N5, **LR5},
            "noise0.1": {},
        },
    ),
    "lr": (
        [],
        {"lr3e-4": LR, "lr3e-4_noise0.05": {**LR, **N5}, "lr5e-4_noise0.05": {**LR5, **N5}, "noise0.05": N5},
    ),
    "tn_b400": (
        ["hac.target_networks=true", "hac.batch_size=400", "hac.updates_per_episode=25"],
        {"noise0.05": N5, "noise0.05_lr5e-4": {**N5, **LR5}, "noise0.05_tau0.01": {**N5, "hac.tau": 0.01}},
    ),
    # learning rates annealed to a tenth over each module's first 40k updates (hac.lr_decay_updates)
    "decay40k": (
        ["hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {"lr1e-3": {}, "noise0.05": N5, "lr2e-3_noise0.05": {**LR2, **N5}},
    ),
    "tn_decay40k": (
        ["hac.target_networks=true", "hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {"noise0.05": N5, "noise0.1": {}, "noise0.05_tau0.02": {**N5, "hac.tau": 0.02}},
    ),
    # the best of the rounds above again, on fresh seeds (--first-seed)
    "confirm_tn": (["hac.target_networks=true"], {"noise0.05_tau0.02": {**N5, "hac.tau": 0.02}, "noise0.05": N5}),
    "confirm_tn_decay": (
        ["hac.target_networks=true", "hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {"noise0.05_tau0.02": {**N5, "hac.tau": 0.02}, "lr2e-3_noise0.05_tau0.02": {**LR2, **N5, "hac.tau": 0.02}},
    ),
    "confirm_decay": (
        ["hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {"lr2e-3_noise0.05": {**LR2, **N5}, "lr3e-3_noise0.05": {"hac.actor_lr": 3e-3, "hac.critic_lr": 3e-3, **N5}},
    ),
    "replicate_decay": (
        ["hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {
            "lr2e-3_noise0.05": {**LR2, **N5},
            "lr1.5e-3_noise0.05": {"hac.actor_lr": 1.5e-3, "hac.critic_lr": 1.5e-3, **N5},
        },
    ),
    # the preset's learning against clipped double Q and LayerNorm, on fresh seeds (--first-seed 300)
    **{
        f"stab_{name}": (
            ["hac.lr_decay_updates=40000", "hac.lr_final=0.1", *shape],
            {"lr1.5e-3_noise0.05": {**LR15, **N5}, "lr3e-3_noise0.05": {**LR3, **N5}},
        )
        for name, shape in {
            "preset": [],
            "dq": ["hac.double_q=true"],
            "ln_critic": ["hac.layer_norm=critic"],
            "ln_both": ["hac.layer_norm=both"],
            "ln_critic_dq": ["hac.layer_norm=critic", "hac.double_q=true"],
        }.items()
    },
    # the decay's end and length, and random actions, over 1200 episodes on fresh seeds (--first-seed 400)
    "sched_preset": (
        ["hac.lr_decay_updates=40000", "hac.lr_final=0.1"],
        {
            "lr1.5e-3_noise0.05": {**LR15, **N5},
            "rap0.1": {**LR15, **N5, "hac.random_action_prob": 0.1},
            "rap0.3": {**LR15, **N5, "hac.random_action_prob": 0.3},
        },
    ),
    "sched_final0.02": (["hac.lr_decay_updates=40000", "hac.lr_final=0.02"], {"lr1.5e-3_noise0.05": {**LR15, **N5}}),
    "sched_decay80k": (["hac.lr_decay_updates=80000", "hac.lr_final=0.05"], {"lr1.5e-3_noise0.05": {**LR15, **N5}}),
    "sched_decay20k": (["hac.lr_decay_updates=20000", "hac.lr_final=0.1"], {"lr1.5e-3_noise0.05": {**LR15, **N5}}),
}


def per_seed(tests) -> dict:
    out = {}
    for after, g in tests.groupby("after_episodes"):
        m = g.pivot_table(index="run", columns="mode", values="success")
        ok = (m >= 0.8).all(axis=1)
        out[int(after)] = {"pass": int(ok.sum()), "seeds": int(len(m)), "per_seed": np.round(m.to_numpy(), 3).tolist()}
    return out


def summarize(root: str) -> dict:
    """DIR/population.json from every group's tests table (complete phases only)."""
    record: dict = {"candidates": {}, "groups": {}}
    for group in sorted(os.listdir(root)):
        meta = os.path.join(root, group, "candidates.json")
        if not os.path.exists(meta):
            continue
        info = json.load(open(meta))
        record["groups"][group] = info
        try:
            tests = ResultsStore.load(os.path.join(root, group)).frame("tests")
        except (FileNotFoundError, ValueError):
            continue
        if not len(tests):
            continue
        for k, name in enumerate(info["candidates"]):
            part = tests[tests["setting"] == k] if "setting" in tests else tests
            record["candidates"][f"{group}/{name}"] = per_seed(part)
    atomic_write_json(os.path.join(root, "population.json"), record)
    return record


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out")
    ap.add_argument("--group", choices=sorted(GROUPS), action="append", help="repeatable; default plain")
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds FIRST .. FIRST+SEEDS-1")
    ap.add_argument("--episodes", type=int, default=1200)
    ap.add_argument("--test-every", type=int, default=100)
    ap.add_argument("--test-episodes", type=int, default=20, help="test episodes per mode and phase")
    ap.add_argument("--matmul", default=None)
    ap.add_argument("--smoke", action="store_true", help="the main-smoke preset (a CPU check of this script)")
    ap.add_argument("--target-networks", action="store_true", help="the 2026-12-23 round: groups plain and tn")
    ap.add_argument("--summarize", metavar="DIR", help="only write DIR/population.json from the tables so far")
    a = ap.parse_args()
    if a.summarize:
        for n, v in summarize(a.summarize)["candidates"].items():
            print(n, {k: f"{x['pass']}/{x['seeds']}" for k, x in v.items()}, flush=True)
        return
    if not a.out:
        ap.error("--out is required")
    groups = a.group or (["plain", "tn"] if a.target_networks else ["plain"])
    cfg = dict(get("main-smoke" if a.smoke else "main").runs)["cohac"]
    cfg = cfg.replace(
        seeds=tuple(range(a.first_seed, a.first_seed + a.seeds)),
        protocol=cfg.protocol.replace(
            episodes=a.episodes,
            test_every=a.test_every,
            test_episodes_per_mode=a.test_episodes,
            chunk_episodes=min(100, a.episodes),
        ),
        detector=cfg.detector.replace(spawn_test="action", close_at_episode_end=True),
        # the groups' settings are changes from the learning the preset had when they ran (the library's defaults)
        hac=cfg.hac.replace(
            matmul_precision=a.matmul, noise=0.1, actor_lr=1e-3, critic_lr=1e-3, lr_decay_updates=0, lr_final=0.1
        ),
    )
    import jax

    for group in groups:
        overrides, candidates = GROUPS[group]
        base = apply_overrides(cfg, overrides)
        out = os.path.join(a.out, group)
        os.makedirs(out, exist_ok=True)
        names = list(candidates)
        info = {"overrides": overrides, "candidates": names, "settings": [candidates[n] for n in names]}
        info.update(
            device=str(jax.devices()[0].device_kind), seeds=a.seeds, first_seed=a.first_seed, episodes=a.episodes
        )
        atomic_write_json(os.path.join(out, "candidates.json"), info)
        t = time.time()
        cohac_jax.train(base, out=out, progress=False, population=[candidates[n] for n in names])
        atomic_write_json(os.path.join(out, "candidates.json"), {**info, "wall_s": round(time.time() - t, 1)})
    for n, v in summarize(a.out)["candidates"].items():
        print(n, {k: f"{x['pass']}/{x['seeds']}" for k, x in v.items()}, flush=True)


if __name__ == "__main__":
    main()
