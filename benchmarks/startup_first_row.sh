#!/usr/bin/env bash
# Issue 42's goal measurement: SCRIPT at its defaults (plus FLAGS) until its first logged row, then stopped; twice,
# jax's persistent compile cache cold for this configuration, then warm. At the defaults this is the start a user
# meets: the first evaluation comes at --eval-every, after the first row. Logs:
# OUTDIR/<script>_<impl>_first_row_{cold,warm}.log (docs/BENCHMARKS.md 4.24).
#
#   bash benchmarks/startup_first_row.sh OUTDIR SCRIPT IMPL [FLAGS...]   # e.g. /tmp/su flowrl.py jax --no-save-buffer
#   # 4.22's one-chunk configuration, whose only chunk ends the run and so evaluates before its row:
#   bash benchmarks/startup_first_row.sh OUTDIR flowrl.py warp --num-envs 1024 --total-timesteps 32768 \
#     --eval-every 32768 --checkpoint-every 32768 --learning-starts 16384 --no-save-buffer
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
