"""The ant's CPU-size runs as a committed record: tables (the large ones gzipped), a README of test success per
phase, training per mode block and the detector's assignment, and the figures of the runs as they stand.

    python experiments/ant_cpu_record.py --out docs/results/DIR  RUN_DIR:PRESET:LABEL [...]

Each RUN_DIR is a results directory of `cohac train --preset PRESET --agent LABEL --out RUN_DIR` (finished or
not: a run still going is recorded as far as its tables go). The figures: each preset's figure over the runs
recorded for it (`plots.draw_all`), drawn into --figures (default --out/figures/). RUN_DIR:PRESET:LABEL:OTHER[,...]
also draws the run in preset OTHER's figure (an agent both presets train with one config, its tables recorded once).
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil

import pandas as pd

from cohac_jax import plots
from cohac_jax.experiment import presets


def _copy_tables(src: str, dst: str) -> None:
    os.makedirs(dst, exist_ok=True)
    for name in ("config.json", "summary.json", "tests.csv"):
        if os.path.exists(os.path.join(src, name)):
            shutil.copyfile(os.path.join(src, name), os.path.join(dst, name))
    for t in ("train", "windows"):
        f = os.path.join(src, f"{t}.csv")
        if os.path.exists(f):
            with open(f, "rb") as fi, open(os.path.join(dst, f"{t}.csv.gz"), "wb") as raw:
                with gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as fo:
                    shutil.copyfileobj(fi, fo)


def _section(src: str, preset: str, label: str, episodes: int) -> list[str]:
    cfg = json.load(open(os.path.join(src, "config.json")))
    seeds = cfg["seeds"]
    tr = pd.read_csv(os.path.join(src, "train.csv"))
    done = int(tr.episode.max()) + 1
    cmd = f"cohac train --preset {preset} --agent {label} --seeds {len(seeds)} --out DIR"
    out = [f"## `{preset}/{label}` (`{cmd}`): {done} of {episodes} episodes\n"]
    te = pd.read_csv(os.path.join(src, "tests.csv"))
    if len(te):
        per = cfg["protocol"]["test_episodes_per_mode"]
        tab = te.groupby(["after_episodes", "mode", "seed"]).success.mean().unstack(["mode", "seed"])
        modes = sorted({m for m, _ in tab.columns})
        out.append(
            f"Greedy test success ({per} episodes per mode and seed): the mean over seeds {seeds}, then each seed:\n"
        )
        out.append("| after episodes | " + " | ".join(f"mode {m}" for m in modes) + " | per seed |")
        out.append("| --- | " + " | ".join("---" for _ in modes) + " | --- |")
        for a, r in tab.iterrows():
            means = [r[m].mean() for m in modes]
            seed = ", ".join("/".join(f"{r[(m, s)]:.2f}" for m in modes) for s in seeds)
            out.append(f"| {a} | " + " | ".join(f"{v:.2f}" for v in means) + f" | {seed} |")
        out.append("")
    tr["block"] = tr.episode // 200
    g = tr.groupby("block").agg(success=("success", "mean"), length=("length", "mean"), reached=("reached_1", "mean"))
    out.append(
        "Training episodes per 200-episode mode block (mean over seeds and episodes): success, length in actions, the "
        "share of level-1 subgoals the bottom level reached:\n"
    )
    out.append("| block | success | length | subgoals reached |\n| --- | --- | --- | --- |")
    for b, r in g.iterrows():
        out.append(f"| {b * 200}-{b * 200 + 199} | {r.success:.3f} | {r.length:.0f} | {r.reached:.3f} |")
    if "active_module" in tr and cfg["agent"] in ("cohac", "flat_cohac"):
        ct = pd.crosstab(tr.true_mode, tr.active_module)
        rows = "; ".join(
            f"mode {m}: " + ", ".join(f"module {k} {int(v)}" for k, v in r.items()) for m, r in ct.iterrows()
        )
        out.append(f"\nTraining episodes by true mode and the module acting at the episode's end: {rows}")
    out.append("")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default="The ant's CPU-size runs")
    ap.add_argument("--figures", default=None, help="where the figures go (default: --out/figures)")
    ap.add_argument("--preface", default=None, help="a markdown file: the reading, put after the title")
    ap.add_argument("runs", nargs="+", help="RUN_DIR:PRESET:LABEL")
    a = ap.parse_args()
    lines: list[str] = []
    by_preset: dict[str, list[tuple[str, str]]] = {}
    for spec in a.runs:
        run, preset, label, *also = spec.split(":")
        src = os.path.join(run, label) if os.path.isdir(os.path.join(run, label)) else run
        p = presets.get(preset)
        _copy_tables(src, os.path.join(a.out, preset, label))
        lines += _section(src, preset, label, dict(p.runs)[label].protocol.episodes)
        for name in [preset, *(also[0].split(",") if also else [])]:
            by_preset.setdefault(name, []).append((label, src))
    figs = []
    for preset, runs in by_preset.items():
        p = presets.get(preset)
        d = os.path.join(a.out, "_figure_input", preset)
        os.makedirs(d, exist_ok=True)
        info = {"name": p.name, "figure": p.figure, "title": p.title, "labels": [lbl for lbl, _ in runs]}
        if not all(lbl in dict(p.runs) for lbl, _ in runs):
            raise SystemExit(f"{preset} trains {[lbl for lbl, _ in p.runs]}, not all of {[lbl for lbl, _ in runs]}")
        json.dump(info, open(os.path.join(d, "preset.json"), "w"))
        for label, src in runs:
            _copy_tables(src, os.path.join(d, label))
        figs += plots.draw_all(d, a.figures or os.path.join(a.out, "figures"))
    shutil.rmtree(os.path.join(a.out, "_figure_input"), ignore_errors=True)
    head = f"# {a.title}\n\n" + (open(a.preface).read().strip() + "\n\n" if a.preface else "")
    with open(os.path.join(a.out, "README.md"), "w") as f:
        f.write(head + "\n".join(lines) + "\n")
    print("\n".join(["wrote", os.path.join(a.out, "README.md"), *figs]))


if __name__ == "__main__":
    main()
