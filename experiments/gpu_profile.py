"""Where a GPU training step's time goes, in one process meant for one GPU call.

    python experiments/gpu_profile.py --out DIR [--quick] [--floor PATH_TO_step-floor-probe.py]

Items, each written to DIR as it finishes (a killed call keeps what it measured):
  hlo.json        op counts of the optimized HLO of one training chunk, per while-loop body
                  (`bench.training.hlo_stats`: what becomes kernels on a GPU)
  trace.json.gz   a perfetto trace of one steady-state training chunk of one run (`jax.profiler`)
  precision.json  the 64-run thesis workload's chunk under each `JAX_DEFAULT_MATMUL_PRECISION`, one
                  process each, as ratios to the default
  floor.txt       the output of the shared step-floor probe, when its path is given
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import time

CHILD = """
import json, sys
from cohac_jax.bench import training as B
r = B.bench_training(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), update_share=False)
print("RECORD " + json.dumps(r))
"""


def _write(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def hlo_item(out: str, runs: int, episodes: int) -> None:
    from cohac_jax.bench import training as B

    t = time.time()
    stats = B.hlo_stats(B.workload_config("thesis-pendulum", runs, episodes))
    stats["wall_s"] = round(time.time() - t, 1)
    _write(os.path.join(out, "hlo.json"), stats)
    print("hlo", json.dumps(stats["summary"]), flush=True)


def trace_item(out: str, episodes: int) -> None:
    import jax
    import jax.numpy as jnp

    from cohac_jax.bench import training as B
    from cohac_jax.experiment import programs as protocol

    cfg = B.workload_config("thesis-pendulum", 1, episodes)
    agent = protocol.build_agent(cfg)
    modes = jnp.asarray(protocol.training_modes(cfg))
    state = protocol.init_state(agent, cfg)
    fn = protocol.train_chunk.lower(agent, cfg.env.modes, 1, state, modes).compile()
    state, m = fn(state, modes)
    jax.block_until_ready(m)
    logdir = os.path.join("/tmp", "cohac_trace")
    shutil.rmtree(logdir, ignore_errors=True)
    t = time.time()
    with jax.profiler.trace(logdir, create_perfetto_trace=True):
        state, m = fn(state, modes)
        jax.block_until_ready(m)
    secs = time.time() - t
    steps = int(m["length"].sum())
    found = glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True)
    summary = summarize_trace(found[0], steps) if found else {}
    if found and os.path.getsize(found[0]) < 15 * 2**20:  # the device returns files of at most 16 MiB
        shutil.copy(found[0], os.path.join(out, "trace.json.gz"))
    _write(os.path.join(out, "trace_summary.json"), {"steps": steps, "traced_wall_s": secs, "found": found, **summary})
    print(f"trace: {steps} steps in {secs:.2f} s traced; file {'kept' if found else 'missing'}", flush=True)


def summarize_trace(path: str, steps: int) -> dict:
    """Events of a perfetto trace grouped by (process, name): count, total and per-step microseconds."""
    import collections
    import gzip

    d = json.load(gzip.open(path))
    ev = d["traceEvents"] if isinstance(d, dict) else d
    names = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    count: collections.Counter = collections.Counter()
    dur: collections.Counter = collections.Counter()
    per_proc: collections.Counter = collections.Counter()
    for e in ev:
        if e.get("ph") == "X":
            k = (str(names.get(e["pid"], e["pid"])), e["name"][:80])
            count[k] += 1
            dur[k] += e.get("dur", 0)
            per_proc[k[0]] += 1
    top = [
        {"proc": k[0], "name": k[1], "count": n, "total_us": dur[k], "per_step": n / max(steps, 1)}
        for k, n in count.most_common(80)
    ]
    return {
        "events_per_step_by_process": {p: n / max(steps, 1) for p, n in per_proc.items()},
        "top": top,
        "by_time": [{"proc": k[0], "name": k[1], "count": count[k], "total_us": t} for k, t in dur.most_common(40)],
    }


def precision_item(out: str, runs: int, episodes: int) -> None:
    recs = []
    for prec in ("", "highest", "tensorfloat32", "bfloat16"):
        env = dict(os.environ)
        env.pop("JAX_DEFAULT_MATMUL_PRECISION", None)
        if prec:
            env["JAX_DEFAULT_MATMUL_PRECISION"] = prec
        t = time.time()
        p = subprocess.run(
            [sys.executable, "-c", CHILD, "thesis-pendulum", str(runs), str(episodes)],
            env=env,
            capture_output=True,
            text=True,
        )
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RECORD ")]
        rec = json.loads(lines[-1][7:]) if lines else {"error": p.stderr[-2000:]}
        rec["precision"] = prec or "default"
        rec["process_s"] = round(time.time() - t, 1)
        recs.append(rec)
        base = recs[0].get("wall_s")
        for r in recs:
            if base and r.get("wall_s"):
                r["wall_vs_default"] = r["wall_s"] / base
        _write(os.path.join(out, "precision.json"), recs)
        print("precision", rec["precision"], rec.get("wall_s"), rec.get("steps_per_s_per_run"), flush=True)


def share_item(out: str, plan: list[tuple[int, int]], episodes: int) -> None:
    """Several processes on one device (as a grid would run): P processes of R runs each, started together."""
    recs = []
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
    for runs, procs in plan:
        t = time.time()
        ps = [
            subprocess.Popen(
                [sys.executable, "-c", CHILD, "thesis-pendulum", str(runs), str(episodes)],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for _ in range(procs)
        ]
        outs = [p.communicate() for p in ps]
        got = [json.loads(ln[7:]) for o, _ in outs for ln in o.splitlines() if ln.startswith("RECORD ")]
        rec = {
            "runs": runs,
            "procs": procs,
            "wall_s_each": [r["wall_s"] for r in got],
            "steps_per_s_per_run_each": [r["steps_per_s_per_run"] for r in got],
            "process_s": round(time.time() - t, 1),
            "errors": [e[-1500:] for o, e in outs if "RECORD " not in o],
        }
        recs.append(rec)
        _write(os.path.join(out, "share.json"), recs)
        print("share", json.dumps({k: v for k, v in rec.items() if k != "errors"}), flush=True)


def floor_item(out: str, probe: str, runs: str) -> None:
    p = subprocess.run([sys.executable, probe, "128", runs], capture_output=True, text=True)
    with open(os.path.join(out, "floor.txt"), "w") as f:
        f.write(p.stdout + "\n--- stderr tail ---\n" + p.stderr[-3000:])
    print(p.stdout, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="CPU sizes (a check of the script)")
    ap.add_argument("--floor", default=None, help="path of the shared step-floor probe")
    ap.add_argument("--items", default="hlo,trace,precision,share,floor")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    q = args.quick
    items = args.items.split(",")
    for item in items:
        t = time.time()
        try:
            if item == "hlo":
                hlo_item(args.out, 1, 2 if q else 3)
            elif item == "trace":
                trace_item(args.out, 1)
            elif item == "precision":
                precision_item(args.out, 2 if q else 64, 1 if q else 3)
            elif item == "share":
                share_item(args.out, [(1, 1), (1, 4), (64, 1), (64, 2)] if not q else [(1, 1), (1, 2)], 1 if q else 3)
            elif item == "floor" and args.floor:
                floor_item(args.out, args.floor, "1,4" if q else "1,64")
        except Exception as e:  # keep going: one broken item must not cost the call's others
            print(f"{item} FAILED: {type(e).__name__}: {e}", flush=True)
        print(f"[{item} {time.time() - t:.0f} s]", flush=True)


if __name__ == "__main__":
    main()
