"""Success and episode length over training (figures 5.3, 5.4, 5.6, 5.8, 5.9, 5.14, the generic figure and
the baselines preset's): test-phase curves, mean (or IQM) over runs with a band."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax.plots.data import (
    Pick,
    Source,
    _n_modes,
    as_results,
    col,
    discover,
    env_of,
    env_title,
    max_length,
    mode_label,
)
from cohac_jax.plots.modes import mode_trace
from cohac_jax.plots.style import _band, _colors, _display, _new, _panel, _save, finish, plot_band

log = logging.getLogger(__package__)  # the package's logger: warnings read `cohac_jax.plots` as before the split


def _test_curve(tests: pd.DataFrame, column: str, mode: int | None = None) -> pd.DataFrame | None:
    """(after_episodes x run) table of a tests.csv column, averaged over modes (or one mode)."""
    x, r, v = col(tests, "after_episodes"), col(tests, "run"), col(tests, column)
    if tests is None or not len(tests) or not (x and r and v):
        return None
    df = tests
    if mode is not None:
        m = col(tests, "mode")
        if m is None:
            return None
        df = df[df[m] == mode]
        if not len(df):
            return None
    return df.groupby([x, r])[v].mean().unstack(r).sort_index()


def _curves(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    column: str,
    mode: int | None,
    stat: str,
    names: Mapping[str, str] | None,
    **kw,
) -> list[str]:
    drawn, colors = [], _colors(list(results_by_label))
    for label, res in results_by_label.items():
        res = as_results(res)
        table = None if res is None else _test_curve(res["tests"], column, mode)
        if table is None:
            log.warning("%s: no test phases with '%s'; skipped", label, column)
            continue
        c, lo, hi = _band(table, stat)
        clip = (0.0, 1.0) if column == "success" else (0.0, max_length(res))
        plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), colors[label], clip=clip, **kw)
        drawn.append(label)
    return drawn


def success_over_training(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    mode: int | None = None,
    stat: str = "mean",
    names: Mapping[str, str] | None = None,
    legend: bool = True,
    **kw,
) -> list[str]:
    """Test success rate per test phase over training episodes, one line + 95% band per label.

    `results_by_label`: label -> results directory or loaded results. `mode`: one mode only (None:
    the mean over modes). `stat`: 'mean' (t-interval band) or 'iqm' (bootstrap band). Returns the labels
    drawn."""
    drawn = _curves(ax, results_by_label, "success", mode, stat, names, **kw)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("test success rate" + (f", mode {mode}" if mode is not None else ""))
    ax.set_ylim(-0.03, 1.03)
    finish(ax, drawn, legend)
    return drawn


def length_over_training(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    mode: int | None = None,
    stat: str = "mean",
    names: Mapping[str, str] | None = None,
    legend: bool = True,
    **kw,
) -> list[str]:
    """Mean test episode length (primitive steps) per test phase over training episodes, with 95% band."""
    drawn = _curves(ax, results_by_label, "mean_length", mode, stat, names, **kw)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("test episode length (primitive steps)")
    ax.set_ylim(bottom=0)
    finish(ax, drawn, legend)
    return drawn


# the library's default detector, drawn beside the thesis detector's cohac where a preset runs it
ACTION = ("cohac_action", ())


def _success_length(preset: Source, out, figure: str, title: str, wanted, names=None, stat: str = "mean") -> str:
    pick = Pick(preset, wanted, figure, optional=(ACTION[0],))
    cfg = pick.any_config()
    env = env_title(cfg, _n_modes(cfg, next(iter(pick.runs.values()), None)) if pick.runs else None)
    fig, axes = _new(1, 2)
    success_over_training(axes[0, 0], pick.runs, stat=stat, names=names)
    _panel(axes[0, 0], "a", "Success rate")
    length_over_training(axes[0, 1], pick.runs, stat=stat, names=names)
    _panel(axes[0, 1], "b", "Episodic length")
    return _save(fig, out, f"{title}{': ' + env if env else ''}", pick.missing)


_BASELINES = [("cohac", ()), ACTION, ("hac", ()), ("ddpg", ()), ("flat_cohac", ())]
_VS_ORACLE = [("cohac", ()), ACTION, ("oracle", ())]


def fig_5_3(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Pendulum baselines: test success and episode length of cohac, hac, ddpg, flat_cohac."""
    return _success_length(preset, out, "5.3", "Figure 5.3: baselines", _BASELINES, stat=stat)


def fig_5_4(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Ant Reacher baselines: test success and episode length of cohac, hac, ddpg, flat_cohac."""
    return _success_length(preset, out, "5.4", "Figure 5.4: baselines", _BASELINES, stat=stat)


def fig_5_6(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """CoHAC vs the oracle (true mode instead of the detector), pendulum: success and length."""
    return _success_length(preset, out, "5.6", "Figure 5.6: CoHAC vs perfect context detector", _VS_ORACLE, stat=stat)


def fig_5_8(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """CoHAC vs the oracle, Ant Reacher: success and length."""
    return _success_length(preset, out, "5.8", "Figure 5.8: CoHAC vs perfect context detector", _VS_ORACLE, stat=stat)


def fig_5_9(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """3-mode pendulum, cohac vs oracle: success overall and episode length (top), success per mode (bottom)."""
    pick = Pick(preset, _VS_ORACLE, "5.9", optional=(ACTION[0],))
    return _per_mode(pick, out, "Figure 5.9: CoHAC vs perfect context detector", stat)


TRACE_SPAN = 20_000  # primitive steps of a per-mode figure's mode trace


def fig_per_mode(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Every agent of a preset: success overall and episode length (top), success per mode (middle); where the
    modes switch inside episodes, each detector agent's mode trace of its first run, step by step (bottom)."""
    found = discover(preset)
    pick = Pick(found, [(k, ()) for k in found], "per-mode")
    traced = {
        k: r
        for k, r in pick.runs.items()
        if col(r["train"], "events") and len(r["windows"]) and col(r["windows"], "active")
    }
    return _per_mode(pick, out, "Test success per mode", stat, traced)


def _per_mode(pick: Pick, out, title: str, stat: str, traced: Mapping[str, Any] | None = None) -> str:
    cfg = pick.any_config()
    n = max([_n_modes(r["config"] or cfg, r) for r in pick.runs.values()] or [_n_modes(cfg)])
    rows = 3 if traced else 2
    fig = Figure(figsize=(max(11.2, 4.0 * n), 4.2 * rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom, *last = fig.subfigures(rows, 1)
    # under a drift the oracle is fed the drift's position, not a mode (envs.modes.drift_step)
    names = {"oracle": "Oracle (true position)"} if env_of(cfg).get("drift", "off") != "off" else None
    a = top.subplots(1, 2)
    success_over_training(a[0], pick.runs, stat=stat, names=names)
    _panel(a[0], "a", "Success rate, all modes")
    length_over_training(a[1], pick.runs, stat=stat, names=names)
    _panel(a[1], "b", "Episodic length")
    b = np.atleast_1d(bottom.subplots(1, n, sharey=True))
    for m in range(n):
        success_over_training(b[m], pick.runs, mode=m, stat=stat, legend=m == 0, names=names)
        _panel(b[m], chr(ord("c") + m), f"Success rate in {mode_label(cfg, m)}")
    axes = np.atleast_1d(last[0].subplots(1, len(traced))) if traced else []
    for i, (ax, (label, res)) in enumerate(zip(axes, (traced or {}).items(), strict=True)):
        info = mode_trace(ax, res, run=0, n_modes=n, title=False)
        if len(info["segments"]):  # the last TRACE_SPAN steps, where single switches inside episodes show
            end = float(info["segments"]["end"].iloc[-1])
            ax.set_xlim(max(0.0, end - TRACE_SPAN), end)
        what = f"run 0, last {TRACE_SPAN:,} steps (matched {info['accuracy']:.3f})"
        _panel(ax, chr(ord("c") + n + i), f"{_display(label)}, {what}")
    return _save(fig, out, f"{title}: {env_title(cfg, n)}", pick.missing)


def fig_5_14(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """One actor-critic per mode (the oracle) vs one actor-critic with a one-hot mode input; both see the
    true mode."""
    names = {"oracle": "One actor-critic per mode", "onehot": "One actor-critic, one-hot mode input"}
    return _success_length(
        preset,
        out,
        "5.14",
        "Figure 5.14: per-mode vs one-hot actor-critics",
        [("oracle", ()), ("onehot", ())],
        names=names,
        stat=stat,
    )


def fig_generic(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Test success and episode length of every agent the preset holds."""
    found = discover(preset)
    return _success_length(found, out, "generic", "Test success and length", [(k, ()) for k in found], stat=stat)


def _fig_baselines(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Success over env steps (the baselines preset): `plots.step_figure.fig_baselines`."""
    from cohac_jax.plots.step_figure import fig_baselines

    return fig_baselines(preset, out, stat)
