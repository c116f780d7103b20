"""The main job's read-out (`cohac run` / `make run`): a short verdict and three figures of its results folder.

The folder is what `cohac train` writes for a preset: `preset.json` and one results directory per agent
(`config.json`, `tests.csv`, `train.csv`, `windows.csv`, `summary.json`, `checkpoints/`). Everything here reads
those files, so it works the same on a finished run, a resumed one, or a copy.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from cohac_jax import metrics as M
from cohac_jax import results as R
from cohac_jax.plots import data, forgetting, modes, style, success


def agent_dirs(run_dir: str) -> dict[str, str]:
    """label -> results directory of every agent of a run folder (in the preset's order)."""
    with open(os.path.join(run_dir, "preset.json")) as f:
        labels = json.load(f)["labels"]
    return {lbl: os.path.join(run_dir, lbl) for lbl in labels if os.path.isdir(os.path.join(run_dir, lbl))}


def final_success(tests) -> dict[int, tuple[float, float, int]]:
    """mode -> (mean, 95% t half-width, seeds) of greedy test success in the last test phase."""
    last = tests[tests["phase"] == tests["phase"].max()]
    out = {}
    for mode, g in last.groupby("mode"):
        per_seed = g.groupby("run")["success"].mean().to_numpy()
        mean, half = M.t_interval(per_seed)
        out[int(mode)] = (float(mean), float(half), len(per_seed))
    return out


def seed_success(tests):
    """run x mode table of greedy test success in the last test phase."""
    last = tests[tests["phase"] == tests["phase"].max()]
    return last.pivot_table(index="run", columns="mode", values="success")


def effect_line(cohac_tests, hac_tests) -> str:
    """Whether a run shows the main job's effect, judged per seed in the last test phase: CoHAC >= 0.8 in every
    mode, HAC <= 0.5 in some mode, each "yes" when more than half the seeds show it (with the counts)."""
    cohac_ok = (seed_success(cohac_tests) >= 0.8).all(axis=1)
    hac_low = (seed_success(hac_tests) <= 0.5).any(axis=1)
    most = lambda ok: f"{'yes' if 2 * int(ok.sum()) > len(ok) else 'no'} ({int(ok.sum())} of {len(ok)} seeds)"
    return f"  CoHAC >= 0.8 in every mode: {most(cohac_ok)}; HAC <= 0.5 in some mode: {most(hac_low)}"


def detector_quality(train, windows, n_modes: int) -> dict[str, Any]:
    """Matched accuracy (per primitive step, mean over seeds) and switch delays (detector windows from each true
    mode change until the active module maps to the new mode; inf: never within the block)."""
    s = R.summarize_frames(train.iloc[:0], train, windows.iloc[:0], n_modes)
    delays = []
    for _, g in windows.groupby("run"):
        delays.extend(M.switch_delays(g["active"].to_numpy(), g["true_mode"].to_numpy()).tolist())
    d = np.asarray(delays, dtype=np.float64)
    fin = d[np.isfinite(d)]
    return {
        "matched_accuracy": s["detector_matched_accuracy"]["mean"],
        "matched_accuracy_per_seed": s["detector_matched_accuracy"]["per_seed"],
        "switches": int(d.size),
        "missed": int(d.size - fin.size),
        "delay_median": float(np.median(fin)) if fin.size else float("nan"),
        "delay_max": float(fin.max()) if fin.size else float("nan"),
    }


def _fmt(mean: float, half: float) -> str:
    return f"{mean:.2f} +-{half:.2f}" if np.isfinite(half) else f"{mean:.2f}"


def verdict(run_dir: str) -> str:
    """Per agent and mode: final test success with its 95% t-interval over seeds; for agents with a detector,
    its matched accuracy and switch delays; then whether the run shows the effect (CoHAC >= 0.8 in every
    mode, HAC <= 0.5 in some mode), judged per seed: yes when more than half the seeds show it. A mean over the
    seeds is sunk by one weak seed, and about one CoHAC seed in six is weak (docs/results/main_job_population.md)."""
    lines, tests = [], {}
    for label, d in agent_dirs(run_dir).items():
        r = R.load(d)
        if not len(r["tests"]):
            lines.append(f"  {label:<8} no test phase")
            continue
        n_modes = int(r["tests"]["mode"].max() + 1)
        fs = final_success(r["tests"])
        tests[label] = r["tests"]
        after = int(r["tests"]["after_episodes"].max())
        cells = "   ".join(f"mode {m}: {_fmt(mu, h)}" for m, (mu, h, _) in fs.items())
        seeds = next(iter(fs.values()))[2]
        lines.append(f"  {label:<8} {cells}   ({seeds} seeds, after {after} episodes)")
        if len(r["windows"]) and "active" in r["windows"] and "steps_module_1" in r["train"]:
            q = detector_quality(r["train"], r["windows"], n_modes)
            w = r["config"]["detector"]["window"]
            lines.append(
                f"  {'':<8} detector: matched accuracy {q['matched_accuracy']:.3f}; switch delay median "
                f"{q['delay_median']:.0f}, max {q['delay_max']:.0f} windows of {w} steps over {q['switches']} "
                f"mode changes, {q['missed']} missed"
            )
    head = "Verdict: greedy test success in the last test phase, mean +- 95% t-interval over seeds"
    out = [head, *lines]
    if "cohac" in tests and "hac" in tests:
        out.append(effect_line(tests["cohac"], tests["hac"]))
    return "\n".join(out)


def _mark_blocks(ax, cfg: dict, episodes: int, mode: int, n_modes: int) -> None:
    """Dotted lines at the mode changes and, for a cyclic schedule, the blocks trained in `mode` shaded."""
    env = cfg["env"]
    every = int(env["switch_every"])
    forgetting.mode_change_markers(ax, every, episodes)
    ax.set_xlim(0, episodes)  # every panel on the same axis, from the first training episode
    if env.get("schedule", "cyclic") != "cyclic":  # a random schedule differs per seed: no shading
        return
    for j, start in enumerate(range(0, episodes, every)):
        if j % n_modes == mode:
            ax.axvspan(start, min(start + every, episodes), color="0.85", alpha=0.5, lw=0, zorder=0)


def figures(run_dir: str, out_dir: str | None = None, trace_seed: int = 0) -> list[str]:
    """Three figures of the run: test success per mode, test episode length per mode (both over training, mode
    changes dotted, the blocks trained in that panel's mode shaded) and CoHAC's predicted vs true mode for one
    seed (thesis figure 5.7's kind). Returns the paths written."""
    out_dir = out_dir or os.path.join(run_dir, "figures")
    dirs = agent_dirs(run_dir)
    runs = {lbl: R.load(d) for lbl, d in dirs.items()}
    cfg = next(iter(runs.values()))["config"]
    episodes = int(cfg["protocol"]["episodes"])
    n_modes = int(max(r["tests"]["mode"].max() for r in runs.values() if len(r["tests"])) + 1)
    title = f"{data.env_title(cfg, n_modes)}; shaded: episodes trained in that mode"
    written = []
    for name, draw in (("success", success.success_over_training), ("length", success.length_over_training)):
        fig, axes = style._new(1, n_modes)
        for m in range(n_modes):
            ax = axes[0, m]
            draw(ax, runs, mode=m, legend=m == 0)
            _mark_blocks(ax, cfg, episodes, m, n_modes)
            ax.set_title(f"tested in mode {m}", fontsize="medium")
        written.append(
            style._save(fig, os.path.join(out_dir, f"main_{name}.png"), f"Test {name} over training: {title}")
        )
    if "cohac" in runs:
        fig, axes = style._new(1, 1, width=11.0, height=3.8)
        res = runs["cohac"]
        run = int(sorted(res["train"]["run"].unique())[trace_seed])
        modes.mode_trace(axes[0, 0], res, run=run, n_modes=n_modes)
        written.append(style._save(fig, os.path.join(out_dir, "main_mode_trace.png"), "CoHAC: predicted vs true mode"))
    return written
