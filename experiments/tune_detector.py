"""Tune CoHAC's context detector (alpha, phi, sigma, delta, lr) on the 2-mode pendulum, CPU-sized.

The `quick` preset's cohac agent, shrunk (small networks, few updates, 200-step episodes, a mode switch every
10 episodes, no test phases) so a population of 8 settings x 6 seeds trains in about half a minute on a
2-core CPU. The objective is the detector's matched mode accuracy (per primitive step, modules matched to
modes), the storage SQLite, so the same command after a kill finishes the study. The study's first trial is
the detector's defaults; at the end the best trial and the defaults are trained again on fresh seeds, since
the best of many noisy trials flatters itself.

    python experiments/tune_detector.py            # 48 trials x 6 seeds, batches of 8: ~5 min on 2 CPU cores
    python experiments/tune_detector.py --trials 96 --storage sqlite:///runs/tune.db --study-name big
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

import jax
import optuna

import cohac_jax
from cohac_jax.tune.study import report

SPACE = {
    "detector.alpha": (0.002, 0.2, "log"),  # per-step smoothing of lambda
    "detector.phi": (0.02, 0.5),  # switch margin
    "detector.sigma": (0.05, 2.0, "log"),  # softmax temperature on unit-mean losses
    "detector.delta": (0.05, 5.0, "log"),  # Huber threshold
    "detector.lr": (1e-4, 3e-2, "log"),  # predictor Adam step
}


def base_config() -> cohac_jax.Config:
    """The quick preset's cohac config, shrunk to a CPU budget."""
    cfg = dict(cohac_jax.presets.get("quick").runs)["cohac"]
    return cfg.replace(
        env=cfg.env.replace(max_actions=200, switch_every=10),
        hac=cfg.hac.replace(hidden=(32, 32), batch_size=64, updates_per_episode=5, buffer_episodes=20),
        detector=cfg.detector.replace(window=100, batch_size=20, warmup_windows=4),
        protocol=cfg.protocol.replace(episodes=120, test_every=120, test_episodes_per_mode=0, chunk_episodes=40),
    )


def main(argv: list[str] | None = None) -> optuna.Study:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=48)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seeds", type=int, default=6)
    p.add_argument("--check-seeds", type=int, default=8, help="fresh seeds for best vs defaults (0: skip)")
    p.add_argument("--storage", default="sqlite:///runs/tune_detector.db")
    p.add_argument("--study-name", default="tune_detector_cpu")
    p.add_argument("--sampler-seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.storage.startswith("sqlite:///"):
        os.makedirs(os.path.dirname(os.path.abspath(a.storage[len("sqlite:///") :])), exist_ok=True)
    base = base_config()
    print("$", shlex.join(["python", *sys.argv]), flush=True)
    print(f"device: {jax.devices()[0].device_kind} ({os.cpu_count()} cores); optuna {optuna.__version__}")
    print(f"agent {base.agent}, env {base.env}, {base.protocol.episodes} episodes, {a.seeds} seeds per trial")
    print(f"hac {base.hac}\ndetector {base.detector}\nspace {SPACE}", flush=True)
    # a new study starts with the defaults, so the table shows what tuning bought
    study = optuna.create_study(storage=a.storage, study_name=a.study_name, direction="maximize", load_if_exists=True)
    if not study.trials:
        study.enqueue_trial({k: getattr(base.detector, k.split(".")[1]) for k in SPACE})
    t0 = time.time()
    study = cohac_jax.search(
        base,
        SPACE,
        objective="matched_accuracy",
        n_trials=a.trials,
        batch_size=a.batch_size,
        seeds=tuple(range(a.seeds)),
        storage=a.storage,
        study_name=a.study_name,
        sampler_seed=a.sampler_seed,
        progress=True,
    )
    text, _ = report(study, list(SPACE), top=10)
    print(text)
    default = study.trials[0]
    print(f"\ndefaults (trial 0): {default.value if default.value is not None else default.state.name}")
    print(f"best params: {study.best_trial.params}")
    print(f"search wall {time.time() - t0:.0f} s for {len(study.trials)} trials in the study")
    if a.check_seeds:
        seeds = tuple(range(100, 100 + a.check_seeds))  # none of the search's seeds
        pop = [dict(study.best_trial.params), dict(default.params)]
        t1 = time.time()
        res = cohac_jax.train(base, seeds=seeds, population=pop)
        for name, s in zip(("best", "defaults"), res.summary["settings"], strict=True):
            acc = s["detector_matched_accuracy"]
            print(f"{name:>8} on seeds {seeds}: matched accuracy {acc['mean']:.3f} per seed {acc['per_seed']}")
        print(f"check wall {time.time() - t1:.0f} s")
    return study


if __name__ == "__main__":
    main()
