"""Mode traces (figures 5.7, 5.10): a run's training episodes laid end to end on a global primitive-step axis,
the detector's windows placed on it, its modules matched to the true modes, and the trace drawn."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from scipy.optimize import linear_sum_assignment

from cohac_jax.plots.data import Pick, Source, _n_modes, as_results, col, env_title, window_size
from cohac_jax.plots.style import PRED_COLOR, TRUE_COLOR, WRONG_COLOR, _display, _new, _save, finish

log = logging.getLogger(__package__)  # the package's logger: warnings read `cohac_jax.plots` as before the split


def episode_starts(lengths: Sequence[int] | np.ndarray) -> np.ndarray:
    """Global primitive step at which each episode starts, episodes laid end to end: [10, 20, 30] -> [0, 10, 30]."""
    n = np.asarray(lengths, dtype=np.int64).reshape(-1)
    return np.concatenate([[0], np.cumsum(n)[:-1]]) if n.size else np.zeros(0, np.int64)


def global_steps(train: pd.DataFrame, run: int = 0) -> pd.DataFrame:
    """One run's training episodes on the global-step axis: columns episode, start, end, length, true_mode
    and (when available) active_module, sorted by episode."""
    e, r, n = col(train, "episode"), col(train, "run"), col(train, "length")
    if not (e and n):
        raise ValueError("train table needs 'episode' and 'length' columns")
    df = train if r is None else train[train[r] == run]
    df = df.drop_duplicates(subset=[e], keep="last").sort_values(e)
    out = pd.DataFrame({"episode": df[e].to_numpy(), "length": df[n].to_numpy(np.int64)})
    out["start"] = episode_starts(out["length"])
    out["end"] = out["start"] + out["length"]
    t = col(df, "true_mode")
    out["true_mode"] = df[t].to_numpy(np.int64) if t else -1
    a = col(df, "active_module")
    if a:
        out["active_module"] = df[a].to_numpy(np.int64)
    else:
        steps = [c for c in df.columns if c.startswith("steps_module_") and "_mode_" not in c]  # not module x mode
        steps = sorted(steps, key=lambda c: int(c.rsplit("_", 1)[1]))
        if steps:
            out["active_module"] = df[steps].to_numpy().argmax(axis=1)
    return out.reset_index(drop=True)


def place_windows(windows: pd.DataFrame, episodes: pd.DataFrame, window: int | None = None) -> np.ndarray:
    """Global step at which each of one run's detector windows closed (windows in table order).

    With the window size known, window k (0-based, counted over the run) closes at (k + 1) * window,
    clipped into the episode that logged it; otherwise the k windows of an episode are spread evenly
    over it, the last at its end. `episodes` is `global_steps(...)` of the same run."""
    e = col(windows, "episode")
    if e is None:
        raise ValueError("windows table needs an 'episode' column")
    ep = windows[e].to_numpy()
    idx = pd.Index(episodes["episode"]).get_indexer(ep)
    ok = idx >= 0
    start = np.where(ok, episodes["start"].to_numpy()[np.clip(idx, 0, None)], np.nan)
    end = np.where(ok, episodes["end"].to_numpy()[np.clip(idx, 0, None)], np.nan)
    if window:
        pos = (np.arange(len(ep)) + 1.0) * window
        return np.clip(pos, start, end)
    k = pd.Series(ep).groupby(ep).cumcount().to_numpy() + 1.0
    count = pd.Series(ep).map(pd.Series(ep).value_counts()).to_numpy()
    return start + (end - start) * k / count


def _match(pred: np.ndarray, true: np.ndarray, weight: np.ndarray, n_modes: int) -> dict[int, int]:
    """Module -> mode mapping maximising the agreeing steps (Hungarian on a step-weighted confusion)."""
    ok = (pred >= 0) & (true >= 0)
    if not ok.any():
        return {}
    n_pred = int(pred[ok].max()) + 1
    conf = np.zeros((n_pred, max(n_modes, int(true[ok].max()) + 1)))
    np.add.at(conf, (pred[ok], true[ok]), weight[ok])
    rows, cols = linear_sum_assignment(conf, maximize=True)
    return {int(i): int(j) for i, j in zip(rows, cols, strict=True) if conf[i, j] > 0}


# a trace draws the true mode span by span; with switches inside episodes train.csv records each episode's change
# points (`events`); a table without them (written before they were) holds the true mode per episode start and per
# window close only, and a trace of those would misplace every switch by up to a window
_NO_STEP_TRUTH = (
    "the modes switch inside episodes and this train table has no per-step change points ('events'); the matched "
    "accuracy (from the module x mode step counts) is exact"
)


def event_segments(train: pd.DataFrame, run: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(edges, true mode, module) of one run's per-step trace from train.csv's change points (`events`,
    "step:true_mode:module;..." per episode, from step 0), on the global-step axis. An episode whose changes
    overflowed the record (`n_events` beyond those written) keeps its last recorded segment to its end."""
    eps = global_steps(train, run)
    r = col(train, "run")
    df = (train if r is None else train[train[r] == run]).drop_duplicates(subset=["episode"], keep="last")
    text = df.sort_values("episode")["events"].fillna("").astype(str).to_numpy()
    starts, true, mod = [], [], []
    for g0, items in zip(eps["start"].to_numpy(), text, strict=True):
        for item in filter(None, items.split(";")):
            s, m, k = (int(x) for x in item.split(":"))
            starts.append(g0 + s), true.append(m), mod.append(k)
    edges = np.asarray([*starts, eps["end"].to_numpy()[-1]], np.float64)
    return edges, np.asarray(true, np.int64), np.asarray(mod, np.int64)


def trace_segments(
    data: Any, run: int = 0, train: pd.DataFrame | None = None, window: int | None = None, n_modes: int | None = None
) -> tuple[pd.DataFrame, dict[int, int]]:
    """One run's detector prediction vs true mode as constant segments on the global-step axis.

    `data`: a windows table (an 'active' column; placed with `place_windows`, a window's module holds from
    its close until the next window closes; before the first window module 0 acts), a train table (the
    episode's `active_module`, the module that acted most, over the whole episode) or a results directory
    / loaded results (windows preferred). Windows need `train` for the step axis; without it a window
    spans `window` steps (or 1, giving a window-index axis). A train table of a run whose modes switch inside
    episodes gives the exact per-step trace from its change points (`events`, `event_segments`), windows or not.

    Returns (segments with columns start, end, true_mode, module, predicted, wrong; mapping module -> mode).
    `predicted` is the matched mode, or n_modes + j for the j-th unmatched module; segments of unknown
    true mode (-1) are never `wrong`."""
    windows = None
    if isinstance(data, pd.DataFrame):
        if col(data, "active") and not col(data, "length"):
            windows = data
        else:
            train = data
    else:
        res = as_results(data)
        if res is None:
            raise ValueError("no results to trace")
        window = window or window_size(res["config"])
        train = res["train"] if train is None else train
        if len(res["windows"]) and col(res["windows"], "active"):
            windows = res["windows"]
    if train is not None and col(train, "switches") and not col(train, "events"):
        raise ValueError(_NO_STEP_TRUTH)
    if train is not None and col(train, "events"):  # switches inside episodes: the exact per-step trace
        edges, true, mod = event_segments(train, run)
    elif windows is not None:
        r = col(windows, "run")
        w = windows if r is None else windows[windows[r] == run]
        act = w[col(w, "active")].to_numpy(np.int64)
        if train is not None and len(train):
            eps = global_steps(train, run)
            ends = place_windows(w, eps, window)
            keep = np.isfinite(ends)
            ends, act = ends[keep], act[keep]
            # breakpoints: every episode start and window close; true mode from the episodes
            edges = np.unique(np.concatenate([eps["start"].to_numpy(), eps["end"].to_numpy()[-1:], ends]))
            starts = edges[:-1]
            i_ep = np.searchsorted(eps["start"].to_numpy(), starts, side="right") - 1
            true = eps["true_mode"].to_numpy()[i_ep]
            i_w = np.searchsorted(ends, starts, side="right") - 1
            mod = np.where(i_w >= 0, act[np.clip(i_w, 0, None)], 0)
        else:
            size = window or 1
            edges = np.arange(len(act) + 1, dtype=np.float64) * size
            t = col(w, "true_mode")
            true = w[t].to_numpy(np.int64) if t else np.full(len(act), -1)
            mod = act
    else:
        if train is None or not len(train):
            raise ValueError("no train table to trace")
        eps = global_steps(train, run)
        if "active_module" not in eps:
            raise ValueError("train table has no active_module / steps_module_K columns")
        edges = np.concatenate([eps["start"].to_numpy(), eps["end"].to_numpy()[-1:]]).astype(np.float64)
        true, mod = eps["true_mode"].to_numpy(), eps["active_module"].to_numpy()
    edges = np.asarray(edges, dtype=np.float64)
    true, mod = np.asarray(true, np.int64), np.asarray(mod, np.int64)
    dur = np.diff(edges)
    n_modes = n_modes or (int(true.max()) + 1 if true.size and true.max() >= 0 else 1)
    mapping = _match(mod, true, dur, n_modes)
    unmatched = sorted(set(np.unique(mod[mod >= 0]).tolist()) - set(mapping))
    extra = {m: n_modes + j for j, m in enumerate(unmatched)}
    pred = np.array([mapping.get(int(m), extra.get(int(m), -1)) for m in mod], dtype=np.int64)
    seg = pd.DataFrame(
        {
            "start": edges[:-1],
            "end": edges[1:],
            "true_mode": true,
            "module": mod,
            "predicted": pred,
            "wrong": (true >= 0) & (pred != true),
        }
    )
    return seg, mapping


def mode_trace(
    ax: Axes,
    data: Any,
    run: int = 0,
    train: pd.DataFrame | None = None,
    window: int | None = None,
    n_modes: int | None = None,
    title: bool = True,
) -> dict[str, Any]:
    """Predicted vs true mode of one run over global primitive steps (see `trace_segments` for `data`).

    The true mode is drawn thick in blue, the matched prediction thin in orange on top of it, and the
    spans where they differ are shaded red: wherever blue shows, the detector was wrong. Returns
    {'accuracy': step-weighted matched accuracy, 'mapping': module -> mode, 'segments': DataFrame}."""
    try:
        seg, mapping = trace_segments(data, run, train, window, n_modes)
    except ValueError as e:
        log.warning("mode trace skipped: %s", e)
        ax.text(0.5, 0.5, f"no trace: {e}", transform=ax.transAxes, ha="center", va="center", color="gray", wrap=True)
        return {"accuracy": float("nan"), "mapping": {}, "segments": pd.DataFrame()}
    edges = np.concatenate([seg["start"].to_numpy(), seg["end"].to_numpy()[-1:]])
    dur = np.diff(edges)
    valid = seg["true_mode"].to_numpy() >= 0
    acc = float(1.0 - (dur * seg["wrong"]).sum() / dur[valid].sum()) if valid.any() else float("nan")
    n_true = max(int(seg["true_mode"].max()) + 1, n_modes or 0, 1)
    wrong = seg["wrong"].to_numpy()
    if wrong.any():
        ax.fill_between(
            np.repeat(edges, 2)[1:-1],
            0,
            1,
            where=np.repeat(wrong, 2),
            step=None,
            transform=ax.get_xaxis_transform(),
            color=WRONG_COLOR,
            alpha=0.15,
            linewidth=0,
            label="detector wrong",
        )
    ax.stairs(seg["true_mode"].to_numpy(), edges, baseline=None, color=TRUE_COLOR, lw=3.0, label="true mode")
    ax.stairs(
        seg["predicted"].to_numpy(), edges, baseline=None, color=PRED_COLOR, lw=1.4, label="predicted (matched module)"
    )
    top = int(max(seg["predicted"].max(), n_true - 1))
    ticks = list(range(top + 1))
    inv = {v: k for k, v in mapping.items()}
    extra = {int(p): int(m) for p, m in zip(seg["predicted"], seg["module"], strict=True) if p >= n_true}
    labels = []
    for t in ticks:
        if t < n_true:
            labels.append(f"mode {t}" + (f"\n(module {inv[t]})" if t in inv else ""))
        else:
            labels.append(f"module {extra.get(t, '?')}\n(unmatched)")
    ax.set_yticks(ticks, labels, fontsize="small")
    ax.set_ylim(-0.4, top + 0.4 + 0.12 * (top + 1))  # headroom for the legend row
    ax.set_xlim(edges[0], edges[-1])
    ax.set_xlabel("global primitive step (training episodes)")
    ax.set_ylabel("mode")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    ax.legend(loc="upper center", ncol=3, fontsize="small", framealpha=0.9)
    if title:
        ax.set_title(f"run {run}: matched accuracy {100 * acc:.1f}%", fontsize="medium")
    return {"accuracy": acc, "mapping": mapping, "segments": seg}


def _trace_figure(preset: Source, out, figure: str, title: str, agent_candidates: Sequence[str], run: int) -> str:
    pick = Pick(preset, [(agent_candidates[0], agent_candidates[1:])], figure)
    fig, axes = _new(1, 1, width=11.0, height=3.8)
    res = next(iter(pick.runs.values()), None)
    if res is None:
        finish(axes[0, 0], [])
        return _save(fig, out, title, pick.missing)
    cfg = res["config"]
    mode_trace(axes[0, 0], res, run=run, n_modes=_n_modes(cfg, res))
    return _save(
        fig, out, f"{title}: {_display(agent_candidates[0])}, {env_title(cfg, _n_modes(cfg, res))}", pick.missing
    )


def fig_5_7(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Predicted vs true mode over one CoHAC run (pendulum, 2 modes)."""
    return _trace_figure(preset, out, "5.7", "Figure 5.7: predicted vs true mode", ("cohac",), run)


def fig_5_10(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Predicted vs true mode over one CoHAC run (pendulum, 3 modes)."""
    return _trace_figure(preset, out, "5.10", "Figure 5.10: predicted vs true mode", ("cohac",), run)
