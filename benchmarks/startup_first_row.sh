#!/usr/bin/env bash
# Issue 42's goal measurement: SCRIPT at its defaults (plus FLAGS) until its first logged row, then stopped; twice,
# jax's persistent compile cache cold for this configuration, then warm. Unlike benchmarks/startup_split.sh, whose
# single chunk ends the run and so evaluates before its row, this is the start a user meets: the first evaluation
# comes at --eval-every, after the first row. Logs: OUTDIR/<script>_<impl>_first_row_{cold,warm}.log.
#
#   bash benchmarks/startup_first_row.sh OUTDIR SCRIPT IMPL [FLAGS...]   # e.g. /tmp/su flowrl.py jax --no-save-buffer
set -u
out=$1; script=$2; impl=$3; shift 3
mkdir -p "$out"
for cache in cold warm; do
  log="$out/$(basename "$script" .py)_${impl}_first_row_$cache.log"
  python3 -u "$script" --impl "$impl" "$@" --exp-name "su_first_row_$cache" > "$log" 2>&1 &
  pid=$!
  while kill -0 $pid 2> /dev/null && ! grep -q "^start-up compiles:" "$log"; do sleep 1; done
  kill $pid 2> /dev/null; wait $pid 2> /dev/null
  grep "^start-up" "$log"
done
