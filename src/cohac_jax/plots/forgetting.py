"""Forgetting under mode changes (figure 5.5): training-episode length per episode with the mode changes
marked."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.axes import Axes

from cohac_jax.plots.data import (
    Pick,
    Source,
    _episodes,
    _n_modes,
    _switch_every,
    as_results,
    col,
    env_title,
    max_length,
)
from cohac_jax.plots.modes import global_steps
from cohac_jax.plots.style import TRUE_COLOR, _band, _colors, _display, _new, _save, finish, plot_band

log = logging.getLogger(__package__)  # the package's logger: warnings read `cohac_jax.plots` as before the split


def train_length_over_training(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    smooth: int = 1,
    stat: str = "mean",
    names: Mapping[str, str] | None = None,
    legend: bool = True,
) -> list[str]:
    """Training-episode length per training episode (train.csv), mean over runs with 95% band; `smooth`
    > 1 applies a centred rolling mean over that many episodes to each run first."""
    drawn, colors = [], _colors(list(results_by_label))
    for label, res in results_by_label.items():
        res = as_results(res)
        train = None if res is None else res["train"]
        e, r, n = col(train, "episode"), col(train, "run"), col(train, "length")
        if not (e and r and n) or not len(train):
            log.warning("%s: no train.csv lengths; skipped", label)
            continue
        table = train.groupby([e, r])[n].mean().unstack(r).sort_index()
        if smooth > 1:
            table = table.rolling(smooth, center=True, min_periods=1).mean()
        c, lo, hi = _band(table, stat)
        clip = (0.0, max_length(res))  # display only: a t-interval of few runs can leave the feasible range
        plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), colors[label], clip=clip, lw=1.0)
        drawn.append(label)
    ax.set_xlabel("training episode")
    ax.set_ylabel(
        "training episode length (primitive steps)" + (f"\nrolling mean over {smooth} episodes" if smooth > 1 else "")
    )
    ax.set_ylim(bottom=0)
    finish(ax, drawn, legend)
    return drawn


def mode_change_markers(
    ax: Axes, switch_every: int | None, episodes: int | None, label: str = "mode change", **kw
) -> int:
    """Dotted vertical lines at every mode change (multiples of `switch_every` below `episodes`).
    Returns the number of lines drawn (0 when either argument is missing)."""
    if not switch_every or not episodes:
        return 0
    xs = np.arange(switch_every, episodes, switch_every)
    style = dict(color=TRUE_COLOR, ls=":", lw=1.0, alpha=0.8)
    style.update(kw)
    for j, x in enumerate(xs):
        ax.axvline(x, label=label if j == 0 else None, **style)
    return len(xs)


def fig_5_5(preset: Source, out: str | os.PathLike, smooth: int = 10) -> str:
    """HAC's training-episode length per episode with the mode changes marked (dotted lines)."""
    pick = Pick(preset, [("hac", ())], "5.5")
    fig, axes = _new(1, 1, width=10.0, height=4.2)
    ax = axes[0, 0]
    drawn = train_length_over_training(ax, pick.runs, smooth=smooth, legend=False)
    cfg = pick.any_config()
    res = pick.runs.get("hac")
    if drawn:
        n = mode_change_markers(ax, _switch_every(cfg), _episodes(cfg, res))
        if not n:  # no schedule in the config: mark where run 0's true mode changed
            train = res["train"]
            eps = global_steps(train, int(train[col(train, "run")].min())) if col(train, "run") else None
            if eps is not None:
                ch = eps["episode"].to_numpy()[1:][np.diff(eps["true_mode"].to_numpy()) != 0]
                for j, x in enumerate(ch):
                    ax.axvline(x, color=TRUE_COLOR, ls=":", lw=1.0, label="mode change" if j == 0 else None)
        ax.legend(loc="upper right", fontsize="small")
    env = env_title(cfg, _n_modes(cfg, res) if res else None)
    return _save(fig, out, f"Figure 5.5: HAC training episode length{': ' + env if env else ''}", pick.missing)
