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
#   SEEDS=3 bash benchmarks/large_batch.sh ...                   # seeds 1..SEEDS in each process (default 2)
#   bash benchmarks/large_batch.sh OUTDIR SECONDS "sac:u64 sac:lr1e3"   # SCRIPT:VARIANT, a variant's flags last
#   bash benchmarks/large_batch.sh OUTDIR SECONDS flowrl:u64+f32         # variants combined, flags in that order
#   DRY_RUN=1 bash benchmarks/large_batch.sh ...                 # print the commands, run nothing
#
# Variants (docs/BENCHMARKS.md 4.21's next step, at the same 256 sampled uses per transition): u64 makes 4x the
# gradient steps (64 updates of batch 4,096 per batched step; measured in 4.23), u128 8x (128 of 2,048), u32 2x
# (32 of 8,192), u256 16x (256 of 1,024), lr1e3 keeps the sampling and raises the learning rate to 1e-3. To separate
# what the study anchor (4.26: one update of batch 256 per env step, float32, 16 envs) gains over u64: f32 updates in
# float32 instead of bf16, e128 steps 128 envs instead of 1,024 (8 updates of 4,096 per batched step: u64's updates
# per env step, with the policy 8x fresher). Runs are named lb_<script>_<variant>[_<variant>...].
#
# Every process stops cleanly at --time-limit (SECONDS - 60, counted from its start) with its last evaluation and
# checkpoint, or at 2,048,000 env steps. Logs and CSVs land in OUTDIR (benchmarks/concurrent_runs.sh).
set -u
out=$1; seconds=$2; scripts=${3:-flowrl sac snqf}
limit=$((seconds - 60))
C="--seed 1 --num-seeds ${SEEDS:-2} --impl ${IMPL:-jax}"
C="$C --network plain --hidden 512 --recent-fraction 0.2 --no-obs-norm"
C="$C --num-envs 1024 --updates-per-step 16 --batch-size 16384 --compute-dtype bfloat16 --learning-starts 16384"
C="$C --total-timesteps 2048000 --eval-every 256000 --checkpoint-every 256000 --no-save-buffer --time-limit $limit"
FLOW="--cfm-reduction mean --cfm-target squashed --no-eval-deterministic"
declare -A extra=([flowrl]="$FLOW" [snqf]="$FLOW" [sac]="--init-alpha 0.01 --target-entropy -18.5")
declare -A variant=([u64]="--updates-per-step 64 --batch-size 4096" [u32]="--updates-per-step 32 --batch-size 8192"
                    [u128]="--updates-per-step 128 --batch-size 2048" [u256]="--updates-per-step 256 --batch-size 1024"
                    [lr1e3]="--learning-rate 1e-3" [f32]="--compute-dtype float32"
                    [e128]="--num-envs 128 --updates-per-step 8 --batch-size 4096")
specs=()
for entry in $scripts; do
  s=${entry%%:*}; vs=${entry#"$s"}; vs=${vs#:}; flags=""; name=lb_$s
  [ -n "${extra[$s]+x}" ] || { echo "large_batch.sh: unknown script '$s' (flowrl, sac, snqf)" >&2; exit 2; }
  for v in ${vs//+/ }; do
    [ -n "${variant[$v]+x}" ] || { echo "large_batch.sh: unknown variant '$v' (${!variant[*]})" >&2; exit 2; }
    flags="$flags${variant[$v]} "; name=${name}_$v
  done
  specs+=("$s.py $C ${extra[$s]} $flags--exp-name $name")
done
[ -n "${DRY_RUN:-}" ] && { printf "%s\n" "${specs[@]}"; exit 0; }  # the commands only (tests/test_reference_setup.py)
bash "$(dirname "$0")/concurrent_runs.sh" "$seconds" "$out" "${specs[@]}"
