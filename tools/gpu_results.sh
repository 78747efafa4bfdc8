#!/usr/bin/env bash
# The GPU results of docs/results.md (issue #5) and the training runs behind them, in two stages:
#
#   bash tools/gpu_results.sh train RUNS    # half_cheetah (50 skills) and ant (10 skills, x-y prior)
#   bash tools/gpu_results.sh uses RUNS     # best skill, fine-tune vs scratch, HRL vs flat SAC, imitation
#
# Every step prints its result line; JSON and curves land under RUNS. Budgets are environment
# variables so a CPU smoke run can shrink them (DEVICE=cpu HC_STEPS=2000 ...).
set -euo pipefail
stage=${1:?usage: gpu_results.sh train|uses RUNS}
RUNS=${2:-runs/gpu}
DEVICE=${DEVICE:-cuda}
HC_STEPS=${HC_STEPS:-80000000}      # env steps of the half_cheetah DIAYN run
ANT_STEPS=${ANT_STEPS:-30000000}    # env steps of the ant DIAYN run
WORLDS=${WORLDS:-4096}
FT_STEPS=${FT_STEPS:-10000000}      # fine-tune and from-scratch budget
HRL_WORLDS=${HRL_WORLDS:-1024}
HRL_ITERS=${HRL_ITERS:-16}          # HRL budget = HRL_ITERS x HRL_WORLDS x 1000 env steps
FLAT_STEPS=$((HRL_ITERS * HRL_WORLDS * ${EPISODE:-1000}))
EVAL_EPISODES=${EVAL_EPISODES:-4}
LOGS=${LOGS:-20}                    # evaluations per DIAYN run
BEST_STEPS=${BEST_STEPS:-1000}      # episode length of the best-skill ranking
dw() { python -m diayn_warp.cli "$@"; }
mkdir -p "$RUNS"

if [ "$stage" = train ]; then
  dw train --env half_cheetah --skills 50 --worlds "$WORLDS" --device "$DEVICE" --steps "$HC_STEPS" \
    --log-interval $((HC_STEPS / LOGS)) --no-save-buffer --eval-episodes-per-skill 1 --eval-steps 200 \
    --out "$RUNS" --run-name half_cheetah --no-progress --no-report
  dw export "$RUNS/half_cheetah" --out "$RUNS/half_cheetah.skills.zip"
  dw train --env ant --skills 10 --disc.input xy --worlds "$WORLDS" --device "$DEVICE" --steps "$ANT_STEPS" \
    --log-interval $((ANT_STEPS / LOGS)) --no-save-buffer --eval-episodes-per-skill 2 --eval-steps 300 \
    --out "$RUNS" --run-name ant_xy --no-progress --no-report
  dw export "$RUNS/ant_xy" --out "$RUNS/ant_xy.skills.zip"
elif [ "$stage" = uses ]; then
  HC="$RUNS/half_cheetah.skills.zip"
  ANT="$RUNS/ant_xy.skills.zip"
  dw best-skill "$HC" --task half_cheetah_v5 --episodes "$EVAL_EPISODES" --steps "$BEST_STEPS" --device "$DEVICE" --out "$RUNS/best_skill-half_cheetah_v5.json"
  for scratch in "" "--from-scratch"; do
    dw finetune "$HC" --task half_cheetah_v5 --steps "$FT_STEPS" --worlds "$WORLDS" --device "$DEVICE" \
      --eval-episodes "$EVAL_EPISODES" --out "$RUNS/finetune-half_cheetah_v5" $scratch
  done
  dw make-experts "$HC" --out "$RUNS/experts-half_cheetah" --episodes 3 --noise 0.3 --steps 200 --device "$DEVICE"
  dw imitate "$HC" --expert "$RUNS/experts-half_cheetah" --device "$DEVICE"
  for task_bundle in "cheetah_hurdle:$HC" "ant_navigation:$ANT"; do
    task=${task_bundle%%:*}; bundle=${task_bundle#*:}
    dw hrl "$bundle" --task "$task" --k 10 --worlds "$HRL_WORLDS" --iterations "$HRL_ITERS" --device "$DEVICE" \
      --out "$RUNS/hrl-$task"
    dw finetune "$bundle" --task "$task" --from-scratch --steps "$FLAT_STEPS" --worlds "$WORLDS" --device "$DEVICE" \
      --eval-episodes "$EVAL_EPISODES" --skill 0 --out "$RUNS/flat_sac-$task"
  done
else
  echo "gpu_results.sh: unknown stage '$stage' (train or uses)" >&2
  exit 2
fi
