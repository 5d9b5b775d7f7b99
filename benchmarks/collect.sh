#!/usr/bin/env bash
# Collect what a background benchmarks/large_batch.sh (or concurrent_runs.sh) has written so far, for a device call:
# wait until its processes end or SECONDS pass, then copy OUTDIR's logs and gpu.csv and every run's metrics.csv
# (as <run>.csv) to DEST ($OUT on the device machine), and print each log's last lines.
#
#   setsid nohup bash benchmarks/large_batch.sh /tmp/lb 900 flowrl > /tmp/lb.log 2>&1 < /dev/null &   # first call
#   bash benchmarks/collect.sh /tmp/lb "$OUT" 560                                                       # each call
set -u
src=$1; dest=$2; seconds=$3
end=$((SECONDS + seconds))
while [ $SECONDS -lt "$end" ] && pgrep -f concurrent_runs.sh > /dev/null; do sleep 5; done
cp "$src"/*.log "$src"/gpu.csv "$dest"/ 2>/dev/null
for csv in runs/*/metrics.csv; do
  [ -f "$csv" ] && cp "$csv" "$dest/$(basename "$(dirname "$csv")").csv"
done
for log in "$src"/*.log; do echo "== $log"; tail -4 "$log"; done
pgrep -f concurrent_runs.sh > /dev/null && echo "still running" || echo "finished"
