#!/usr/bin/env bash
# Issue 42's start-up split (docs/BENCHMARKS.md 4.22, 4.24): run SCRIPT at its defaults for one logged chunk, twice,
# so the first run meets jax's persistent compile cache cold for this configuration and the second warm; each
# log ends with the script's own `start-up: first row after ...` line and the process's wall time.
#
#   bash benchmarks/startup_split.sh OUTDIR SCRIPT IMPL [EXTRA FLAGS...]    # e.g. OUTDIR flowrl.py jax
#
# One chunk of 50 batched steps of 1,024 envs is 51,200 env steps; the warm-up (16,384) ends inside it, so the
# off-policy scripts' first row includes their updates. Logs: OUTDIR/<script>_<impl>_{cold,warm}.log.
set -u
out=$1; script=$2; impl=$3; shift 3
name=$(basename "$script" .py)_$impl
C="--impl $impl --num-envs 1024 --total-timesteps 32768 --eval-every 32768 --checkpoint-every 32768"
[ "$name" = "${name#ppo}" ] && C="$C --learning-starts 16384 --no-save-buffer"
mkdir -p "$out"
for cache in cold warm; do
  log="$out/${name}_$cache.log"
  echo "started $(date +%s.%N)" > "$log"
  start=$(date +%s.%N)
  python3 -u "$script" $C "$@" --exp-name "su_${name}_$cache" 2>&1 \
    | grep --line-buffered -v "iterations limit\|warn_overflow\|^Module\|UserWarning\|warnings.warn" >> "$log"
  echo "wall $(python3 -c "import time; print(round(time.time() - $start, 1))") s" >> "$log"
done
grep -h "start-up:\|^wall" "$out/${name}"_*.log
