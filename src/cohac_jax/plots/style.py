"""How the figures look and are written: names and colours of agents, a curve with its band over runs,
empty-panel and legend handling, and the figure's creation and atomic save (Agg canvas, no pyplot)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cohac_jax import metrics as M

DISPLAY: dict[str, str] = {
    "cohac": "CoHAC",
    "cohac_action": "CoHAC, default detector (action test)",
    "cohac_cusum": "CoHAC, CUSUM detector",
    "hac": "HAC",
    "ddpg": "Adapted DDPG",
    "flat_cohac": "Flat CoHAC",
    "oracle": "Oracle (true mode)",
    "onehot": "One-hot mode input",
    "cohac_buffer": "CoHAC, persistent-buffer detector",
    "cohac_linear": "Linear detector",
    "cohac_mlp": "MLP detector",
    "cohac_5modules": "CoHAC, 5 modules allowed",
    "cohac_double_q": "CoHAC, clipped double Q",
    "cohac_mid_level": "CoHAC, modules at the middle level",
    "brax_sac": "Brax SAC",
    "brax_ppo": "Brax PPO",
}


_PALETTE = {
    "cohac": "tab:blue",
    "cohac_action": "navy",
    "cohac_cusum": "tab:green",
    "hac": "tab:orange",
    "ddpg": "tab:green",
    "flat_cohac": "tab:red",
    "oracle": "tab:purple",
    "onehot": "tab:brown",
    "cohac_buffer": "tab:pink",
    "cohac_linear": "tab:blue",
    "cohac_mlp": "tab:olive",
    "cohac_5modules": "tab:cyan",
    "cohac_double_q": "teal",
    "cohac_mid_level": "crimson",
    "brax_sac": "tab:gray",
    "brax_ppo": "gold",
}
_SPARE = ["tab:gray", "tab:olive", "tab:cyan", "tab:pink", "tab:brown", "gold", "navy", "teal", "maroon", "black"]


TRUE_COLOR = "tab:blue"
PRED_COLOR = "tab:orange"
WRONG_COLOR = "tab:red"


def _color(label: str, i: int) -> str:
    if label in _PALETTE:
        return _PALETTE[label]
    for k in sorted(_PALETTE, key=len, reverse=True):  # variant labels: cohac_foo -> cohac's colour
        if label.startswith(k + "_"):
            return _PALETTE[k]
    return _SPARE[i % len(_SPARE)]


def _colors(labels: Sequence[str]) -> dict[str, str]:
    """Each label's colour in one figure: its own (`_color`), unless another label of the figure has it already,
    then the first spare colour unused there. A variant label (`cohac_foo`) shares its base's colour only when the
    base is not drawn beside it (until 2026-12-17 beyond's cohac, cohac_double_q and cohac_mid_level were all blue)."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for label in labels:  # own palette entries first: they keep their colour whatever the order
        if label in _PALETTE and _PALETTE[label] not in used:
            out[label] = _PALETTE[label]
            used.add(out[label])
    for i, label in enumerate(labels):
        if label in out:
            continue
        c = _color(label, i)
        if c in used:
            c = next((s for s in _SPARE if s not in used), c)
        out[label] = c
        used.add(c)
    return out


def _display(label: str, names: Mapping[str, str] | None = None) -> str:
    if names and label in names:
        return names[label]
    return DISPLAY.get(label, label)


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


def plot_band(
    ax: Axes, x, center, lo, hi, label: str, color: str, clip: tuple[float, float] | None = None, **kw
) -> None:
    ax.plot(x, center, label=label, color=color, lw=kw.pop("lw", 1.6), **kw)
    if clip is not None:  # display only: a t-interval of rates can leave [0, 1]
        lo, hi = np.clip(lo, *clip), np.clip(hi, *clip)
    ok = np.isfinite(lo) & np.isfinite(hi)
    if ok.any():
        ax.fill_between(np.asarray(x)[ok], lo[ok], hi[ok], color=color, alpha=0.2, linewidth=0)


def finish(ax: Axes, drawn: Sequence[str], legend: bool = True, loc: str = "best") -> None:
    ax.grid(alpha=0.3)
    if drawn and legend:
        ax.legend(loc=loc, fontsize="small", framealpha=0.8)
    if not drawn:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="gray")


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
