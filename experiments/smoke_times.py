"""Time every `-smoke` (and `-tiny`) preset as a user trains it, `cohac train --preset NAME`, from a cold compile
cache.

    python experiments/smoke_times.py --json docs/results/smoke_presets.json [--limit-s 360] [--only fig5_3-smoke,...]

One preset at a time, each in a fresh process with an empty JAX compilation cache (compiles count, as on a new
machine), every agent of the preset. A run still going after `--limit-s` is stopped and recorded as over the
limit. Each record: preset, wall_s (None when stopped), cpu_s (the child's user + system time), status, the
load average at start and end, the CPU model and core count, the date. tests/test_presets.py reads the JSON: a
preset named `-smoke` must have trained within 180 s.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:
        model = platform.processor()
    return f"{model or 'unknown CPU'}, {os.cpu_count()} cores"


def _load() -> float:
    return float(open("/proc/loadavg").read().split()[0])


def smoke_names() -> list[str]:
    out = subprocess.run([sys.executable, "-m", "cohac_jax.cli", "presets"], capture_output=True, text=True, check=True)
    names = [ln.split()[0] for ln in out.stdout.splitlines() if ln.split()]
    return [n for n in names if n.endswith(("-smoke", "-tiny"))]


def time_preset(name: str, limit_s: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": os.path.join(tmp, "cache")}
        cmd = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", name, "--out", os.path.join(tmp, "run")]
        load0, t0 = _load(), time.time()
        err = open(os.path.join(tmp, "stderr"), "w+")  # a file, not a pipe: a full pipe would block the child
        p = subprocess.Popen([*cmd, "--no-progress"], env=env, stdout=subprocess.DEVNULL, stderr=err)
        status, deadline = "ok", t0 + limit_s
        while True:  # wait4 reaps the child with its own CPU time
            pid, wstatus, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.time() > deadline:
                p.kill()
                _, wstatus, ru = os.wait4(p.pid, 0)
                status = "stopped"
                break
            time.sleep(0.5)
        wall = time.time() - t0
        if status == "ok" and os.waitstatus_to_exitcode(wstatus) != 0:
            err.seek(0)
            status = f"failed: {err.read()[-300:]}"
        return {
            "preset": name,
            "wall_s": round(wall, 1) if status == "ok" else None,
            "ran_s": round(wall, 1),
            "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
            "status": status,
            "load_start": load0,
            "load_end": _load(),
        }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", required=True)
    ap.add_argument("--limit-s", type=float, default=360.0)
    ap.add_argument("--only", default="")
    a = ap.parse_args()
    names = [n for n in a.only.split(",") if n] or smoke_names()
    today = datetime.date.today().isoformat()
    rec = {"date": today, "cpu": _cpu(), "command": " ".join(sys.argv), "presets": []}
    if os.path.exists(a.json):  # runs already timed stay (one preset at a time: resumable), and so does the header
        old = json.load(open(a.json))
        rec = {**old, "presets": [r for r in old.get("presets", []) if r["preset"] not in names]}
        rec["note"] = f"{old['note']} " if old.get("note") else ""
        rec["note"] += f"{', '.join(names)} timed {today} on {_cpu()} ({' '.join(sys.argv[1:])})."
    for name in names:
        r = {**time_preset(name, a.limit_s), "date": today}
        print(json.dumps(r), flush=True)
        rec["presets"].append(r)
        tmp = a.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(rec, f, indent=1)
        os.replace(tmp, a.json)


if __name__ == "__main__":
    main()
