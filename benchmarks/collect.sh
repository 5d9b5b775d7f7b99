#!/usr/bin/env bash
# Collect what a background benchmarks/large_batch.sh (or concurrent_runs.sh, study_setup.sh) has written so far, for
# a device call: until its processes end or SECONDS pass, copy OUTDIR's logs and gpu.csv and every run's metrics.csv
# (as <run>.csv) to DEST ($OUT on the device machine) every EVERY seconds (default 60) and once at the end, then
# print each log's last lines. Copying as it goes means a call cut short by its time limit (the call's own, or less
# where the session's device time runs out) still returns the latest copies: what was under $OUT comes back.
#
#   setsid nohup bash benchmarks/large_batch.sh /tmp/lb 900 flowrl > /tmp/lb.log 2>&1 < /dev/null &   # first call
#   bash benchmarks/collect.sh /tmp/lb "$OUT" 560 [EVERY]                                               # each call
set -u
src=$1; dest=$2; seconds=$3; every=${4:-60}
copy() {
  cp "$src"/*.log "$src"/gpu.csv "$dest"/ 2>/dev/null
  for csv in runs/*/metrics.csv; do
    [ -f "$csv" ] && cp "$csv" "$dest/$(basename "$(dirname "$csv")").csv"
  done
}
end=$((SECONDS + seconds)); next=$((SECONDS + every))
while [ $SECONDS -lt "$end" ] && pgrep -f concurrent_runs.sh > /dev/null; do
  sleep $((every < 5 ? every : 5))
  [ $SECONDS -ge "$next" ] && { copy; next=$((SECONDS + every)); }
done
copy
for log in "$src"/*.log; do echo "== $log"; tail -4 "$log"; done
pgrep -f concurrent_runs.sh > /dev/null && echo "still running" || echo "finished"
