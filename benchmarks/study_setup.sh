#!/usr/bin/env bash
# The source study's setup on one GPU, as the anchor the fast configurations are compared with per env step
# (docs/BENCHMARKS.md): FlowRL exactly as the README's "# the study's setup" command (one env, one update of batch
# 256 per env step), the same at 16 envs and 16 updates per batched step (the study's update-to-data ratio,
# collected in parallel), and SAC's study setup (batch 64, its own MLPs) at 16 x 16; SEEDS seeds in one process
# each, the three processes at once (benchmarks/concurrent_runs.sh), each stopped cleanly by --time-limit and
# continued by a second call:
#
#   bash benchmarks/study_setup.sh OUTDIR SECONDS [SEEDS] [resume]
#   RUNS="study_flowrl_16env study_sac_16env" bash benchmarks/study_setup.sh ...   # only these runs (--exp-name)
#   EXTRA="--no-save-buffer" bash benchmarks/study_setup.sh ...    # flags added to every run (last, so they win)
#
# The study's setup costs about one gradient update per env step, so 2M env steps take hours on any GPU; run
# it as far as a budget allows. A 500k buffer (the study's is 1M) keeps checkpoints with their buffer small and
# changes nothing before 500k env steps; --impl jax (no Warp needed: the updates dominate at 1 and 16 envs).
set -u
out=$1; seconds=$2; seeds=${3:-3}; resume=${4:-}
limit=$((seconds - 75))  # the last evaluation and checkpoint fit before concurrent_runs.sh's timeout
R="--no-obs-norm --batch-size 256 --updates-per-step 1 --num-envs 1 --steps-per-chunk 1000 --num-seeds $seeds --impl jax"
R="$R --eval-every 25000 --checkpoint-every 50000 --buffer-size 500000 --time-limit $limit"
F="--network plain --hidden 512 --cfm-reduction mean --cfm-target squashed --recent-fraction 0.2 --no-eval-deterministic"
S="--batch-size 64 --learning-starts 10000 --network mlp --hidden 256 --log-std-min -10 --log-std-clip --target-entropy -18.5"
P="--num-envs 16 --updates-per-step 16 --steps-per-chunk 64 --eval-every 25600 --checkpoint-every 51200"
from() {  # with "resume": --resume the newest checkpoint of run $1 (seed 1's; its siblings are found from it)
  [ "$resume" = resume ] || return 0
  c=$(ls -td runs/"$1"__1__*/checkpoint.safetensors 2>/dev/null | head -1)
  [ -n "$c" ] && echo "--resume $c"
}
X=${EXTRA:-}
specs=("flowrl.py --seed 1 $R $F $X --exp-name study_flowrl_1env $(from study_flowrl_1env)"
       "flowrl.py --seed 1 $R $F $P $X --exp-name study_flowrl_16env $(from study_flowrl_16env)"
       "sac.py --seed 1 $R $S $P $X --exp-name study_sac_16env $(from study_sac_16env)")
if [ -n "${RUNS:-}" ]; then  # keep the runs named in RUNS, in their order here
  kept=(); for spec in "${specs[@]}"; do
    name=${spec##*--exp-name }; name=${name%% *}
    [[ " $RUNS " == *" $name "* ]] && kept+=("$spec")
  done
  for name in $RUNS; do
    [[ " ${specs[*]} " == *"--exp-name $name "* ]] || { echo "study_setup.sh: no run named '$name'" >&2; exit 2; }
  done
  specs=("${kept[@]}")
fi
[ -n "${DRY_RUN:-}" ] && { printf "%s\n" "${specs[@]}"; exit 0; }  # the commands only (tests/test_reference_setup.py)
bash "$(dirname "$0")/concurrent_runs.sh" "$seconds" "$out" "${specs[@]}"
