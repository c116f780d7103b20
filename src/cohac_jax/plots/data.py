"""What the figures read: results directories found in a preset, loaded tolerantly, and the few config
fields the figures need (mode count, schedule, window size, labels). Nothing here draws."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from cohac_jax import results as R
from cohac_jax.envs.mode_table import n_modes_of, resolve

log = logging.getLogger(__package__)  # the package's logger: warnings read `cohac_jax.plots` as before the split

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


_ENV_NAMES = {"pendulum": "Pendulum", "ant_reacher": "Ant Reacher", "ant": "Ant Reacher"}


def col(df: pd.DataFrame | None, key: str) -> str | None:
    """The column of `df` that holds canonical column `key` (see ALIASES), or None."""
    if df is None or not len(df.columns):
        return None
    for name in ALIASES.get(key, (key,)):
        if name in df.columns:
            return name
    return None


# ----------------------------------------------------------------------------------------------
# loading


Results = dict[str, Any]
Source = str | os.PathLike | Mapping[str, Any]


def _is_results_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "config.json"))


def as_results(x: Any) -> Results | None:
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


class Pick:
    """The agents a figure wants, looked up in a preset by candidate labels; the missing ones are noted, except
    the `optional` keys (drawn when the preset has them: the default detector's `cohac_action` beside the thesis's)."""

    def __init__(
        self,
        preset: Source,
        wanted: Sequence[tuple[str, Sequence[str]]],
        figure: str,
        optional: Sequence[str] = (),
    ):
        avail = discover(preset)
        self.runs: dict[str, Results] = {}
        self.missing: list[str] = []
        for key, candidates in wanted:
            got = None
            for c in (key, *candidates):
                if c in avail:
                    got = as_results(avail[c])
                    if got is not None:
                        break
            if got is None:
                if key not in optional:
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


def find(cfg: Any, key: str) -> Any:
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


def env_of(cfg: Mapping) -> Mapping:
    env = cfg.get("env") if isinstance(cfg, Mapping) else None
    return env if isinstance(env, Mapping) else {}


def _switch_every(cfg: Mapping) -> int | None:
    v = env_of(cfg).get("switch_every", find(cfg, "switch_every"))
    return int(v) if isinstance(v, int | float) and v > 0 else None


def _episodes(cfg: Mapping, res: Results | None = None) -> int | None:
    proto = cfg.get("protocol") if isinstance(cfg, Mapping) else None
    v = proto.get("episodes") if isinstance(proto, Mapping) else None
    if v is None:
        v = find(cfg, "episodes")
    if isinstance(v, int | float) and v > 0:
        return int(v)
    train = (res or {}).get("train")
    ep = col(train, "episode")
    return int(train[ep].max()) + 1 if ep else None


def _n_modes(cfg: Mapping, res: Results | None = None) -> int:
    modes = env_of(cfg).get("modes")
    if isinstance(modes, Sequence) and not isinstance(modes, str):
        return max(1, len(modes))
    if isinstance(modes, str) and n_modes_of(env_of(cfg)):  # a named set or a user's mode table
        return n_modes_of(env_of(cfg))
    if isinstance(find(cfg, "n_modes"), int):
        return int(find(cfg, "n_modes"))
    n = 1
    for t, key in (("tests", "mode"), ("train", "true_mode"), ("windows", "true_mode")):
        df = (res or {}).get(t)
        c = col(df, key)
        if c and len(df):
            n = max(n, int(df[c].max()) + 1)
    return n


def mode_label(cfg: Mapping, mode: int) -> str:
    """'mode 2', or with a user's mode table 'mode 2 (length 1)': the parameters that tell the modes apart."""
    env = env_of(cfg)
    if not isinstance(env.get("mode_table"), Mapping):
        return f"mode {mode}"
    try:
        return f"mode {mode} ({resolve(str(env.get('name', 'pendulum')), env['mode_table']).describe(mode)})"
    except (ValueError, IndexError):  # a table this version cannot read: the plain label
        return f"mode {mode}"


def env_title(cfg: Mapping, n_modes: int | None = None) -> str:
    name = env_of(cfg).get("name")
    txt = _ENV_NAMES.get(str(name), str(name)) if name else ""
    if n_modes:
        txt = f"{txt} ({n_modes} mode{'s' if n_modes != 1 else ''})".strip()
    return txt


def window_size(cfg: Mapping) -> int | None:
    det = cfg.get("detector") if isinstance(cfg, Mapping) else None
    v = det.get("window") if isinstance(det, Mapping) else find(cfg, "window")
    return int(v) if isinstance(v, int | float) and not isinstance(v, bool) and v > 0 else None


def max_length(res: Results) -> float:
    """An episode's primitive-step ceiling (the action budget) from a run's config; inf where unknown."""
    env = (res.get("config") or {}).get("env") or {}
    if env.get("max_actions"):
        return float(env["max_actions"])
    if not env.get("name"):
        return np.inf
    from cohac_jax.envs import make_env

    return float(make_env(env["name"]).max_actions)
