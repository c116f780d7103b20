#!/bin/bash
# `make run`'s CPU cost end to end with a cold compilation cache, for each git revision given, one after the other in
# this one job (so that the revisions share the machine's load as far as a sequence can):
#
#   nohup nice -n 10 bash experiments/make_run_cost.sh OUTDIR REV... > OUTDIR.log 2>&1 &
#
# Per revision: `git archive` of its src (and experiments/presets, where the presets lived before they became package
# data) into OUTDIR/<rev>, then `python -m cohac_jax.cli run
# --no-progress` with that tree on PYTHONPATH and an empty JAX_COMPILATION_CACHE_DIR, under /usr/bin/time: the user
# and system CPU seconds of the whole process tree (the three agents' processes) and the wall time, as one line
# "<rev> TIME user U sys S wall W" in OUTDIR/<rev>/run.log and in the log. PYTHON (default: .venv/bin/python).
set -u
out=$1; shift
cd "$(dirname "$0")/.."
py=${PYTHON:-$PWD/.venv/bin/python}
for rev in "$@"; do
  d=$out/$rev; rm -rf "$d"; mkdir -p "$d"
  paths=src; git cat-file -e "$rev:experiments/presets" 2>/dev/null && paths="src experiments/presets"
  git archive "$rev" $paths | tar -x -C "$d"
  echo "== $rev start $(date -u +%T) load $(cut -d' ' -f1 /proc/loadavg)"
  PYTHONPATH=$PWD/$d/src JAX_COMPILATION_CACHE_DIR=$(mktemp -d) /usr/bin/time -f "$rev TIME user %U sys %S wall %e" \
    "$py" -m cohac_jax.cli run --out "$d/out" --no-progress > "$d/run.log" 2>&1
  echo "rc $?"; grep "TIME" "$d/run.log"
  echo "== $rev end $(date -u +%T) load $(cut -d' ' -f1 /proc/loadavg)"
done
