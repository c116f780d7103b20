"""A markdown table of every results directory under DIR (e.g. the output of `cohac grid` or `cohac train`).

    python -m cohac_jax.grid.report DIR [--json FILE]

Per agent: training episodes its tables hold, last test phase (after how many episodes), success mean
with 95% t-interval and per mode, the best phase's mean, detector matched accuracy and modules used.
Works on runs stopped before their end (no summary.json): everything is computed from the tables.
"""

from __future__ import annotations

import argparse
import json
import os

from cohac_jax import results as R
from cohac_jax.envs.mode_table import n_modes_of


def rows_of(d: dict, label: str) -> list[dict]:
    """One row per population setting of a loaded results directory (`results.load`)."""
    cfg, tests, train, windows = d["config"], d["tests"], d["train"], d["windows"]
    n_modes = n_modes_of(cfg["env"])
    population = cfg.get("population") or [{}]
    out = []
    # a population's tables hold every setting (column `setting`): one row each
    for k, values in enumerate(population):
        t_, tr_, w_ = (R.of_setting(x, k) for x in (tests, train, windows))
        s = R.summarize_frames(t_, tr_, w_, n_modes=n_modes)
        out.append(
            {
                "dir": label + (f" {json.dumps(values)}" if len(population) > 1 else ""),
                "agent": cfg["agent"],
                "seeds": len(cfg["seeds"]),
                "episodes_done": _episodes_done(tr_, t_),
                "episodes_planned": cfg["protocol"]["episodes"],
                **s,
            }
        )
    return out


def _episodes_done(train, tests) -> int:
    if len(train):
        return int(train["episode"].max()) + 1
    # the Brax agents (experiment.brax_agents) keep no train.csv: their last test phase's protocol point
    return int(tests["after_episodes"].max()) if len(tests) and "env_steps" in tests else 0


def rows(root: str) -> list[dict]:
    out = []
    for dirpath, _, files in sorted(os.walk(root)):
        if "config.json" in files and "tests.csv" in files:
            out += rows_of(R.load(dirpath), os.path.relpath(dirpath, root))
    return out


def table(rs: list[dict]) -> str:
    head = (
        "| run | agent | episodes | last test after | success (95% CI) | per mode | best phase | matched acc "
        "| modules used |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rs:
        fs = r.get("final_success")
        per_mode = r.get("final_success_per_mode", {})
        pm = " / ".join(f"{v['mean']:.2f}" for _, v in sorted(per_mode.items(), key=lambda kv: int(kv[0])))
        acc = r.get("detector_matched_accuracy", {}).get("mean")
        lines.append(
            f"| {r['dir']} | {r['agent']} | {r['episodes_done']}/{r['episodes_planned']} | "
            f"{r.get('final_after_episodes', '-')} | "
            + (f"{fs['mean']:.3f} +- {fs['ci95']:.3f}" if fs else "-")
            + f" | {pm or '-'} | {r.get('best_success', float('nan')):.3f} | "
            + (f"{acc:.3f}" if acc is not None else "-")
            + f" | {r.get('modules_used', '-')} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rs = rows(a.root)
    print(table(rs))
    if a.json:
        R.atomic_write_json(a.json, rs)


if __name__ == "__main__":
    main()
