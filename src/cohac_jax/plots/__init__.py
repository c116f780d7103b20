"""Figures of the thesis's chapter 5 from results directories (see `results` for the layout).

A *preset directory* holds one results directory per agent (`<preset>/<agent>/config.json`, tests.csv,
train.csv, windows.csv); a few figures (5.12) also accept one level of grouping
(`<preset>/<env>/<agent>/`). Every figure function takes such a directory, or an in-memory mapping
`label -> results directory | loaded results`, and an output path, and returns the path written.
Agents a figure wants but the preset lacks are skipped: a warning goes to the log and the figure's
title says what is missing; nothing raises for missing data.

Conventions
-----------
* x of test-phase curves: training episodes done before the phase (`after_episodes`); y: mean over
  runs (seeds) of the per-run value, with a 95% Student-t band (`metrics.t_interval`), or the IQM with
  a bootstrap band (`stat="iqm"`). A run's overall success in a phase is the mean over modes.
* mode traces live on a *global primitive-step* axis: a run's training episodes are laid end to end
  with their lengths from train.csv (test episodes are not on it). The detector's prediction is mapped
  to modes by a one-to-one matching (Hungarian, weighted by steps) and drawn over the true mode (blue):
  wherever blue shows, and inside the red bands, the detector was wrong.
* Column names are looked up through `ALIASES`, so small renames in the tables do not break plots.

Matplotlib is used through `matplotlib.figure.Figure` with the Agg canvas: nothing touches pyplot or
the global backend, and no display is needed.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# every name plots.py defined stays reachable as `plots.X` (main_job, step_figure, experiments and tests use
# some private ones); a module per family of figures holds the code
from cohac_jax.plots.data import (  # noqa: F401
    _ENV_NAMES,
    ALIASES,
    Results,
    Source,
    _as_results,
    _col,
    _env_of,
    _env_title,
    _episodes,
    _find,
    _groups,
    _is_results_dir,
    _max_length,
    _mode_label,
    _n_modes,
    _Pick,
    _switch_every,
    _window_size,
    discover,
)
from cohac_jax.plots.forgetting import (  # noqa: F401
    fig_5_5,
    mode_change_markers,
    train_length_over_training,
)
from cohac_jax.plots.modes import (  # noqa: F401
    _match,
    _trace_figure,
    episode_starts,
    fig_5_7,
    fig_5_10,
    global_steps,
    mode_trace,
    place_windows,
    trace_segments,
)
from cohac_jax.plots.style import (  # noqa: F401
    _PALETTE,
    _PRED_COLOR,
    _SPARE,
    _TRUE_COLOR,
    _WRONG_COLOR,
    DISPLAY,
    _band,
    _color,
    _display,
    _finish,
    _new,
    _panel,
    _plot_band,
    _save,
)
from cohac_jax.plots.success import (  # noqa: F401
    _BASELINES,
    _VS_ORACLE,
    _curves,
    _fig_baselines,
    _success_length,
    _test_curve,
    fig_5_3,
    fig_5_4,
    fig_5_6,
    fig_5_8,
    fig_5_9,
    fig_5_14,
    fig_generic,
    length_over_training,
    success_over_training,
)

log = logging.getLogger(__name__)

__all__ = [
    "ALIASES",
    "FIGURES",
    "discover",
    "draw_all",
    "episode_starts",
    "fig_5_3",
    "fig_5_4",
    "fig_5_5",
    "fig_5_6",
    "fig_5_7",
    "fig_5_8",
    "fig_5_9",
    "fig_5_10",
    "fig_5_11",
    "fig_5_12",
    "fig_5_13",
    "fig_5_14",
    "fig_generic",
    "global_steps",
    "length_over_training",
    "live_modules_over_training",
    "mode_change_markers",
    "mode_trace",
    "module_loss",
    "place_windows",
    "success_over_training",
    "trace_segments",
    "train_length_over_training",
]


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
        res = _as_results(res)
        w = None if res is None else res["windows"]
        e, r, v = _col(w, "episode"), _col(w, "run"), _col(w, key)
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
    drawn, b, centers = [], None, []
    for i, label, table, bins in _per_episode_window_stat(results_by_label, "loss", bin_episodes):
        b = bins
        c, lo, hi = _band(table, stat)
        _plot_band(
            ax, table.index.to_numpy(), c, lo, hi, _display(label, names), _color(label, i), clip=(0.0, np.inf)
        )  # a Huber loss is >= 0
        drawn.append(label)
        centers.append(c[np.isfinite(c)])
    ax.set_xlabel("training episode")
    ax.set_ylabel("active module's window loss" + (f"\nmean over {b}-episode bins" if b and b > 1 else ""))
    c = np.concatenate(centers) if centers else np.zeros(0)
    if logy and c.size and c.min() > 0 and c.max() / c.min() > 10:  # log only where it spans a decade
        ax.set_yscale("log")
        ax.set_ylim(bottom=c.min() / 3)
    _finish(ax, drawn, legend)
    return drawn


def live_modules_over_training(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    bin_episodes: int | None = None,
    names: Mapping[str, str] | None = None,
    legend: bool = True,
) -> list[str]:
    """Number of live detector modules (windows.csv n_live) over training, mean over runs with 95% band."""
    drawn = []
    for i, label, table, _ in _per_episode_window_stat(results_by_label, "n_live", bin_episodes):
        c, lo, hi = _band(table, "mean")
        _plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), _color(label, i))
        drawn.append(label)
    ax.set_xlabel("training episode")
    ax.set_ylabel("live detector modules")
    ax.set_ylim(bottom=0)
    ax.yaxis.get_major_locator().set_params(integer=True)
    _finish(ax, drawn, legend)
    return drawn


_UNKNOWN = ("cohac_5modules", "cohac_unknown", "cohac_unknown_modes", "cohac")


def fig_5_11(preset: Source, out: str | os.PathLike, run: int = 0, stat: str = "mean") -> str:
    """Unknown number of modes (more modules allowed than modes): success vs the oracle, a mode trace of one
    run and, when windows.csv has it, the number of live modules."""
    pick = _Pick(preset, [(_UNKNOWN[0], _UNKNOWN[1:]), ("oracle", ())], "5.11")
    names = {_UNKNOWN[0]: "CoHAC, number of modes unknown"}
    res = pick.runs.get(_UNKNOWN[0])
    has_live = res is not None and bool(_col(res["windows"], "n_live")) and len(res["windows"]) > 0
    fig = Figure(figsize=(16.5 if has_live else 12.5, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    widths = [1.0, 1.6] + ([0.9] if has_live else [])
    axes = fig.subplots(1, len(widths), gridspec_kw={"width_ratios": widths})
    success_over_training(axes[0], pick.runs, stat=stat, names=names)
    _panel(axes[0], "a", "Success rate")
    cfg = pick.any_config()
    if res is not None:
        info = mode_trace(axes[1], res, run=run, n_modes=_n_modes(res["config"], res), title=False)
        _panel(axes[1], "b", f"Predicted vs true mode, run {run} (accuracy {100 * info['accuracy']:.1f}%)")
    else:
        _finish(axes[1], [])
        _panel(axes[1], "b", "Predicted vs true mode")
    if has_live:
        live_modules_over_training(axes[2], {_UNKNOWN[0]: res}, names=names, legend=False)
        mm = _find(res["config"], "max_modules")
        if isinstance(mm, int):
            axes[2].axhline(mm, color="gray", ls="--", lw=1, label=f"allowed ({mm})")
            axes[2].set_ylim(0, max(mm, axes[2].get_ylim()[1]) + 0.5)
            axes[2].legend(loc="lower right", fontsize="small")
        _panel(axes[2], "c", "Live modules")
    return _save(fig, out, f"Figure 5.11: unknown number of modes: {_env_title(cfg, _n_modes(cfg, res))}", pick.missing)


_LINEAR = ("cohac_linear", ("linear", "cohac"))
_MLP = ("cohac_mlp", ("mlp", "cohac_nonlinear"))


def fig_5_12(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Linear vs MLP detector: the active module's window loss per environment, and a mode trace of one MLP
    run. The preset holds cohac_linear / cohac_mlp directly, or one subdirectory per environment."""
    groups = _groups(preset) or {"": {}}
    panels = []
    missing: list[str] = []
    for g, found in groups.items():
        pick = _Pick(found, [_LINEAR, _MLP], f"5.12{'/' + g if g else ''}")
        missing += [f"{g}/{m}" if g else m for m in pick.missing]
        if pick.runs:
            panels.append((g, pick))
    if not panels:
        panels = [("", _Pick({}, [], "5.12"))]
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
        _panel(ax, next(letters), f"Active module loss: {_env_title(cfg) or g or 'env'}")
    mlp = next(((g, p) for g, p in panels if "cohac_mlp" in p.runs), None)
    if mlp is not None:
        res = mlp[1].runs["cohac_mlp"]
        info = mode_trace(axes[1], res, run=run, n_modes=_n_modes(res["config"], res), title=False)
        _panel(
            axes[1],
            "b",
            f"MLP detector, run {run}: {_env_title(res['config'])} (accuracy {100 * info['accuracy']:.1f}%)",
        )
    else:
        _finish(axes[1], [])
        _panel(axes[1], "b", "MLP detector trace")
    return _save(fig, out, "Figure 5.12: linear vs MLP next-state predictor", missing)


def fig_5_13(preset: Source, out: str | os.PathLike, run: int = 0, stat: str = "mean") -> str:
    """Persistent-buffer detector vs the chosen one: success, active-module loss, and a trace of the buffer
    variant."""
    pick = _Pick(preset, [("cohac", ()), ("cohac_buffer", ("buffer",))], "5.13")
    fig = Figure(figsize=(17.0, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.0, 1.5]})
    names = {"cohac": "CoHAC (window-only detector)", "cohac_buffer": "Persistent-buffer detector"}
    success_over_training(axes[0], pick.runs, stat=stat, names=names)
    _panel(axes[0], "a", "Success rate")
    module_loss(axes[1], pick.runs, names=names)
    _panel(axes[1], "b", "Active module loss")
    res = pick.runs.get("cohac_buffer")
    if res is not None:
        info = mode_trace(axes[2], res, run=run, n_modes=_n_modes(res["config"], res), title=False)
        _panel(axes[2], "c", f"Persistent-buffer detector, run {run} (accuracy {100 * info['accuracy']:.1f}%)")
    else:
        _finish(axes[2], [])
        _panel(axes[2], "c", "Persistent-buffer detector trace")
    cfg = pick.any_config()
    return _save(
        fig, out, f"Figure 5.13: persistent-buffer detector: {_env_title(cfg, _n_modes(cfg, res))}", pick.missing
    )


FIGURES: dict[str, Callable[..., str]] = {
    "5.3": fig_5_3,
    "5.4": fig_5_4,
    "5.5": fig_5_5,
    "5.6": fig_5_6,
    "5.7": fig_5_7,
    "5.8": fig_5_8,
    "5.9": fig_5_9,
    "5.10": fig_5_10,
    "5.11": fig_5_11,
    "5.12": fig_5_12,
    "5.13": fig_5_13,
    "5.14": fig_5_14,
    "baselines": _fig_baselines,
}


def _figure_key(fid: Any) -> str | None:
    """'5.3', 5.3, 'fig_5_3', 'figure5.3', '5_3' -> '5.3' (None if unknown)."""
    s = str(fid).strip().lower()
    for p in ("figure", "fig"):
        if s.startswith(p):
            s = s[len(p) :]
    s = s.strip("_-. ").replace("_", ".").replace("-", ".")
    return s if s in FIGURES else None


def _split_ids(ids: Any) -> list[str]:
    """'5.6,5.7' / '5.6 5.7' / ['5.6', '5.7'] / 5.3 -> ['5.6', '5.7'] (raw, not yet normalised)."""
    if ids is None:
        return []
    if isinstance(ids, int | float):
        return [str(ids)]
    if isinstance(ids, str):
        return [t for t in ids.replace(";", ",").replace(" ", ",").split(",") if t.strip()]
    return [t for i in ids for t in _split_ids(i)]


def _preset_figures(preset_dir: str) -> list[str]:
    f = os.path.join(preset_dir, "preset.json")
    if not os.path.isfile(f):
        return []
    try:
        with open(f) as fh:
            meta = json.load(fh)
    except (OSError, ValueError) as e:
        log.warning("unreadable %s: %s", f, e)
        return []
    ids = meta.get("figures", meta.get("figure", [])) if isinstance(meta, Mapping) else []
    ids = _split_ids(ids)
    keys = []
    for i in ids:
        k = _figure_key(i)
        if k is None:
            log.warning("%s names unknown figure %r", f, i)
        elif k not in keys:
            keys.append(k)
    return keys


def draw_all(
    preset_dir: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    figure_id: str | Sequence[str] | None = None,
) -> list[str]:
    """Draw the figure(s) of a preset directory into `out_dir` (default: the preset directory) and return
    the paths written (`fig_5_3.png`, ...).

    Which figures: `figure_id` (one id or several) if given, else the `figure` / `figures` entry of the
    preset's `preset.json`, else the generic success/length figure of whatever agents it holds (one per
    group of a grouped preset). Unknown ids are logged and skipped."""
    preset_dir = os.fspath(preset_dir)
    out_dir = os.fspath(out_dir) if out_dir is not None else preset_dir
    if figure_id is not None:
        ids = _split_ids(figure_id)
        keys = [k for k in (_figure_key(i) for i in ids) if k]
        for i in ids:
            if _figure_key(i) is None:
                log.warning("unknown figure %r (known: %s)", i, ", ".join(FIGURES))
    else:
        keys = _preset_figures(preset_dir)
    written = []
    for k in keys:
        written.append(FIGURES[k](preset_dir, os.path.join(out_dir, f"fig_{k.replace('.', '_')}.png")))
    if not keys:
        for g, found in _groups(preset_dir).items():
            name = f"success_length{'_' + g if g else ''}.png"
            written.append(fig_generic(found, os.path.join(out_dir, name)))
    return written
