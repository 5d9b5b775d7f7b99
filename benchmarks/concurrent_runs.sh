#!/usr/bin/env bash
# Run several training commands at once on one GPU, each under a wall-clock limit, and collect their logs,
# every run's metrics.csv and the GPU's memory use. Used for the learning curves in docs/BENCHMARKS.md.
#
#   bash benchmarks/concurrent_runs.sh SECONDS OUTDIR "flowrl.py --seed 1 ..." "snqf.py --seed 1 ..."
#
# Command k's log (MJX/Warp chatter filtered out, first line "started <unix time>") goes to OUTDIR/<script>_<k>.log,
# so start-to-first-row times can be read against metrics.csv's wall_time; every runs/<run>/metrics.csv
# written during the call is copied to OUTDIR/<run>.csv; OUTDIR/gpu.csv samples nvidia-smi every 5 s. SPS of
# runs that share a GPU is the throughput of each under contention, not of a run alone. Pass each script
# --time-limit a little under SECONDS (the last evaluation and checkpoint take seconds to a minute at the
# defaults) so that it ends with both instead of being killed by `timeout`.
set -u
limit=$1; out=$2; shift 2
mkdir -p "$out"
stamp=$(mktemp); trap 'rm -f "$stamp"' EXIT
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU's memory
(while true; do nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv,noheader >> "$out/gpu.csv"; sleep 5; done) &
smi=$!
pids=(); names=()
for spec in "$@"; do
  script=${spec%% *}; name=${script%.py}_$((${#names[@]} + 1)); names+=("$name")
  (echo "started $(date +%s.%N)"; timeout "$limit" python3 -u $spec 2>&1 | grep --line-buffered -v "iterations limit\|warn_overflow\|^Module\|UserWarning\|warnings.warn") > "$out/$name.log" &
  pids+=($!)
done
wait "${pids[@]}"
kill $smi
for csv in $(find runs -name metrics.csv -newer "$stamp" 2>/dev/null); do
  cp "$csv" "$out/$(basename "$(dirname "$csv")").csv"
done
for i in "${!names[@]}"; do
  name=${names[$i]}; spec=${@:$((i + 1)):1}
  echo "== $name ($spec): $(grep -c . "$out/$name.log") log lines; last:"; tail -3 "$out/$name.log"
done
