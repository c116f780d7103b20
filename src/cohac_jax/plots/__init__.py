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

Modules
-------
Data flows results -> figure: each module imports only those listed above it.

* `data`: results found in a preset and loaded; the config fields and labels the figures read.
* `style`: agents' names and colours, a curve with its band, a figure's creation and atomic save.
* `modes`: the global-step axis and mode traces (5.7, 5.10).
* `success`: test success and length over training (5.3, 5.4, 5.6, 5.8, 5.9, 5.14, generic, per mode, baselines).
* `forgetting`: training-episode length with the mode changes marked (5.5).
* `detector`: window loss and live modules (5.11, 5.12, 5.13).
* `plots.step_figure`: the step-based comparison with Brax's agents (the baselines figure).
* this package: the figure registry (`FIGURES`) and `draw_all`; the helpers are imported from their modules.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from cohac_jax.plots.data import _groups
from cohac_jax.plots.detector import fig_5_11, fig_5_12, fig_5_13
from cohac_jax.plots.forgetting import fig_5_5
from cohac_jax.plots.modes import fig_5_7, fig_5_10
from cohac_jax.plots.success import (
    _fig_baselines,
    fig_5_3,
    fig_5_4,
    fig_5_6,
    fig_5_8,
    fig_5_9,
    fig_5_14,
    fig_generic,
    fig_per_mode,
)

log = logging.getLogger(__name__)

__all__ = [
    "FIGURES",
    "draw_all",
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
    "fig_per_mode",
]


# ----------------------------------------------------------------------------------------------
# the figure registry: figure id -> drawing function; `draw_all` picks from it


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
    "per_mode": fig_per_mode,  # every agent of a preset, success per mode (the switch-step preset)
}


def _figure_key(fid: Any) -> str | None:
    """'5.3', 5.3, 'fig_5_3', 'figure5.3', '5_3' -> '5.3' (None if unknown)."""
    s = str(fid).strip().lower()
    for p in ("figure", "fig"):
        if s.startswith(p):
            s = s[len(p) :]
    s = s.strip("_-. ")
    if s in FIGURES:  # a named figure ('per_mode', 'baselines')
        return s
    s = s.replace("_", ".").replace("-", ".")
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
