"""What a user watches while long work runs, and where it goes.

    test m0 0.85 m1 0.40 | live 2 | 3.4 ep/s | finish 05:12:30 (in 1m45s)

`status_parts` formats a run's latest facts (the test success per mode of its newest test phase, the detector's
live modules, mean over runs); `Progress` shows them with the work done of its total, the rate and the projected
finish (a wall-clock time) in one of three ways:
  - a terminal (the stream's isatty()): a tqdm bar redrawn in place;
  - anything else (a log file, a pipe): a plain line now and then (`interval_s`, and whenever `update(force=True)`,
    e.g. after each test phase), no carriage returns, so a log reads line by line;
  - quiet (`enabled=False`, the commands' --quiet / --no-progress): nothing.
With `status_path`, every update also rewrites a small JSON file (atomically): a parent that trains runs in child
processes (`cohac run`, `cohac sweep --jobs N`) shows them with `Board`, one row per child.

The projected finish extrapolates the rate measured since the end of the first update (that one pays the
compile), over everything measured (test phases included, as they cost wall time between the updates).
"""

from __future__ import annotations

import glob
import json
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

INTERVAL_S = 30.0  # seconds between plain lines in a log
TICK_S = 1.0  # seconds between a bar's redraws without news
BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} {unit} [{elapsed}{postfix}]"


# ----------------------------------------------------------------------------------------------
# What a run shows
# ----------------------------------------------------------------------------------------------
def test_success(m: dict) -> list[float]:
    """Per mode, the mean test success of a test phase's metrics (leaves (n_modes, per_mode, runs)), over runs."""
    s = np.asarray(m["success"], dtype=float)
    return [float(v) for v in s.reshape(s.shape[0], -1).mean(axis=1)]


def live_modules(tracker: Any) -> np.ndarray | None:
    """Per run, how many detector modules are live (the tracker's `live` mask, (runs, max_modules)); None without
    a detector."""
    live = getattr(tracker, "live", None)
    if live is None:
        return None
    return np.asarray(live).reshape(np.asarray(live).shape[0], -1).sum(axis=1)


def live_from_windows(m: dict) -> np.ndarray | None:
    """Per run, the live modules after the last detector window a training chunk closed (its metrics `windows.n_live`
    (n, runs, W) with `n_windows` (n, runs)); None without a detector or without a closed window in every run."""
    if "windows" not in m or "n_live" not in m["windows"]:
        return None
    n_live, count = np.asarray(m["windows"]["n_live"]), np.asarray(m["n_windows"])
    out = []
    for r in range(count.shape[1]):
        eps = np.flatnonzero(count[:, r] > 0)
        if not len(eps):
            return None
        e = eps[-1]
        out.append(int(n_live[e, r, count[e, r] - 1]))
    return np.asarray(out)


def format_live(live: Sequence[float] | np.ndarray) -> str:
    """'live 2' when every run has the same count, else the mean and range over runs: 'live 2.3 (2-3)'."""
    v = np.asarray(live, dtype=float)
    lo, hi = int(v.min()), int(v.max())
    return f"live {lo}" if lo == hi else f"live {v.mean():.1f} ({lo}-{hi})"


def status_parts(
    test: Sequence[float] | None = None, live: Sequence[float] | np.ndarray | None = None, train: float | None = None
) -> list[str]:
    """The facts of one run (or a batch of runs) a user watches, each a short string: the newest test phase's
    success per mode ('test m0 0.85 m1 0.40'), the detector's live modules, the last chunk's training success."""
    parts = []
    if test is not None and len(test):
        parts.append("test " + " ".join(f"m{k} {v:.2f}" for k, v in enumerate(test)))
    if live is not None and len(live):
        parts.append(format_live(live))
    if train is not None:
        parts.append(f"train {train:.2f}")
    return parts


def duration(s: float) -> str:
    """12s, 3m05s, 2h07m."""
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def clock(t: float, now: float | None = None) -> str:
    """A wall-clock time (local), with the date when it is not today."""
    now = time.time() if now is None else now
    same_day = time.localtime(t)[:3] == time.localtime(now)[:3]
    return time.strftime("%H:%M:%S" if same_day else "%Y-%m-%d %H:%M", time.localtime(t))


def timing_parts(rate: float | None, unit: str, finish_t: float | None, now: float | None = None) -> list[str]:
    """'3.4 ep/s', 'finish 05:12:30 (in 1m45s)'."""
    now = time.time() if now is None else now
    parts = []
    if rate:
        parts.append(f"{rate:.1f} {unit}/s" if rate >= 0.1 else f"{60 * rate:.1f} {unit}/min")
    if finish_t is not None:
        parts.append(f"finish {clock(finish_t, now)} (in {duration(finish_t - now)})")
    return parts


class Rate:
    """Work per second and the projected finish, from (time, done) points. An interval that paid a compile (the
    first one, and any marked `skip`) does not count towards the rate, unless nothing else was measured yet."""

    def __init__(self, done: int, t0: float | None = None):
        self.t0, self.done0 = time.time() if t0 is None else t0, done
        self.last: tuple[float, int] = (self.t0, done)
        self.counted_s, self.counted = 0.0, 0  # time and work of the intervals that count

    def add(self, done: int, t: float | None = None, skip: bool | None = None) -> None:
        """A point; one with no new work (after a test phase) moves the time on, lowering the rate. `skip`: the
        interval up to it paid a compile (None: only the first one did)."""
        t = time.time() if t is None else t
        if skip is None:
            skip = self.last[0] == self.t0
        if not skip:
            self.counted_s += t - self.last[0]
            self.counted += done - self.last[1]
        self.last = (t, done)

    def per_s(self) -> float | None:
        if self.counted > 0 and self.counted_s > 0:
            return self.counted / self.counted_s
        dt, dd = self.last[0] - self.t0, self.last[1] - self.done0
        return dd / dt if dd > 0 and dt > 0 else None

    def finish_t(self, total: int) -> float | None:
        r = self.per_s()
        return None if r is None else self.last[0] + max(0, total - self.last[1]) / r


# ----------------------------------------------------------------------------------------------
# Where it goes: a bar, plain lines, or nothing
# ----------------------------------------------------------------------------------------------
def _is_tty(f: TextIO) -> bool:
    try:
        return f.isatty()
    except (AttributeError, ValueError):
        return False


def on_terminal(file: TextIO | None = None) -> bool:
    """Whether a `Progress` on `file` (default stderr) draws a bar (else it writes plain lines): a terminal, or the
    default stream in a Jupyter kernel (tqdm.auto draws its widget there)."""
    if file is None and "ipykernel" in sys.modules:
        return True
    return _is_tty(sys.stderr if file is None else file)


class Progress:
    """Work done of `total` with the facts of `update`: a tqdm bar on a terminal, plain lines elsewhere, nothing
    when not `enabled`. `position`: a row among several bars (`Board`)."""

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "ep",
        enabled: bool = True,
        initial: int = 0,
        file: TextIO | None = None,
        interval_s: float = INTERVAL_S,
        status_path: str | None = None,
        position: int | None = None,
        leave: bool = True,
    ):
        self.total, self.desc, self.unit, self.done = total, desc, unit, initial
        self.file = sys.stderr if file is None else file
        self.mode = "quiet" if not enabled else ("bar" if on_terminal(file) else "lines")
        self.interval_s, self.status_path = interval_s, status_path
        self.rate = Rate(initial)
        self.parts: list[str] = []
        self.finish: float | None = None
        self.per_s: float | None = None
        self.last_line = 0.0  # when a plain line was last written (0: never)
        self.line_done = -1  # the work done it showed
        self.bar = None
        self.frozen = False
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                desc=desc,
                unit=unit,
                file=self.file,
                dynamic_ncols=True,
                bar_format=BAR_FORMAT,
                position=position,
                leave=leave,
            )
            # tqdm redraws only on updates: tick, so its clock and the time left move during a long compile
            self._stop = threading.Event()
            threading.Thread(target=self._ticker, daemon=True, name=f"progress {desc}").start()
        self._write_status(closed=False)

    def _ticker(self) -> None:
        while not self._stop.wait(TICK_S):
            bar = self.bar
            if bar is None or self.frozen:
                return
            bar.set_postfix_str(" | ".join(self._shown(time.time())), refresh=False)
            bar.refresh()

    def update(
        self,
        done: int,
        parts: Sequence[str] = (),
        force: bool = False,
        rate: float | None = None,
        finish_t: float | None = None,
        estimate: bool = True,
        compiled: bool = False,
    ) -> None:
        """Work done so far (absolute) and the facts to show; `rate` / `finish_t` replace the own estimate (a
        child's, read from its status file; `estimate=False`: only those). `force`: write a plain line now (e.g.
        after a test phase). `compiled`: the work since the last update paid a compile (not counted in the rate;
        the first update's always is)."""
        now = time.time()
        self.rate.add(done, now, skip=True if compiled else None)
        self.done, self.parts = done, list(parts)
        self.per_s = rate if rate is not None or not estimate else self.rate.per_s()
        self.finish = finish_t if finish_t is not None or not estimate else self.rate.finish_t(self.total)
        if self.finish is not None and done >= self.total:
            self.finish = None
        if self.bar is not None:
            self.bar.n = done
            self.bar.set_postfix_str(" | ".join(self._shown(now)), refresh=False)
            self.bar.refresh()
        elif self.mode == "lines" and (force or self.last_line == 0.0 or now - self.last_line >= self.interval_s):
            self._line(now)
        self._write_status(closed=False)

    def note(self, parts: Sequence[str]) -> None:
        """Facts before any work is done (e.g. 'compiling'): shown at once, and the first update still writes its
        plain line."""
        self.parts = list(parts)
        if self.bar is not None:
            self.bar.set_postfix_str(" | ".join(self.parts))
        elif self.mode == "lines":
            self._line(time.time())
            self.last_line = 0.0
        self._write_status(closed=False)

    def freeze(self) -> None:
        """Stop a bar's clock (its work ended) while it keeps its row among others."""
        if self.bar is not None:
            self.frozen = True
            elapsed = self.bar.format_interval(self.bar.format_dict["elapsed"])
            self.bar.bar_format = BAR_FORMAT.replace("{elapsed}", elapsed)
            self.bar.refresh()

    def _shown(self, now: float) -> list[str]:
        return self.parts + timing_parts(self.per_s, self.unit, self.finish, now)

    def line(self, now: float | None = None) -> str:
        """The plain line of the current state."""
        now = time.time() if now is None else now
        pct = f" ({100 * self.done / self.total:.0f}%)" if self.total else ""
        head = f"[{time.strftime('%H:%M:%S', time.localtime(now))}] {self.desc}: {self.done}/{self.total} {self.unit}"
        return " | ".join([head + pct, *self._shown(now)])

    def _line(self, now: float) -> None:
        self.file.write(self.line(now) + "\n")
        self.file.flush()
        self.last_line, self.line_done = now, self.done

    def echo(self, msg: str, file: TextIO | None = None) -> None:
        """A message that must not break the bar (stdout by default)."""
        f = sys.stdout if file is None else file
        if self.bar is not None:
            self.bar.write(msg, file=f)
        else:
            print(msg, file=f, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self._stop.set()
            self.bar.close()
            self.bar = None
        elif self.mode == "lines" and self.line_done != self.done:
            self._line(time.time())  # the last state is always in the log
        self._write_status(closed=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _write_status(self, closed: bool) -> None:
        if self.status_path is None:
            return
        from cohac_jax.results import atomic_write_json

        rec = {"desc": self.desc, "done": self.done, "total": self.total, "unit": self.unit, "parts": self.parts}
        rec.update(rate=self.per_s, finish_t=self.finish, t=time.time(), closed=closed)
        try:
            atomic_write_json(self.status_path, rec)
        except OSError:
            pass  # the status file is for watchers only: never fail a run over it


STATUS_FILE = "status.json"  # what `experiment.loop.run` writes in its results directory (`status_path`)


def read_status(path: str) -> dict | None:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


@dataclass
class _Row:
    pattern: str
    since: float
    bar: Progress | None = None
    ended: bool = False


class Board:
    """One row per child process, each read from the status files its run writes: `watch(label, pattern)` (a glob
    of status files; the newest one shows: a child that trains several agents one after another), `refresh()` now
    and then, `done(label)` when the child ends. A row starts when its status file appears."""

    def __init__(self, enabled: bool = True, file: TextIO | None = None, interval_s: float = INTERVAL_S):
        self.enabled, self.file, self.interval_s = enabled, file, interval_s
        self.rows: dict[str, _Row] = {}

    def watch(self, label: str, pattern: str) -> None:
        self.rows[label] = _Row(pattern, time.time() - 1.0)  # status files older than the child: an earlier run's

    def refresh(self) -> None:
        for k, (label, row) in enumerate(self.rows.items()):
            if row.ended:
                continue
            paths = [p for p in glob.glob(row.pattern) if os.path.getmtime(p) >= row.since]
            st = read_status(max(paths, key=os.path.getmtime)) if paths else None
            if st is None:
                continue
            desc = st["desc"] if st["desc"].startswith(label) else f"{label}: {st['desc']}"
            if row.bar is None or row.bar.total != st["total"] or row.bar.desc != desc:
                if row.bar is not None:
                    row.bar.close()
                row.bar = Progress(
                    st["total"], desc, st["unit"], self.enabled, st["done"], self.file, self.interval_s, position=k
                )
            row.bar.update(st["done"], st["parts"], rate=st["rate"], finish_t=st["finish_t"])

    def echo(self, msg: str) -> None:
        """A message above the bars (stdout)."""
        bar = next((r.bar for r in self.rows.values() if r.bar is not None and r.bar.bar is not None), None)
        if bar is not None:
            bar.echo(msg)
        else:
            print(msg, flush=True)

    def done(self, label: str) -> None:
        """The child of `label` ended: its row shows its last state and stops."""
        self.refresh()
        row = self.rows[label]
        row.ended = True
        if row.bar is not None and row.bar.mode != "bar":
            row.bar.close()
        elif row.bar is not None:  # a bar keeps its row (positions stay) until `close`
            row.bar.freeze()

    def close(self) -> None:
        for row in self.rows.values():
            if row.bar is not None:
                row.bar.close()
