#!/usr/bin/env bash
# Run several training scripts at once on one GPU, each under a wall-clock limit, and collect their logs,
# metrics.csv files and the GPU's memory use. Used for the learning curves in docs/BENCHMARKS.md.
#
#   bash benchmarks/concurrent_runs.sh SECONDS OUTDIR "flowrl.py --seed 1 ..." "snqf.py --seed 1 ..."
#
# Each script's log (MJX/Warp chatter filtered out) goes to OUTDIR/<script>.log and its metrics to
# OUTDIR/<script>.csv; OUTDIR/gpu.csv samples nvidia-smi every 5 s. SPS of runs that share a GPU is
# the throughput of each under contention, not of a run alone.
set -u
limit=$1; out=$2; shift 2
mkdir -p "$out"
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU's memory
(while true; do nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv,noheader >> "$out/gpu.csv"; sleep 5; done) &
smi=$!
pids=()
for spec in "$@"; do
  script=${spec%% *}; name=${script%.py}
  (timeout "$limit" python3 -u $spec 2>&1 | grep --line-buffered -v "iterations limit\|warn_overflow\|^Module\|UserWarning\|warnings.warn" > "$out/$name.log") &
  pids+=($!)
done
wait "${pids[@]}"
kill $smi
for spec in "$@"; do
  script=${spec%% *}; name=${script%.py}
  csv=$(ls -t runs/${name}__*/metrics.csv 2>/dev/null | head -1)
  [ -n "$csv" ] && cp "$csv" "$out/$name.csv"
  echo "== $name: $(grep -c . "$out/$name.log") log lines; last:"; tail -3 "$out/$name.log"
done
