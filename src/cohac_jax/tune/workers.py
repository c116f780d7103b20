"""Workers of a stored search (`cohac_jax.search`): who runs a trial, whether it is still alive, and sending
the trials of a worker that is gone back to the queue (or to FAIL). Identity and heartbeat are system attrs of
each trial."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Mapping
from typing import Any

import optuna
from optuna.trial import TrialState

# system attrs of a trial (not shown in trials_dataframe's user attrs)
WORKER, HEARTBEAT, _REQUEUES = "cohac:worker", "cohac:heartbeat", "cohac:requeues"


def _read(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def _proc_start(pid: int) -> tuple[str, str] | None:
    """(state, start time in clock ticks) of a Linux process, None if there is no such process."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    fields = stat[stat.rfind(")") + 2 :].split()  # the command name may hold spaces and parentheses
    return fields[0], fields[19]


def _host_key() -> str | None:
    """Processes with the same key see each other's pids (same host, boot and pid namespace); None off Linux."""
    boot = _read("/proc/sys/kernel/random/boot_id")
    try:
        ns = os.readlink("/proc/self/ns/pid")
    except OSError:
        ns = None
    return f"{socket.gethostname()}|{boot}|{ns}" if boot and ns else None


def this_worker() -> dict[str, Any]:
    p = _proc_start(os.getpid())
    return {"host": _host_key() or socket.gethostname(), "pid": os.getpid(), "start": p[1] if p else None}


def _dead(worker: Mapping[str, Any] | None, host: str | None) -> bool:
    """True only when the worker provably died: same host key and its process is gone, a zombie or reused."""
    if not worker or host is None or worker.get("host") != host or worker.get("start") is None:
        return False
    p = _proc_start(int(worker["pid"]))
    return p is None or p[0] in ("Z", "X") or p[1] != worker["start"]


def _last_alive(t: optuna.trial.FrozenTrial) -> float:
    hb = t.system_attrs.get(HEARTBEAT)
    if hb is not None:
        return float(hb)
    # no heartbeat yet: the worker asked it moments ago (or is not a cohac worker); datetime_start is local time
    return t.datetime_start.timestamp() if t.datetime_start else time.time()


def requeue_stale(study: optuna.Study, stale_after_s: float, max_requeues: int = 2) -> list[int]:
    """Send RUNNING trials whose worker is gone back to WAITING (same params, rerun by the next ask), or to
    FAIL once they were interrupted `max_requeues` times. Returns the numbers of the trials it changed."""
    storage, host, now, changed = study._storage, _host_key(), time.time(), []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not (_dead(t.system_attrs.get(WORKER), host) or now - _last_alive(t) > stale_after_s):
            continue
        # look again just before acting: another worker may have requeued it and a third taken it since
        fresh = storage.get_trial(t._trial_id)
        if fresh.state != TrialState.RUNNING or fresh.datetime_start != t.datetime_start:
            continue
        try:
            n = int(t.system_attrs.get(_REQUEUES, 0)) + 1
            if n > max_requeues:
                storage.set_trial_user_attr(t._trial_id, "fail_reason", f"its worker stopped {n} times")
                storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
            else:
                give_back(storage, t._trial_id, requeues=n)
            changed.append(t.number)
        except optuna.exceptions.UpdateFinishedTrialError:
            pass  # its worker told it after all
    return changed


def give_back(storage: Any, trial_id: int, requeues: int | None = None) -> None:
    """RUNNING -> WAITING. Worker and heartbeat are cleared first so that nobody takes the trial for stale
    between a later ask and its new worker's first heartbeat."""
    storage.set_trial_system_attr(trial_id, WORKER, None)
    storage.set_trial_system_attr(trial_id, HEARTBEAT, None)
    if requeues is not None:
        storage.set_trial_system_attr(trial_id, _REQUEUES, requeues)
    storage.set_trial_state_values(trial_id, TrialState.WAITING)


class Heartbeat:
    """A daemon thread stamping the batch's trials every `every` seconds (the compiled program releases the
    GIL, so it keeps beating while XLA runs)."""

    def __init__(self, storage: Any, trial_ids: list[int], every: float):
        self.storage, self.ids, self.every = storage, trial_ids, every
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="cohac-search-heartbeat")

    def beat(self) -> None:
        for tid in self.ids:
            try:
                self.storage.set_trial_system_attr(tid, HEARTBEAT, time.time())
            except Exception:  # a finished trial or a storage hiccup: the next beat tries again
                pass

    def _run(self) -> None:
        while not self.stop.wait(self.every):
            self.beat()

    def __enter__(self) -> Heartbeat:
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join()
