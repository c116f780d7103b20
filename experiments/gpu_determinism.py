"""Is a GPU training run reproducible from process to process? (docs/RESULTS.md: hac's and cohac's
GPU tables differed between calls while ddpg's, flat CoHAC's and the oracle's matched byte for byte.)

    python experiments/gpu_determinism.py --out DIR [--copies 2] [--episodes 100] [--flags=--xla_... ...]

For every XLA_FLAGS setting, `copies` fresh processes train the same short run side by side (`cohac train`, the
fig5_3 preset's agent at thesis size, no persistent compile cache, so each process compiles and autotunes on
its own while the others load the card, as the grid's programs do). Then every results table is hashed and
compared across the copies of a setting and across settings; DIR/determinism.json gets the hashes, the first
differing row of each differing table and the wall times. On an H200 (2026-12-16) it ran with `--flags=` (before the
package set `--xla_gpu_deterministic_ops=true` itself: XLA's defaults, copies differed) and with that flag
(identical); since then the package sets it (`cohac_jax.xla_flags`), so XLA's defaults need
`--flags=--xla_gpu_deterministic_ops=false`.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import hashlib
import json
import os
import subprocess
import sys
import time

TABLES = ("train.csv", "tests.csv", "windows.csv")


def _rows(path: str) -> list[list[str]]:
    if os.path.exists(path + ".gz"):
        path += ".gz"
    if not os.path.exists(path):
        return []
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return list(csv.reader(f))


def _digest(rows: list[list[str]]) -> str:
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def _first_difference(a: list[list[str]], b: list[list[str]]) -> dict | None:
    for i, (x, y) in enumerate(zip(a, b, strict=False)):  # unequal lengths: reported below
        if x != y:
            return {"row": i, "a": x, "b": y}
    return None if len(a) == len(b) else {"row": min(len(a), len(b)), "lengths": [len(a), len(b)]}


def _write(record: dict, out: str) -> None:
    tmp = os.path.join(out, "determinism.json.tmp")
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, os.path.join(out, "determinism.json"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", default="fig5_3")
    ap.add_argument("--agent", default="cohac")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--copies", type=int, default=2)
    ap.add_argument("--flags", action="append", default=None, help="one XLA_FLAGS setting per use ('' = none)")
    args = ap.parse_args()
    # XLA's default kernels must be asked for: importing cohac_jax adds --xla_gpu_deterministic_ops=true otherwise
    settings = args.flags or ["--xla_gpu_deterministic_ops=false", "--xla_gpu_deterministic_ops=true"]
    os.makedirs(args.out, exist_ok=True)
    record: dict = {"preset": args.preset, "agent": args.agent, "seeds": args.seeds, "episodes": args.episodes}
    record["settings"], refs = [], []
    for k, flags in enumerate(settings):
        procs, t0 = [], time.time()
        for c in range(args.copies):
            run_out = os.path.join(args.out, f"s{k}_c{c}")
            env = {**os.environ, "XLA_FLAGS": flags, "JAX_ENABLE_COMPILATION_CACHE": "false"}
            env.pop("JAX_COMPILATION_CACHE_DIR", None)
            cmd = [sys.executable, "-m", "cohac_jax.cli", "train", "--preset", args.preset, "--agent", args.agent]
            cmd += ["--seeds", str(args.seeds), "--episodes", str(args.episodes), "--out", run_out]
            cmd += ["--no-checkpoint", "--quiet"]
            log = open(os.path.join(args.out, f"s{k}_c{c}.log"), "w")
            procs.append((run_out, subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)))
        copies = []
        for run_out, p in procs:
            rc = p.wait()
            tables = {t: _rows(os.path.join(run_out, args.agent, t)) for t in TABLES}
            copies.append({"rc": rc, "tables": tables})
        wall = time.time() - t0
        ref = copies[0]["tables"]
        entry = {"xla_flags": flags, "wall_s": round(wall, 1), "rc": [c["rc"] for c in copies]}
        entry["digests"] = [{t: _digest(c["tables"][t]) for t in TABLES if c["tables"][t]} for c in copies]
        entry["identical"] = all(c["tables"] == ref for c in copies)
        entry["first_difference"] = {
            f"copy{i}": {t: _first_difference(ref[t], c["tables"][t]) for t in TABLES if ref[t] != c["tables"][t]}
            for i, c in enumerate(copies[1:], 1)
            if c["tables"] != ref
        }
        record["settings"].append(entry)
        refs.append(ref)
        record["settings_agree"] = all(r == refs[0] for r in refs)
        _write(record, args.out)  # after every setting: a call cut short keeps what it checked
        print(f"XLA_FLAGS={flags!r}: {args.copies} copies, identical={entry['identical']}, {wall:.0f} s", flush=True)
    print(json.dumps({k: v for k, v in record.items() if k != "settings"}), flush=True)


if __name__ == "__main__":
    main()
