"""The `baselines` figure: test success over env steps, the axis every agent shares (Brax's agents count steps).

x of a test phase: env steps of training before it. Brax agents' rows carry it (`env_steps`); for the
episode-counted agents it is the sum of the lengths of the training episodes before the phase (train.csv),
so an agent that reaches its goals early sits further left. Per phase: x is the mean over runs, y the mean
(or IQM) over runs with its band, as in `plots`. One row of panels per env: all modes, then each mode.
"""

from __future__ import annotations

import os

import pandas as pd

from cohac_jax.plots import data, style


def env_steps_of(res: dict) -> pd.DataFrame | None:
    """tests.csv rows of a results dict with an `env_steps` column (None where it cannot be had)."""
    tests, train = res.get("tests"), res.get("train")
    if tests is None or not len(tests):
        return None
    if "env_steps" in tests:
        return tests
    if train is None or not len(train) or "length" not in train:
        return None
    train = train.sort_values(["run", "episode"])
    # steps done before episode e of a run: the cumulative lengths, shifted by one episode
    before = train.groupby("run")["length"].cumsum() - train["length"]
    steps = pd.DataFrame({"run": train["run"], "after_episodes": train["episode"], "env_steps": before})
    last = train.groupby("run").agg(after_episodes=("episode", "max"), env_steps=("length", "sum")).reset_index()
    last["after_episodes"] += 1  # a phase after the last training episode
    steps = pd.concat([steps, last], ignore_index=True).drop_duplicates(["run", "after_episodes"], keep="last")
    return tests.merge(steps, on=["run", "after_episodes"], how="inner")


def _curve(ax, tests: pd.DataFrame, mode: int | None, stat: str, label: str, color: str) -> bool:
    df = tests if mode is None else tests[tests["mode"] == mode]
    if not len(df):
        return False
    per_run = df.groupby(["after_episodes", "run"])["success"].mean().unstack("run").sort_index()
    x = df.groupby(["after_episodes", "run"])["env_steps"].first().unstack("run").sort_index().mean(axis=1)
    c, lo, hi = style._band(per_run, stat)
    style.plot_band(ax, x.to_numpy(), c, lo, hi, label, color, clip=(0.0, 1.0), marker=".")
    return True


def fig_baselines(preset: data.Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Success over env steps of every agent of the preset, one row of panels per env."""
    found = {k: data.as_results(v) for k, v in data.discover(preset).items()}
    found = {k: v for k, v in found.items() if v is not None}
    by_env: dict[str, dict[str, dict]] = {}
    for label, res in found.items():
        by_env.setdefault(str(data.env_of(res["config"]).get("name", "")), {})[label] = res
    n_modes = max([data._n_modes(r["config"], r) for r in found.values()] or [1])
    fig, axes = style._new(max(1, len(by_env)), 1 + n_modes if n_modes > 1 else 1)
    skipped = []
    for row, (_, runs) in enumerate(sorted(by_env.items()) or [("", {})]):
        for col, mode in enumerate([None, *range(n_modes)] if n_modes > 1 else [None]):
            ax, drawn = axes[row, col], []
            colors = style._colors([str(r["config"].get("agent", lbl)) for lbl, r in runs.items()])
            for label, res in runs.items():
                tests = env_steps_of(res)
                agent = str(res["config"].get("agent", label))
                if tests is None:
                    if col == 0:
                        skipped.append(label)
                    continue
                if _curve(ax, tests, mode, stat, style._display(agent), colors[agent]):
                    drawn.append(label)
            ax.set_xlabel("env steps of training")
            ax.set_ylabel("test success rate")
            ax.set_ylim(-0.03, 1.03)
            title = data.env_title(next(iter(runs.values()))["config"], n_modes) if runs else ""
            ax.set_title(f"{title}: {'all modes' if mode is None else f'mode {mode}'}", fontsize="medium")
            style.finish(ax, drawn)
    label = "IQM" if stat == "iqm" else "mean, 95% t-interval"
    return style._save(fig, out, f"Success over env steps ({label})", [s + " (no step counts)" for s in skipped])
