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
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.optimize import linear_sum_assignment

from cohac_jax import metrics as M
from cohac_jax import results as R
from cohac_jax.envs.mode_table import n_modes_of, resolve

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

# ----------------------------------------------------------------------------------------------
# names, colours, column aliases

# canonical column -> accepted spellings, first match wins
ALIASES: dict[str, tuple[str, ...]] = {
    "run": ("run", "seed"),
    "episode": ("episode", "train_episode"),
    "after_episodes": ("after_episodes", "after", "episodes"),
    "mode": ("mode", "test_mode", "true_mode"),
    "success": ("success", "success_rate"),
    "mean_length": ("mean_length", "length", "test_length"),
    "length": ("length", "steps", "episode_length"),
    "true_mode": ("true_mode", "mode"),
    "active_module": ("active_module", "module", "predicted_module"),
    # windows.csv
    "active": ("active", "active_module", "window_active", "last_window_active", "module"),
    "loss": ("loss", "active_loss", "window_loss", "last_window_loss"),
    "n_live": ("n_live", "live", "n_modules", "modules_live", "last_window_n_live"),
    "spawned": ("spawned", "adopted", "last_window_spawned"),
}

DISPLAY: dict[str, str] = {
    "cohac": "CoHAC",
    "hac": "HAC",
    "ddpg": "Adapted DDPG",
    "flat_cohac": "Flat CoHAC",
    "oracle": "Oracle (true mode)",
    "onehot": "One-hot mode input",
    "cohac_buffer": "CoHAC, persistent-buffer detector",
    "cohac_linear": "Linear detector",
    "cohac_mlp": "MLP detector",
    "cohac_5modules": "CoHAC, 5 modules allowed",
    "brax_sac": "Brax SAC",
    "brax_ppo": "Brax PPO",
}

_PALETTE = {
    "cohac": "tab:blue",
    "hac": "tab:orange",
    "ddpg": "tab:green",
    "flat_cohac": "tab:red",
    "oracle": "tab:purple",
    "onehot": "tab:brown",
    "cohac_buffer": "tab:pink",
    "cohac_linear": "tab:blue",
    "cohac_mlp": "tab:olive",
    "cohac_5modules": "tab:cyan",
    "brax_sac": "tab:gray",
    "brax_ppo": "gold",
}
_SPARE = ["tab:gray", "tab:olive", "tab:cyan", "tab:pink", "tab:brown", "gold", "navy", "teal"]

_TRUE_COLOR = "tab:blue"
_PRED_COLOR = "tab:orange"
_WRONG_COLOR = "tab:red"
_ENV_NAMES = {"pendulum": "Pendulum", "ant_reacher": "Ant Reacher", "ant": "Ant Reacher"}


def _col(df: pd.DataFrame | None, key: str) -> str | None:
    """The column of `df` that holds canonical column `key` (see ALIASES), or None."""
    if df is None or not len(df.columns):
        return None
    for name in ALIASES.get(key, (key,)):
        if name in df.columns:
            return name
    return None


def _color(label: str, i: int) -> str:
    if label in _PALETTE:
        return _PALETTE[label]
    for k in sorted(_PALETTE, key=len, reverse=True):  # variant labels: cohac_foo -> cohac's colour
        if label.startswith(k + "_"):
            return _PALETTE[k]
    return _SPARE[i % len(_SPARE)]


def _display(label: str, names: Mapping[str, str] | None = None) -> str:
    if names and label in names:
        return names[label]
    return DISPLAY.get(label, label)


# ----------------------------------------------------------------------------------------------
# loading

Results = dict[str, Any]
Source = str | os.PathLike | Mapping[str, Any]


def _is_results_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "config.json"))


def _as_results(x: Any) -> Results | None:
    """A loaded results dict from a path or a dict (loaded already); None (and a warning) on failure."""
    if isinstance(x, Mapping) and ("tests" in x or "train" in x or "windows" in x):
        out = {t: x.get(t) if isinstance(x.get(t), pd.DataFrame) else pd.DataFrame() for t in R.TABLES}
        out["config"] = dict(x.get("config") or {})
        out["summary"] = dict(x.get("summary") or {})
        return out
    if isinstance(x, pd.DataFrame):
        return {"tests": x, "train": pd.DataFrame(), "windows": pd.DataFrame(), "config": {}, "summary": {}}
    try:
        return R.load(os.fspath(x))
    except (OSError, ValueError, pd.errors.ParserError) as e:
        log.warning("cannot load results from %s: %s", x, e)
        return None


def discover(preset: Source) -> dict[str, Any]:
    """label -> results (path or loaded dict) of a preset: its subdirectories holding a config.json.

    A results directory itself (config.json at its top) is returned as {its agent or dir name: path};
    a mapping is returned as is (labels are its keys)."""
    if isinstance(preset, Mapping):
        return dict(preset)
    path = os.fspath(preset)
    if not os.path.isdir(path):
        log.warning("preset directory not found: %s", path)
        return {}
    if _is_results_dir(path):
        try:
            with open(os.path.join(path, "config.json")) as f:
                label = str(json.load(f).get("agent") or os.path.basename(os.path.normpath(path)))
        except (OSError, ValueError):
            label = os.path.basename(os.path.normpath(path))
        return {label: path}
    return {d: os.path.join(path, d) for d in sorted(os.listdir(path)) if _is_results_dir(os.path.join(path, d))}


def _groups(preset: Source) -> dict[str, dict[str, Any]]:
    """group -> {label -> results}: the preset's own agents as group '', plus each subdirectory that holds
    agents one level down (e.g. `<preset>/pendulum/cohac_mlp/`)."""
    out = {}
    own = discover(preset)
    if own:
        out[""] = own
    if not isinstance(preset, Mapping) and os.path.isdir(os.fspath(preset)):
        root = os.fspath(preset)
        for d in sorted(os.listdir(root)):
            sub = os.path.join(root, d)
            if os.path.isdir(sub) and not _is_results_dir(sub):
                found = discover(sub)
                if found:
                    out[d] = found
    return out


class _Pick:
    """The agents a figure wants, looked up in a preset by candidate labels; the missing ones are noted."""

    def __init__(self, preset: Source, wanted: Sequence[tuple[str, Sequence[str]]], figure: str):
        avail = discover(preset)
        self.runs: dict[str, Results] = {}
        self.missing: list[str] = []
        for key, candidates in wanted:
            got = None
            for c in (key, *candidates):
                if c in avail:
                    got = _as_results(avail[c])
                    if got is not None:
                        break
            if got is None:
                self.missing.append(key)
            else:
                self.runs[key] = got
        if self.missing:
            log.warning(
                "figure %s: skipping missing agent(s) %s (have: %s)",
                figure,
                ", ".join(self.missing),
                ", ".join(avail) or "nothing",
            )

    def only(self, *keys: str) -> dict[str, Results]:
        return {k: self.runs[k] for k in keys if k in self.runs}

    def any_config(self) -> dict:
        for r in self.runs.values():
            if r.get("config"):
                return r["config"]
        return {}


# ----------------------------------------------------------------------------------------------
# config look-ups (tolerant: the resolved config's nesting may vary)


def _find(cfg: Any, key: str) -> Any:
    """Breadth-first search of nested dicts for `key`; None if absent."""
    todo = [cfg]
    while todo:
        nxt = []
        for d in todo:
            if isinstance(d, Mapping):
                if key in d:
                    return d[key]
                nxt.extend(v for v in d.values() if isinstance(v, Mapping))
        todo = nxt
    return None


def _env_of(cfg: Mapping) -> Mapping:
    env = cfg.get("env") if isinstance(cfg, Mapping) else None
    return env if isinstance(env, Mapping) else {}


def _switch_every(cfg: Mapping) -> int | None:
    v = _env_of(cfg).get("switch_every", _find(cfg, "switch_every"))
    return int(v) if isinstance(v, int | float) and v > 0 else None


def _episodes(cfg: Mapping, res: Results | None = None) -> int | None:
    proto = cfg.get("protocol") if isinstance(cfg, Mapping) else None
    v = proto.get("episodes") if isinstance(proto, Mapping) else None
    if v is None:
        v = _find(cfg, "episodes")
    if isinstance(v, int | float) and v > 0:
        return int(v)
    train = (res or {}).get("train")
    ep = _col(train, "episode")
    return int(train[ep].max()) + 1 if ep else None


def _n_modes(cfg: Mapping, res: Results | None = None) -> int:
    modes = _env_of(cfg).get("modes")
    if isinstance(modes, Sequence) and not isinstance(modes, str):
        return max(1, len(modes))
    if isinstance(modes, str) and n_modes_of(_env_of(cfg)):  # a named set or a user's mode table
        return n_modes_of(_env_of(cfg))
    if isinstance(_find(cfg, "n_modes"), int):
        return int(_find(cfg, "n_modes"))
    n = 1
    for t, key in (("tests", "mode"), ("train", "true_mode"), ("windows", "true_mode")):
        df = (res or {}).get(t)
        c = _col(df, key)
        if c and len(df):
            n = max(n, int(df[c].max()) + 1)
    return n


def _mode_label(cfg: Mapping, mode: int) -> str:
    """'mode 2', or with a user's mode table 'mode 2 (length 1)': the parameters that tell the modes apart."""
    env = _env_of(cfg)
    if not isinstance(env.get("mode_table"), Mapping):
        return f"mode {mode}"
    try:
        return f"mode {mode} ({resolve(str(env.get('name', 'pendulum')), env['mode_table']).describe(mode)})"
    except (ValueError, IndexError):  # a table this version cannot read: the plain label
        return f"mode {mode}"


def _env_title(cfg: Mapping, n_modes: int | None = None) -> str:
    name = _env_of(cfg).get("name")
    txt = _ENV_NAMES.get(str(name), str(name)) if name else ""
    if n_modes:
        txt = f"{txt} ({n_modes} mode{'s' if n_modes != 1 else ''})".strip()
    return txt


def _window_size(cfg: Mapping) -> int | None:
    det = cfg.get("detector") if isinstance(cfg, Mapping) else None
    v = det.get("window") if isinstance(det, Mapping) else _find(cfg, "window")
    return int(v) if isinstance(v, int | float) and not isinstance(v, bool) and v > 0 else None


# ----------------------------------------------------------------------------------------------
# statistics over runs


def _band(per_run: pd.DataFrame, stat: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(center, low, high) over runs of a (x -> rows, run -> columns) table."""
    x = per_run.to_numpy(dtype=np.float64).T  # runs x points
    if stat == "iqm":
        c, lo, hi = M.iqm_bootstrap(x, axis=0)
        return np.atleast_1d(c), np.atleast_1d(lo), np.atleast_1d(hi)
    mean, half = M.t_interval(x, axis=0)
    mean, half = np.atleast_1d(mean), np.atleast_1d(half)
    return mean, mean - half, mean + half


def _plot_band(
    ax: Axes, x, center, lo, hi, label: str, color: str, clip: tuple[float, float] | None = None, **kw
) -> None:
    ax.plot(x, center, label=label, color=color, lw=kw.pop("lw", 1.6), **kw)
    if clip is not None:  # display only: a t-interval of rates can leave [0, 1]
        lo, hi = np.clip(lo, *clip), np.clip(hi, *clip)
    ok = np.isfinite(lo) & np.isfinite(hi)
    if ok.any():
        ax.fill_between(np.asarray(x)[ok], lo[ok], hi[ok], color=color, alpha=0.2, linewidth=0)


def _test_curve(tests: pd.DataFrame, column: str, mode: int | None = None) -> pd.DataFrame | None:
    """(after_episodes x run) table of a tests.csv column, averaged over modes (or one mode)."""
    x, r, v = _col(tests, "after_episodes"), _col(tests, "run"), _col(tests, column)
    if tests is None or not len(tests) or not (x and r and v):
        return None
    df = tests
    if mode is not None:
        m = _col(tests, "mode")
        if m is None:
            return None
        df = df[df[m] == mode]
        if not len(df):
            return None
    return df.groupby([x, r])[v].mean().unstack(r).sort_index()


def _max_length(res: Results) -> float:
    """An episode's primitive-step ceiling (the action budget) from a run's config; inf where unknown."""
    env = (res.get("config") or {}).get("env") or {}
    if env.get("max_actions"):
        return float(env["max_actions"])
    if not env.get("name"):
        return np.inf
    from cohac_jax.envs import make_env

    return float(make_env(env["name"]).max_actions)


def _curves(
    ax: Axes,
    results_by_label: Mapping[str, Any],
    column: str,
    mode: int | None,
    stat: str,
    names: Mapping[str, str] | None,
    **kw,
) -> list[str]:
    drawn = []
    for i, (label, res) in enumerate(results_by_label.items()):
        res = _as_results(res)
        table = None if res is None else _test_curve(res["tests"], column, mode)
        if table is None:
            log.warning("%s: no test phases with '%s'; skipped", label, column)
            continue
        c, lo, hi = _band(table, stat)
        clip = (0.0, 1.0) if column == "success" else (0.0, _max_length(res))
        _plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), _color(label, i), clip=clip, **kw)
        drawn.append(label)
    return drawn


def _finish(ax: Axes, drawn: Sequence[str], legend: bool = True, loc: str = "best") -> None:
    ax.grid(alpha=0.3)
    if drawn and legend:
        ax.legend(loc=loc, fontsize="small", framealpha=0.8)
    if not drawn:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="gray")


# ----------------------------------------------------------------------------------------------
# building blocks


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
    _finish(ax, drawn, legend)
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
    _finish(ax, drawn, legend)
    return drawn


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
    drawn = []
    for i, (label, res) in enumerate(results_by_label.items()):
        res = _as_results(res)
        train = None if res is None else res["train"]
        e, r, n = _col(train, "episode"), _col(train, "run"), _col(train, "length")
        if not (e and r and n) or not len(train):
            log.warning("%s: no train.csv lengths; skipped", label)
            continue
        table = train.groupby([e, r])[n].mean().unstack(r).sort_index()
        if smooth > 1:
            table = table.rolling(smooth, center=True, min_periods=1).mean()
        c, lo, hi = _band(table, stat)
        clip = (0.0, _max_length(res))  # display only: a t-interval of few runs can leave the feasible range
        _plot_band(ax, table.index.to_numpy(), c, lo, hi, _display(label, names), _color(label, i), clip=clip, lw=1.0)
        drawn.append(label)
    ax.set_xlabel("training episode")
    ax.set_ylabel(
        "training episode length (primitive steps)" + (f"\nrolling mean over {smooth} episodes" if smooth > 1 else "")
    )
    ax.set_ylim(bottom=0)
    _finish(ax, drawn, legend)
    return drawn


def mode_change_markers(
    ax: Axes, switch_every: int | None, episodes: int | None, label: str = "mode change", **kw
) -> int:
    """Dotted vertical lines at every mode change (multiples of `switch_every` below `episodes`).
    Returns the number of lines drawn (0 when either argument is missing)."""
    if not switch_every or not episodes:
        return 0
    xs = np.arange(switch_every, episodes, switch_every)
    style = dict(color=_TRUE_COLOR, ls=":", lw=1.0, alpha=0.8)
    style.update(kw)
    for j, x in enumerate(xs):
        ax.axvline(x, label=label if j == 0 else None, **style)
    return len(xs)


def episode_starts(lengths: Sequence[int] | np.ndarray) -> np.ndarray:
    """Global primitive step at which each episode starts, episodes laid end to end: [10, 20, 30] -> [0, 10, 30]."""
    n = np.asarray(lengths, dtype=np.int64).reshape(-1)
    return np.concatenate([[0], np.cumsum(n)[:-1]]) if n.size else np.zeros(0, np.int64)


def global_steps(train: pd.DataFrame, run: int = 0) -> pd.DataFrame:
    """One run's training episodes on the global-step axis: columns episode, start, end, length, true_mode
    and (when available) active_module, sorted by episode."""
    e, r, n = _col(train, "episode"), _col(train, "run"), _col(train, "length")
    if not (e and n):
        raise ValueError("train table needs 'episode' and 'length' columns")
    df = train if r is None else train[train[r] == run]
    df = df.drop_duplicates(subset=[e], keep="last").sort_values(e)
    out = pd.DataFrame({"episode": df[e].to_numpy(), "length": df[n].to_numpy(np.int64)})
    out["start"] = episode_starts(out["length"])
    out["end"] = out["start"] + out["length"]
    t = _col(df, "true_mode")
    out["true_mode"] = df[t].to_numpy(np.int64) if t else -1
    a = _col(df, "active_module")
    if a:
        out["active_module"] = df[a].to_numpy(np.int64)
    else:
        steps = sorted((c for c in df.columns if c.startswith("steps_module_")), key=lambda c: int(c.rsplit("_", 1)[1]))
        if steps:
            out["active_module"] = df[steps].to_numpy().argmax(axis=1)
    return out.reset_index(drop=True)


def place_windows(windows: pd.DataFrame, episodes: pd.DataFrame, window: int | None = None) -> np.ndarray:
    """Global step at which each of one run's detector windows closed (windows in table order).

    With the window size known, window k (0-based, counted over the run) closes at (k + 1) * window,
    clipped into the episode that logged it; otherwise the k windows of an episode are spread evenly
    over it, the last at its end. `episodes` is `global_steps(...)` of the same run."""
    e = _col(windows, "episode")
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


def trace_segments(
    data: Any, run: int = 0, train: pd.DataFrame | None = None, window: int | None = None, n_modes: int | None = None
) -> tuple[pd.DataFrame, dict[int, int]]:
    """One run's detector prediction vs true mode as constant segments on the global-step axis.

    `data`: a windows table (an 'active' column; placed with `place_windows`, a window's module holds from
    its close until the next window closes; before the first window module 0 acts), a train table (the
    episode's `active_module`, the module that acted most, over the whole episode) or a results directory
    / loaded results (windows preferred). Windows need `train` for the step axis; without it a window
    spans `window` steps (or 1, giving a window-index axis).

    Returns (segments with columns start, end, true_mode, module, predicted, wrong; mapping module -> mode).
    `predicted` is the matched mode, or n_modes + j for the j-th unmatched module; segments of unknown
    true mode (-1) are never `wrong`."""
    windows = None
    if isinstance(data, pd.DataFrame):
        if _col(data, "active") and not _col(data, "length"):
            windows = data
        else:
            train = data
    else:
        res = _as_results(data)
        if res is None:
            raise ValueError("no results to trace")
        window = window or _window_size(res["config"])
        train = res["train"] if train is None else train
        if len(res["windows"]) and _col(res["windows"], "active"):
            windows = res["windows"]
    if windows is not None:
        r = _col(windows, "run")
        w = windows if r is None else windows[windows[r] == run]
        act = w[_col(w, "active")].to_numpy(np.int64)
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
            t = _col(w, "true_mode")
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
            color=_WRONG_COLOR,
            alpha=0.15,
            linewidth=0,
            label="detector wrong",
        )
    ax.stairs(seg["true_mode"].to_numpy(), edges, baseline=None, color=_TRUE_COLOR, lw=3.0, label="true mode")
    ax.stairs(
        seg["predicted"].to_numpy(), edges, baseline=None, color=_PRED_COLOR, lw=1.4, label="predicted (matched module)"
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


# ----------------------------------------------------------------------------------------------
# figure plumbing


def _new(nrows: int = 1, ncols: int = 2, width: float = 5.6, height: float = 4.2) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width * ncols, height * nrows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig: Figure, out: str | os.PathLike, title: str, missing: Sequence[str] = ()) -> str:
    if missing:
        title = f"{title}\n[missing, skipped: {', '.join(missing)}]"
    fig.suptitle(title, fontsize="large")
    out = os.fspath(out)
    if not os.path.splitext(out)[1]:
        out += ".png"
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = os.path.join(os.path.dirname(os.path.abspath(out)), ".tmp-" + os.path.basename(out))
    fig.savefig(tmp, format=os.path.splitext(out)[1][1:] or "png")
    os.replace(tmp, out)
    return out


def _panel(ax: Axes, letter: str, text: str) -> None:
    ax.set_title(f"({letter}) {text}", fontsize="medium")


def _success_length(preset: Source, out, figure: str, title: str, wanted, names=None, stat: str = "mean") -> str:
    pick = _Pick(preset, wanted, figure)
    cfg = pick.any_config()
    env = _env_title(cfg, _n_modes(cfg, next(iter(pick.runs.values()), None)) if pick.runs else None)
    fig, axes = _new(1, 2)
    success_over_training(axes[0, 0], pick.runs, stat=stat, names=names)
    _panel(axes[0, 0], "a", "Success rate")
    length_over_training(axes[0, 1], pick.runs, stat=stat, names=names)
    _panel(axes[0, 1], "b", "Episodic length")
    return _save(fig, out, f"{title}{': ' + env if env else ''}", pick.missing)


_BASELINES = [("cohac", ()), ("hac", ()), ("ddpg", ()), ("flat_cohac", ())]
_VS_ORACLE = [("cohac", ()), ("oracle", ())]


def _trace_figure(preset: Source, out, figure: str, title: str, agent_candidates: Sequence[str], run: int) -> str:
    pick = _Pick(preset, [(agent_candidates[0], agent_candidates[1:])], figure)
    fig, axes = _new(1, 1, width=11.0, height=3.8)
    res = next(iter(pick.runs.values()), None)
    if res is None:
        _finish(axes[0, 0], [])
        return _save(fig, out, title, pick.missing)
    cfg = res["config"]
    mode_trace(axes[0, 0], res, run=run, n_modes=_n_modes(cfg, res))
    return _save(
        fig, out, f"{title}: {_display(agent_candidates[0])}, {_env_title(cfg, _n_modes(cfg, res))}", pick.missing
    )


# ----------------------------------------------------------------------------------------------
# the thesis's figures


def fig_5_3(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Pendulum baselines: test success and episode length of cohac, hac, ddpg, flat_cohac."""
    return _success_length(preset, out, "5.3", "Figure 5.3: baselines", _BASELINES, stat=stat)


def fig_5_4(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """Ant Reacher baselines: test success and episode length of cohac, hac, ddpg, flat_cohac."""
    return _success_length(preset, out, "5.4", "Figure 5.4: baselines", _BASELINES, stat=stat)


def fig_5_5(preset: Source, out: str | os.PathLike, smooth: int = 10) -> str:
    """HAC's training-episode length per episode with the mode changes marked (dotted lines)."""
    pick = _Pick(preset, [("hac", ())], "5.5")
    fig, axes = _new(1, 1, width=10.0, height=4.2)
    ax = axes[0, 0]
    drawn = train_length_over_training(ax, pick.runs, smooth=smooth, legend=False)
    cfg = pick.any_config()
    res = pick.runs.get("hac")
    if drawn:
        n = mode_change_markers(ax, _switch_every(cfg), _episodes(cfg, res))
        if not n:  # no schedule in the config: mark where run 0's true mode changed
            train = res["train"]
            eps = global_steps(train, int(train[_col(train, "run")].min())) if _col(train, "run") else None
            if eps is not None:
                ch = eps["episode"].to_numpy()[1:][np.diff(eps["true_mode"].to_numpy()) != 0]
                for j, x in enumerate(ch):
                    ax.axvline(x, color=_TRUE_COLOR, ls=":", lw=1.0, label="mode change" if j == 0 else None)
        ax.legend(loc="upper right", fontsize="small")
    env = _env_title(cfg, _n_modes(cfg, res) if res else None)
    return _save(fig, out, f"Figure 5.5: HAC training episode length{': ' + env if env else ''}", pick.missing)


def fig_5_6(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """CoHAC vs the oracle (true mode instead of the detector), pendulum: success and length."""
    return _success_length(preset, out, "5.6", "Figure 5.6: CoHAC vs perfect context detector", _VS_ORACLE, stat=stat)


def fig_5_8(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """CoHAC vs the oracle, Ant Reacher: success and length."""
    return _success_length(preset, out, "5.8", "Figure 5.8: CoHAC vs perfect context detector", _VS_ORACLE, stat=stat)


def fig_5_7(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Predicted vs true mode over one CoHAC run (pendulum, 2 modes)."""
    return _trace_figure(preset, out, "5.7", "Figure 5.7: predicted vs true mode", ("cohac",), run)


def fig_5_10(preset: Source, out: str | os.PathLike, run: int = 0) -> str:
    """Predicted vs true mode over one CoHAC run (pendulum, 3 modes)."""
    return _trace_figure(preset, out, "5.10", "Figure 5.10: predicted vs true mode", ("cohac",), run)


def fig_5_9(preset: Source, out: str | os.PathLike, stat: str = "mean") -> str:
    """3-mode pendulum, cohac vs oracle: success overall and episode length (top), success per mode (bottom)."""
    pick = _Pick(preset, _VS_ORACLE, "5.9")
    cfg = pick.any_config()
    n = max([_n_modes(r["config"] or cfg, r) for r in pick.runs.values()] or [_n_modes(cfg)])
    fig = Figure(figsize=(max(11.2, 4.0 * n), 8.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subfigures(2, 1)
    a = top.subplots(1, 2)
    success_over_training(a[0], pick.runs, stat=stat)
    _panel(a[0], "a", "Success rate, all modes")
    length_over_training(a[1], pick.runs, stat=stat)
    _panel(a[1], "b", "Episodic length")
    b = np.atleast_1d(bottom.subplots(1, n, sharey=True))
    for m in range(n):
        success_over_training(b[m], pick.runs, mode=m, stat=stat, legend=m == 0)
        _panel(b[m], chr(ord("c") + m), f"Success rate in {_mode_label(cfg, m)}")
    return _save(fig, out, f"Figure 5.9: CoHAC vs perfect context detector: {_env_title(cfg, n)}", pick.missing)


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
    """Success over env steps (issue 18's baselines preset): `step_figure.fig_baselines`."""
    from cohac_jax.step_figure import fig_baselines

    return fig_baselines(preset, out, stat)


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
