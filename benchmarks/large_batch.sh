#!/usr/bin/env bash
# Issue 20's large-batch run (docs/BENCHMARKS.md 4.15, 4.19): FlowRL, SAC and SNQF at once on one GPU, two seeds
# per process, each with the reference choices (plain LayerNorm MLPs of width 512, 20 % of every batch from the
# newest 2,048 transitions, no observation normalisation; FlowRL and SNQF: the mean CFM over action dimensions
# regressing the squashed action; SAC: alpha from 0.01 towards the target entropy -|A|/2 = -18.5) and the
# FastTD3-like sampling: 1,024 envs, 16 updates of batch 16,384 in bf16 per batched step, so each transition is
# sampled 256 times (the study's count) at 1/64 updates per new transition.
#
#   bash benchmarks/large_batch.sh OUTDIR SECONDS [SCRIPTS]     # SCRIPTS: default "flowrl sac snqf"
#   IMPL=warp bash benchmarks/large_batch.sh ...                 # MJX implementation: jax (default) or warp
#
# Every process stops cleanly at --time-limit (SECONDS - 60, counted from its start) with its last evaluation and
# checkpoint, or at 2,048,000 env steps. Logs and CSVs land in OUTDIR (benchmarks/concurrent_runs.sh).
set -u
out=$1; seconds=$2; scripts=${3:-flowrl sac snqf}
limit=$((seconds - 60))
C="--seed 1 --num-seeds 2 --impl ${IMPL:-jax} --network plain --hidden 512 --recent-fraction 0.2 --no-obs-norm"
C="$C --num-envs 1024 --updates-per-step 16 --batch-size 16384 --compute-dtype bfloat16 --learning-starts 16384"
C="$C --total-timesteps 2048000 --eval-every 256000 --checkpoint-every 256000 --no-save-buffer --time-limit $limit"
FLOW="--cfm-reduction mean --cfm-target squashed --no-eval-deterministic"
declare -A extra=([flowrl]="$FLOW" [snqf]="$FLOW" [sac]="--init-alpha 0.01 --target-entropy -18.5")
specs=()
for s in $scripts; do specs+=("$s.py $C ${extra[$s]} --exp-name lb_$s"); done
bash "$(dirname "$0")/concurrent_runs.sh" "$seconds" "$out" "${specs[@]}"
