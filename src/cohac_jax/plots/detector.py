"""The detector's own figures (5.11, 5.12, 5.13): the active module's window loss and the number of live
modules over training (windows.csv), next to success and a mode trace."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax.plots.data import Pick, Results, Source, _groups, _n_modes, as_results, col, env_title, find
from cohac_jax.plots.modes import mode_trace
from cohac_jax.plots.style import _band, _colors, _display, _panel, _save, finish, plot_band
from cohac_jax.plots.success import success_over_training

log = logging.getLogger(__package__)  # the package's logger: warnings read `cohac_jax.plots` as before the split


def _nice_bin(n: int, target_bins: int) -> int:
    """The smallest of 1, 2, 5, 10, 20, 25, 50, 100, ... episodes giving at most `target_bins` bins of n."""
    for base in (1, 10, 100, 1000, 10_000):
        for m in (1, 2, 2.5, 5):
            b = int(m * base)
            if b >= 1 and b == m * base and n / b <= target_bins:
                return b
    return max(1, n // target_bins)


def _per_episode_window_stat(results_by_label: Mapping[str, Any], key: str, bin_episodes: int | None):
    for i, (label, res) in enumerate(results_by_label.items()):
        res = as_results(res)
        w = None if res is None else res["windows"]
        e, r, v = col(w, "episode"), col(w, "run"), col(w, key)
        if not (e and r and v) or not len(w):
            log.warning("%s: no windows.csv '%s' column; skipped", label, key)
            continue
        b = bin_episodes or _nice_bin(int(w[e].max()) + 1, 60)
        x = (w[e] // b) * b + (b - 1) / 2.0
        table = w.assign(_x=x).groupby(["_x", r])[v].mean().unstack(r).sort_index()
        yield i, label, table, b


def module_loss(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    bin_episodes: int | None = None,
    stat: str = "mean",
    names: Mapping[str, str] | None = None,
    logy: bool = True,
    legend: bool = True,
) -> list[str]:
    """The active module's window loss (windows.csv) over training: per run the mean over the windows of
    `bin_episodes` consecutive episodes (default: about 60 bins), then mean over runs with 95% band."""
    drawn, b, centers, colors = [], None, [], _colors(list(results_by_label))
    for _, label, table, bins in _per_episode_window_stat(results_by_label, "loss", bin_episodes):
        b = bins
        c, lo, hi = _band(table, stat)
        plot_band(
            ax, table.index.to_numpy(), c, lo, hi, _display(label, names), colors[label], clip=(0.0, np.inf)
        )  # a Huber loss is >= 0
        drawn.append(label)
        centers.append(c[np.isfinite(c)])
    ax.set_xlabel("training episode")
    ax.set_ylabel("active module's window loss" + (f"\nmean over {b}-episode bins" if b and b > 1 else ""))
    c = np.concatenate(centers) if centers else np.zeros(0)
    if logy and c.size and c.min() > 0 and c.max() / c.min() > 10:  # log only where it spans a decade
        ax.set_yscale("log")
        ax.set_ylim(bottom=c.min() / 3)
    finish(ax, drawn, legend)
    return drawn


def live_modules_over_training(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    bin_episodes: int | None = None,
    names: Mapping[str, str] | None = None,
    legend: bool = True,
) -> list[str]:
    """Number of live detector modules (windows.csv n_live) over training, mean over runs with 95% band."""
    drawn, colors = [], _colors(list(results_by_label))
    for _, label, table, _ in _per_episode_window_stat(results_by_label, "n_live", bin_episodes):
        c, lo, hi = _band(table, "mean")
        plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), colors[label])
        drawn.append(label)
    ax.set_xlabel("training episode")
    ax.set_ylabel("live detector modules")
    ax.set_ylim(bottom=0)
    ax.yaxis.get_major_locator().set_params(integer=True)
    finish(ax, drawn, legend)
    return drawn


def _trace_panel(ax: Axes, res: Results | None, run: int, letter: str, title: str, empty: str) -> None:
    """Panel `letter`: one run's mode trace, titled `title` (format fields: run, env) and its accuracy; where the
    agent is missing, an empty panel titled `empty`."""
    if res is None:
        finish(ax, [])
        _panel(ax, letter, empty)
        return
    info = mode_trace(ax, res, run=run, n_modes=_n_modes(res["config"], res), title=False)
    text = title.format(run=run, env=env_title(res["config"]))
    _panel(ax, letter, f"{text} (accuracy {100 * info['accuracy']:.1f}%)")


_UNKNOWN = ("cohac_5modules", "cohac_unknown", "cohac_unknown_modes", "cohac")
_ACTION = "cohac_action"  # the library's default detector, beside the thesis's where a preset runs it


def fig_5_11(preset: Source, out: str | os.PathLike, run: int = 0, stat: str = "mean") -> str:
    """Unknown number of modes (more modules allowed than modes): success vs the oracle, a mode trace of one
    run and, when windows.csv has it, the number of live modules."""
    pick = Pick(preset, [(_UNKNOWN[0], _UNKNOWN[1:]), (_ACTION, ()), ("oracle", ())], "5.11", optional=(_ACTION,))
    names = {_UNKNOWN[0]: "CoHAC, number of modes unknown", _ACTION: "CoHAC, default detector, modes unknown"}
    res = pick.runs.get(_UNKNOWN[0], pick.runs.get(_ACTION))  # the trace: the thesis detector's where it ran
    live = {k: r for k, r in pick.only(_UNKNOWN[0], _ACTION).items() if col(r["windows"], "n_live")}
    live = {k: r for k, r in live.items() if len(r["windows"]) > 0}
    has_live = bool(live)
    fig = Figure(figsize=(16.5 if has_live else 12.5, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    widths = [1.0, 1.6] + ([0.9] if has_live else [])
    axes = fig.subplots(1, len(widths), gridspec_kw={"width_ratios": widths})
    success_over_training(axes[0], pick.runs, stat=stat, names=names)
    _panel(axes[0], "a", "Success rate")
    cfg = pick.any_config()
    _trace_panel(axes[1], res, run, "b", "Predicted vs true mode, run {run}", "Predicted vs true mode")
    if has_live:
        live_modules_over_training(axes[2], live, names=names, legend=False)
        mm = find(res["config"], "max_modules")
        if isinstance(mm, int):
            axes[2].axhline(mm, color="gray", ls="--", lw=1, label=f"allowed ({mm})")
            axes[2].set_ylim(0, max(mm, axes[2].get_ylim()[1]) + 0.5)
            axes[2].legend(loc="lower right", fontsize="small")
        _panel(axes[2], "c", "Live modules")
    return _save(fig, out, f"Figure 5.11: unknown number of modes: {env_title(cfg, _n_modes(cfg, res))}", pick.missing)


_LINEAR = ("cohac_linear", ("linear", "cohac"))
_MLP = ("cohac_mlp", ("mlp", "cohac_nonlinear"))


def fig_5_12(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Linear vs MLP detector: the active module's window loss per environment, and a mode trace of one MLP
    run. The preset holds cohac_linear / cohac_mlp directly, or one subdirectory per environment."""
    groups = _groups(preset) or {"": {}}
    panels = []
    missing: list[str] = []
    for g, found in groups.items():
        pick = Pick(found, [_LINEAR, _MLP], f"5.12{'/' + g if g else ''}")
        missing += [f"{g}/{m}" if g else m for m in pick.missing]
        if pick.runs:
            panels.append((g, pick))
    if not panels:
        panels = [("", Pick({}, [], "5.12"))]
    ncols = len(panels) + 1
    fig = Figure(figsize=(5.2 * ncols + 1.5, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    widths = [1.0] * len(panels)
    widths.insert(1, 1.5)
    axes = fig.subplots(1, ncols, gridspec_kw={"width_ratios": widths})
    names = {"cohac_linear": "Linear predictor", "cohac_mlp": "MLP predictor (3 x 128)"}
    loss_axes = [axes[0]] + list(axes[2:])
    letters = iter("acdefgh")
    for ax, (g, pick) in zip(loss_axes, panels, strict=True):
        module_loss(ax, pick.runs, names=names)
        cfg = pick.any_config()
        _panel(ax, next(letters), f"Active module loss: {env_title(cfg) or g or 'env'}")
    mlp = next(((g, p) for g, p in panels if "cohac_mlp" in p.runs), None)
    res = mlp[1].runs["cohac_mlp"] if mlp is not None else None
    _trace_panel(axes[1], res, run, "b", "MLP detector, run {run}: {env}", "MLP detector trace")
    return _save(fig, out, "Figure 5.12: linear vs MLP next-state predictor", missing)


def fig_5_13(preset: Source, out: str | os.PathLike, run: int = 0, stat: str = "mean") -> str:
    """Persistent-buffer detector vs the chosen one: success, active-module loss, and a trace of the buffer
    variant."""
    pick = Pick(preset, [("cohac", ()), ("cohac_buffer", ("buffer",)), (_ACTION, ())], "5.13", optional=(_ACTION,))
    fig = Figure(figsize=(17.0, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.0, 1.5]})
    names = {
        "cohac": "CoHAC (window-only detector)",
        "cohac_buffer": "Persistent-buffer detector",
        _ACTION: "CoHAC, default detector (action test)",
    }
    success_over_training(axes[0], pick.runs, stat=stat, names=names)
    _panel(axes[0], "a", "Success rate")
    module_loss(axes[1], pick.runs, names=names)
    _panel(axes[1], "b", "Active module loss")
    res = pick.runs.get("cohac_buffer")
    _trace_panel(axes[2], res, run, "c", "Persistent-buffer detector, run {run}", "Persistent-buffer detector trace")
    cfg = pick.any_config()
    return _save(
        fig, out, f"Figure 5.13: persistent-buffer detector: {env_title(cfg, _n_modes(cfg, res))}", pick.missing
    )
