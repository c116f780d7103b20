#!/usr/bin/env bash
# The ant's speed on one device: `cohac bench --workload ant` for the fast
# model at 1 run with 1, 16 and 64 episodes side by side, and the thesis model at 1 run (100-action episodes: a
# full one takes minutes there), each record into DIR/bench_<name>.json, then all of them into DIR/ant_speed.json
# ({name: {command, records}}, the layout of docs/results/ant_speed.json's "bench").
#   bash experiments/gpu_ant_bench.sh DIR [NAME...]     (NAMEs: only those rows, e.g. fast_e1 fast_e64)
# On the GPU machine it runs beside a grid (experiments/gpu_detached.sh's SIDE variable).
set -u
dir=${1:?DIR}; shift; mkdir -p "$dir"
only=" $* "
run() {
  local name=$1; shift
  [ "$only" = "  " ] || [[ "$only" == *" $name "* ]] || return 0
  echo "== $name: cohac bench --workload ant $*"
  python3 -m cohac_jax.cli.main bench --workload ant "$@" --no-progress --json "$dir/bench_$name.json" || echo "failed: $name"
}
run fast_e1 --physics fast --runs 1 --episodes 1
run fast_e16 --physics fast --runs 1 --episodes 16 --envs-per-run 16
run fast_e64 --physics fast --runs 1 --episodes 64 --envs-per-run 64
run thesis_e1_a100 --physics thesis --runs 1 --episodes 1 --max-actions 100
python3 - "$dir" <<'PY'
import glob, json, os, sys
d = sys.argv[1]
out = {}
for f in sorted(glob.glob(os.path.join(d, "bench_*.json"))):
    name = os.path.basename(f)[6:-5]
    with open(f) as fh:
        out[name] = {"records": json.load(fh)}
with open(os.path.join(d, "ant_speed.json"), "w") as fh:
    json.dump(out, fh, indent=1)
print("ant_speed.json:", ", ".join(out))
PY
