"""The results store: one directory per experiment, tidy tables a user loads with pandas.

    <dir>/config.json     the resolved ExperimentConfig
    <dir>/tests.csv       one row per run x test phase x mode: success rate, mean episode length
    <dir>/train.csv       one row per run x training episode: length, success, true mode, active module
    <dir>/windows.csv     one row per run x detector window: active module, true mode, loss, live modules
    <dir>/summary.json    final success per mode (mean, 95% t-interval, IQM + bootstrap), detector quality
    <dir>/checkpoints/    orbax checkpoints (see `checkpoint`)
    <dir>/status.json     what the progress bar shows, rewritten after every chunk (`progress`)

Every file is written atomically (a temporary file in the same directory, then `os.replace`), so a
reader or a killed writer never sees a half-written table. Rows carry the chunk that produced them,
so a resumed run can drop rows written after its checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import numpy as np
import pandas as pd

from cohac_jax import metrics as M

TABLES = ("tests", "train", "windows")
# the columns every row of a table has, whatever the agent (the header of a table with no rows)
KEY_COLUMNS = {
    "tests": ("chunk", "seed", "run", "phase", "after_episodes", "mode", "success", "mean_length"),
    "train": ("chunk", "seed", "run", "episode"),
    "windows": ("chunk", "seed", "run", "episode", "true_mode"),
}


def atomic_write_text(path: str, text: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; a results file is as readable as any other
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# ----------------------------------------------------------------------------------------------
# Metrics of compiled chunks -> table rows
# ----------------------------------------------------------------------------------------------
def train_rows(m: dict, seeds: tuple[int, ...], start: int, chunk: int) -> pd.DataFrame:
    """Per-episode training metrics (leaves (n, runs, ...)) -> one row per run x episode."""
    n, runs = m["length"].shape
    usage = m["usage"]  # (n, runs, n_modules)
    cols = {
        "chunk": np.full(n * runs, chunk),
        "seed": np.tile(np.asarray(seeds), n),
        "run": np.tile(np.arange(runs), n),
        "episode": np.repeat(np.arange(start, start + n), runs),
        "length": m["length"].reshape(-1),
        "success": m["success"].reshape(-1).astype(np.int8),
        "true_mode": m["true_mode"].reshape(-1),
        "active_module": usage.argmax(-1).reshape(-1),  # the module that acted most in the episode
    }
    for k in range(usage.shape[-1]):
        cols[f"steps_module_{k}"] = usage[..., k].reshape(-1)
    if "usage_modes" in m:  # switches inside episodes: the mode it started in, its switches, module x mode steps
        cols["switches"] = m["switches"].reshape(-1)
        um = m["usage_modes"]  # (n, runs, n_modules, n_modes)
        for k in range(um.shape[-2]):
            for j in range(um.shape[-1]):
                cols[f"steps_module_{k}_mode_{j}"] = um[..., k, j].reshape(-1)
    if "events" in m:  # the episode's per-step trace as change points "step:true_mode:module;..." (plots.modes)
        ev, count = m["events"].reshape(-1, *m["events"].shape[-2:]), m["n_events"].reshape(-1)
        cols["n_events"] = count
        cols["events"] = [
            ";".join(f"{s}:{t}:{k}" for s, t, k in e[: min(c, len(e))]) for e, c in zip(ev, count, strict=True)
        ]
    if "drift_position" in m:  # a drift: where it stood at the episode's start (true_mode is the nearest mode)
        cols["drift_position"] = m["drift_position"].reshape(-1)
    for key, v in m.items():
        if key.startswith(("critic_loss_", "actor_loss_", "q_mean_", "reached_", "buffer_")):
            cols[key] = np.asarray(v).reshape(-1)
    return pd.DataFrame(cols)


def window_rows(m: dict, seeds: tuple[int, ...], start: int, chunk: int) -> pd.DataFrame:
    """The detector windows closed in a training chunk -> one row per run x window."""
    if "windows" not in m:
        return pd.DataFrame()
    w, count = m["windows"], m["n_windows"]  # leaves (n, runs, W); (n, runs)
    n, runs = count.shape
    W = next(iter(w.values())).shape[-1]
    valid = np.arange(W)[None, None] < count[..., None]
    ep = np.broadcast_to(np.arange(start, start + n)[:, None, None], valid.shape)
    run = np.broadcast_to(np.arange(runs)[None, :, None], valid.shape)
    mode = np.broadcast_to(m["true_mode"][..., None], valid.shape)
    cols = {
        "chunk": np.full(int(valid.sum()), chunk),
        "seed": np.asarray(seeds)[run[valid]],
        "run": run[valid],
        "episode": ep[valid],
        "true_mode": mode[valid],
    }
    for k, v in w.items():
        cols[k] = v[valid]
    return pd.DataFrame(cols)


def test_rows(m: dict, seeds: tuple[int, ...], phase: int, after: int, chunk: int) -> pd.DataFrame:
    """One test phase's metrics (leaves (n_modes, per_mode, runs)) -> one row per run x mode."""
    n_modes, _, runs = m["success"].shape
    success = m["success"].mean(axis=1)  # (n_modes, runs)
    length = m["length"].mean(axis=1)
    return pd.DataFrame(
        {
            "chunk": chunk,
            "seed": np.tile(np.asarray(seeds), n_modes),
            "run": np.tile(np.arange(runs), n_modes),
            "phase": phase,
            "after_episodes": after,
            "mode": np.repeat(np.arange(n_modes), runs),
            "success": success.reshape(-1),
            "mean_length": length.reshape(-1),
        }
    )


# ----------------------------------------------------------------------------------------------
# The store
# ----------------------------------------------------------------------------------------------
class ResultsStore:
    """Accumulates table rows in memory and rewrites each table atomically on `flush`."""

    def __init__(self, path: str | None):
        self.path = path
        self.tables: dict[str, list[pd.DataFrame]] = {t: [] for t in TABLES}

    def add(self, table: str, rows: pd.DataFrame) -> None:
        if len(rows):
            self.tables[table].append(rows)

    def frame(self, table: str) -> pd.DataFrame:
        parts = self.tables[table]
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()

    def flush(self) -> None:
        if self.path is None:
            return
        for t in TABLES:
            df = self.frame(t)
            # a table with no rows yet (windows of an agent without a detector) still gets its header: every
            # CSV of a results directory reads as a table
            text = df.to_csv(index=False) if len(df.columns) else ",".join(KEY_COLUMNS[t]) + "\n"
            atomic_write_text(os.path.join(self.path, f"{t}.csv"), text)

    def truncate(self, last_chunk: int) -> None:
        """Drop rows written after chunk `last_chunk` (used when resuming from a checkpoint)."""
        for t in TABLES:
            df = self.frame(t)
            self.tables[t] = [df[df["chunk"] <= last_chunk]] if len(df) else []

    @classmethod
    def load(cls, path: str) -> ResultsStore:
        store = cls(path)
        for t in TABLES:
            f = os.path.join(path, f"{t}.csv")
            if not os.path.exists(f) and os.path.exists(f + ".gz"):
                f += ".gz"  # a committed record keeps its large tables gzipped; pandas reads them as they are
            if os.path.exists(f) and os.path.getsize(f) > 1:
                df = pd.read_csv(f)
                store.tables[t] = [df] if len(df) else []  # a header alone: no rows yet
        return store


# ----------------------------------------------------------------------------------------------
# Summaries
# ----------------------------------------------------------------------------------------------
def success_curve(tests: pd.DataFrame) -> pd.DataFrame:
    """Per test phase (and overall over modes): mean success over seeds with 95% t-interval and IQM."""
    per_run = tests.groupby(["after_episodes", "run"])["success"].mean().unstack("run")  # phases x runs
    x = per_run.to_numpy().T  # runs x phases
    mean, half = M.t_interval(x, axis=0)
    iqm, lo, hi = M.iqm_bootstrap(x, axis=0)
    return pd.DataFrame(
        {"after_episodes": per_run.index, "mean": mean, "ci": half, "iqm": iqm, "iqm_low": lo, "iqm_high": hi}
    )


def of_setting(df: pd.DataFrame, k: int) -> pd.DataFrame:
    """The rows of population setting k (a table without a `setting` column, or an empty one, as it is)."""
    return df[df["setting"] == k] if len(df) and "setting" in df else df


def write_setting(src: str, dst: str, k: int, runs_per_setting: int) -> None:
    """Population setting k's tables of the results directory `src`, written to `dst` as setting k alone writes
    them: its rows, `run` counted from 0, `setting` 0 (a table without that column is copied as it is)."""
    for t in TABLES:
        f = os.path.join(src, f"{t}.csv")
        if not os.path.exists(f):
            continue
        df = pd.read_csv(f) if os.path.getsize(f) > 1 else pd.DataFrame()
        if "setting" in df:
            df = df[df["setting"] == k].copy()
            df["run"] -= k * runs_per_setting
            df["setting"] = 0
        text = df.to_csv(index=False) if len(df.columns) else ",".join(KEY_COLUMNS[t]) + "\n"
        atomic_write_text(os.path.join(dst, f"{t}.csv"), text)


def setting_summary(summary: dict, k: int) -> dict:
    """A population's summary.json -> setting k's: the run's facts with setting k's figures in place of the whole's."""
    return {**{n: v for n, v in summary.items() if n != "settings"}, **summary["settings"][k]}


def summarize(store: ResultsStore, n_modes: int, setting: int | None = None) -> dict:
    """Final-phase success per mode and overall; detector matched accuracy and modules used.

    `setting`: only the runs of that population setting (tables with a `setting` column)."""
    frames = [store.frame(t) for t in ("tests", "train", "windows")]
    if setting is not None:
        frames = [of_setting(f, setting) for f in frames]
    return summarize_frames(*frames, n_modes=n_modes)


def summarize_frames(tests: pd.DataFrame, train: pd.DataFrame, windows: pd.DataFrame, n_modes: int) -> dict:
    """`summarize` on the three tables."""
    out: dict[str, Any] = {}
    if len(tests):
        last = tests[tests["phase"] == tests["phase"].max()]
        overall = last.groupby("run")["success"].mean().to_numpy()
        mean, half = M.t_interval(overall)
        out["final_after_episodes"] = int(last["after_episodes"].iloc[0])
        out["final_success"] = {
            "mean": float(mean),
            "ci95": float(half),
            "iqm": float(M.iqm(overall)),
            "per_seed": [round(float(v), 4) for v in overall],
        }
        per_mode = {}
        for m, g in last.groupby("mode"):
            mm, hh = M.t_interval(g["success"].to_numpy())
            per_mode[int(m)] = {"mean": float(mm), "ci95": float(hh)}
        out["final_success_per_mode"] = per_mode
        out["best_success"] = float(success_curve(tests)["mean"].max())
    if len(train) and "steps_module_1" in train:
        accs, live = [], []
        steps_cols = sorted(c for c in train if c.startswith("steps_module_") and "_mode_" not in c)
        joint = "switches" in train  # switches inside episodes: the module x mode step counts
        for _, g in train.groupby("run"):
            # exact per-step accuracy: usage counts per true mode form the confusion
            conf = np.zeros((len(steps_cols), n_modes))
            if joint:
                for k in range(len(steps_cols)):
                    conf[k] = [g[f"steps_module_{k}_mode_{j}"].sum() for j in range(n_modes)]
            else:  # one mode per episode
                for mode, gm in g.groupby("true_mode"):
                    conf[:, int(mode)] = gm[steps_cols].to_numpy().sum(axis=0)
            accs.append(_matched_from_confusion(conf))
            live.append(int((conf.sum(axis=1) > 0).sum()))
        out["detector_matched_accuracy"] = {"mean": float(np.mean(accs)), "per_seed": [round(a, 4) for a in accs]}
        out["modules_used"] = live
    if len(windows) and "n_live" in windows:
        out["modules_live_at_end"] = [int(g["n_live"].iloc[-1]) for _, g in windows.groupby("run")]
        # at window resolution: windows from a true mode change until the detector shows the new mode, and
        # switches onto a wrong mode (modules matched to modes per run)
        delays, false = [], []
        for _, g in windows.groupby("run"):
            pred, true = g["active"].to_numpy(), g["true_mode"].to_numpy()
            d = M.switch_delays(pred, true)
            delays.append(float(np.median(d)) if len(d) and np.isfinite(d).any() else None)
            false.append(int(M.false_switches(pred, true)))
        out["switch_delay_windows_median"] = delays
        out["false_switches"] = false
    return out


def _matched_from_confusion(conf: np.ndarray) -> float:
    from scipy.optimize import linear_sum_assignment

    r, c = linear_sum_assignment(conf, maximize=True)
    total = conf.sum()
    return float(conf[r, c].sum() / total) if total else float("nan")


def load(path: str) -> dict[str, Any]:
    """A results directory as {'config': dict, 'tests'/'train'/'windows': DataFrame, 'summary': dict}."""
    if not os.path.isdir(path):
        raise FileNotFoundError(f"results directory not found: {path}")
    cfg_file = os.path.join(path, "config.json")
    if not os.path.exists(cfg_file):
        raise FileNotFoundError(f"{path} is not a cohac-jax results directory (no config.json)")
    store = ResultsStore.load(path)
    out: dict[str, Any] = {t: store.frame(t) for t in TABLES}
    with open(cfg_file) as f:
        out["config"] = json.load(f)
    summary = os.path.join(path, "summary.json")
    out["summary"] = json.load(open(summary)) if os.path.exists(summary) else {}
    return out
