#!/usr/bin/env bash
# The GPU results of docs/results.md (issue #5) and the training runs behind them, in two stages:
#
#   bash tools/gpu_results.sh train RUNS    # half_cheetah (50 skills) and ant (10 skills, x-y prior)
#   bash tools/gpu_results.sh uses RUNS     # best skill, fine-tune vs scratch, HRL vs flat SAC, imitation
#
# (train-hc, train-ant, uses-hc and uses-ant run one half of a stage.) Two more stages hold the
# speed measurements of docs/benchmarks.md (issue #7):
#
#   bash tools/gpu_results.sh check RUNS    # captured vs eager collection and update; check_update's 16
#                                           # modes; compute-sanitizer racecheck and synccheck
#   bash tools/gpu_results.sh bench RUNS    # bench_train: half_cheetah, ant, humanoid
#   bash tools/gpu_results.sh profile RUNS  # profile_update / profile_collection: kernels and busy time of one
#                                           # update and of one collection step
#
# With COLLECT=DIR every small result file (json, jsonl, txt, .skills.zip, .onnx) is also copied
# into DIR after each step, flattened to one level (a/b.json -> a__b.json), for machines that
# hand back only a shallow output folder.
#
# Every step prints its result line; JSON and curves land under RUNS. Budgets are environment
# variables so a CPU smoke run can shrink them (DEVICE=cpu HC_STEPS=2000 ...).
set -euo pipefail
STAGES="train, uses, train-hc, train-ant, uses-hc, uses-ant, check, bench or profile"
[ $# -ge 1 ] || { echo "usage: gpu_results.sh STAGE [RUNS] (STAGE: $STAGES)" >&2; exit 2; }
stage=$1
case "$stage" in train|uses|train-hc|train-ant|uses-hc|uses-ant|check|bench|profile) ;; *)
  echo "gpu_results.sh: unknown stage '$stage' ($STAGES)" >&2
  exit 2;;
esac
RUNS=${2:-runs/gpu}
DEVICE=${DEVICE:-cuda}
HC_STEPS=${HC_STEPS:-80000000}      # env steps of the half_cheetah DIAYN run
ANT_STEPS=${ANT_STEPS:-30000000}    # env steps of the ant DIAYN run
# Ant learns from updates, not env steps: at 4096 worlds and one update per collected batch it
# got 7.8 k updates in 146 s and no skills (docs/results.md), so it runs fewer worlds, more updates.
# With the paper's fixed alpha 0.1 its policy stayed near the largest entropy and the ant in place
# (87.7 k updates); a tuned alpha (it settles near 0.03) let the skills walk apart.
ANT_WORLDS=${ANT_WORLDS:-1024}
ANT_UPDATES=${ANT_UPDATES:-8}       # updates per collected batch
read -r -a ANT_FLAGS <<< "${ANT_FLAGS---sac.autotune-alpha}"  # ANT_FLAGS= for none
WORLDS=${WORLDS:-4096}
FT_STEPS=${FT_STEPS:-10000000}      # fine-tune and from-scratch budget
HRL_WORLDS=${HRL_WORLDS:-1024}
HRL_ITERS=${HRL_ITERS:-16}          # HRL budget = HRL_ITERS x HRL_WORLDS x 1000 env steps
FLAT_STEPS=$((HRL_ITERS * HRL_WORLDS * ${EPISODE:-1000}))
EVAL_EPISODES=${EVAL_EPISODES:-4}
LOGS=${LOGS:-20}                    # evaluations per DIAYN run
BEST_STEPS=${BEST_STEPS:-1000}      # episode length of the best-skill ranking
HC_TIMEOUT=${HC_TIMEOUT:-0}        # seconds (train --time-limit); 0 = none. The run stops with a checkpoint
ANT_TIMEOUT=${ANT_TIMEOUT:-0}
HRL_TIMEOUT=${HRL_TIMEOUT:-0}      # seconds; on expiry hrl gets SIGINT: it evaluates and saves what it learnt
FLAT_TIMEOUT=${FLAT_TIMEOUT:-0}    # seconds for the flat SAC baseline; on expiry it evaluates and stops
for limit in HC_TIMEOUT ANT_TIMEOUT HRL_TIMEOUT FLAT_TIMEOUT; do
  [[ ${!limit} =~ ^[0-9]+$ ]] || { echo "gpu_results.sh: $limit must be whole seconds (got '${!limit}')" >&2; exit 2; }
done
# Extra train flags for both runs, split on spaces: TRAIN_FLAGS="--compile-update --bf16" gives the
# fastest captured update measured (1363/s at batch 8192 on an H100 against 648/s, docs/benchmarks.md).
read -r -a TRAIN_FLAGS <<< "${TRAIN_FLAGS:-}"
dw() { python -m diayn_warp.cli "$@"; }
# Run for at most $1 seconds (0: no limit); SIGINT makes hrl save what it learnt and stop.
# --foreground: the signal goes to the command alone, once (without it GNU timeout also signals
# its process group, which the command's handler could take for a second Ctrl-C);
# --preserve-status: a graceful stop exits 0, a command that died of the signal fails the step;
# -k: SIGKILL two minutes later if it is stuck in native code.
limited() { local t=$1; shift; if [ "$t" -gt 0 ]; then timeout --foreground --preserve-status -k 120 -s INT "$t" "$@"; else "$@"; fi; }
# train's own clock: SIGINT from `timeout` lost the final checkpoint of two ant runs on the GPU
# machine (not reproduced on the CPU; the double signal above is a likely cause), and
# --time-limit does not depend on a signal.
time_limit() { if [ "$1" -gt 0 ]; then echo "--time-limit $1"; fi; }
mkdir -p "$RUNS"
collect() {
  [ -n "${COLLECT:-}" ] || return 0
  mkdir -p "$COLLECT"
  (cd "$RUNS" && find . -type f \( -name '*.json' -o -name '*.jsonl' -o -name '*.txt' -o -name '*.skills.zip' -o -name '*.onnx' \) \
    -not -path '*/checkpoints/*' -not -path '*/tensorboard/*' -not -path '*/library.skills/*' | while read -r f; do
      f=${f#./}; cp "$f" "$COLLECT/${f//\//__}"; done)
}
trap collect EXIT

if [ "$stage" = check ]; then
  # Both checks run even if the first reports a mismatch; the stage fails if either did.
  check=0
  python tools/check_train_graphs.py --env half_cheetah --worlds 1024 --device "$DEVICE" | tee "$RUNS/check_train_graphs.txt" || check=1
  python tools/check_train_graphs.py --env half_cheetah --worlds 1024 --device "$DEVICE" --compile | tee "$RUNS/check_train_graphs-compiled.txt" || check=1
  # The update in all 16 modes against eager single-stream recomputations, weights and metrics.
  python tools/check_update.py --device "$DEVICE" | tee "$RUNS/check_update.txt" || check=1
  # The fast path under the sanitizer's race and sync checks (small: every access is instrumented).
  if command -v compute-sanitizer >/dev/null; then
    small=(python tools/check_update.py --device "$DEVICE" --batch 1024 --updates 2 --modes bf16-compiled-cublaslt-simultaneous
           fp32-eager-cublas-sequential)
    # Once without the sanitizer: the compiled stages then load from inductor's on-disk cache instead
    # of compiling and benchmarking Triton configs under it (racecheck of a cold compile ran past 470 s).
    "${small[@]}" > "$RUNS/sanitizer-warmup.txt" 2>&1 || check=1
    for tool in racecheck synccheck; do
      compute-sanitizer --tool $tool --error-exitcode 3 "${small[@]}" 2>&1 | tail -n 4 | tee "$RUNS/sanitizer-$tool.txt" || check=1
    done
  fi
  [ "$check" = 0 ] || { echo "gpu_results.sh check: captured and eager differ (see above)" >&2; exit 1; }
fi
if [ "$stage" = bench ]; then
  python tools/bench_train.py --env half_cheetah --worlds 16384 --device "$DEVICE" --compile --cublaslt --out "$RUNS/bench_train.jsonl" | tee "$RUNS/bench_half_cheetah.txt"
  python tools/bench_train.py --env half_cheetah --worlds 4096 --device "$DEVICE" --out "$RUNS/bench_train.jsonl" | tee -a "$RUNS/bench_half_cheetah.txt"
  collect
  for env in ant humanoid; do
    python tools/bench_train.py --env $env --worlds 4096 16384 --device "$DEVICE" --no-updates --out "$RUNS/bench_train.jsonl" | tee "$RUNS/bench_$env.txt"
    collect
  done
fi
if [ "$stage" = profile ]; then
  # The captured update's time against its kernels' busy time: launches and gaps vs arithmetic.
  for flags in "" "--compile" "--compile --bf16" "--compile --bf16 --cublaslt"; do
    for batch in 8192 1024; do
      # shellcheck disable=SC2086
      python tools/profile_update.py --env half_cheetah --device "$DEVICE" --batch $batch $flags --out "$RUNS/profile_update.jsonl" \
        | tee -a "$RUNS/profile_update.txt"
    done
  done
  # The collection step against bare physics, kernel by kernel, and its graphs timed.
  python tools/profile_collection.py --env half_cheetah --worlds 16384 --device "$DEVICE" --out "$RUNS/profile_collection.jsonl" \
    | tee "$RUNS/profile_collection.txt"
  collect
fi
HC="$RUNS/half_cheetah.skills.zip"
ANT="$RUNS/ant_xy.skills.zip"

if [ "$stage" = train ] || [ "$stage" = train-hc ]; then
  # shellcheck disable=SC2046
  python -m diayn_warp.cli train $(time_limit "$HC_TIMEOUT") --env half_cheetah --skills 50 --worlds "$WORLDS" --device "$DEVICE" --steps "$HC_STEPS" \
    --log-interval $((HC_STEPS / LOGS)) --no-save-buffer --eval-episodes-per-skill 1 --eval-steps 200 \
    --out "$RUNS" --run-name half_cheetah --no-progress --no-report "${TRAIN_FLAGS[@]}"
  dw export "$RUNS/half_cheetah" --out "$HC"
  collect
fi
if [ "$stage" = train ] || [ "$stage" = train-ant ]; then
  # shellcheck disable=SC2046
  python -m diayn_warp.cli train $(time_limit "$ANT_TIMEOUT") --env ant --skills 10 --disc.input xy --worlds "$ANT_WORLDS" \
    --updates-per-iteration "$ANT_UPDATES" --device "$DEVICE" --steps "$ANT_STEPS" \
    --log-interval $((ANT_STEPS / LOGS)) --no-save-buffer --eval-episodes-per-skill 2 --eval-steps 300 \
    --out "$RUNS" --run-name ant_xy --no-progress --no-report "${ANT_FLAGS[@]}" "${TRAIN_FLAGS[@]}"
  dw export "$RUNS/ant_xy" --out "$ANT"
  collect
fi
if [ "$stage" = uses ] || [ "$stage" = uses-hc ]; then
  dw best-skill "$HC" --task half_cheetah_v5 --episodes "$EVAL_EPISODES" --steps "$BEST_STEPS" --device "$DEVICE" --out "$RUNS" --run-name best_skill-half_cheetah_v5 --overwrite
  best=$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['best_skill'])" "$RUNS/best_skill-half_cheetah_v5/best_skill.json")
  for scratch in "" "--from-scratch"; do
    dw finetune "$HC" --task half_cheetah_v5 --skill "$best" --steps "$FT_STEPS" --worlds "$WORLDS" --device "$DEVICE" \
      --eval-episodes "$EVAL_EPISODES" --out "$RUNS" --run-name finetune-half_cheetah_v5 --overwrite $scratch  # both in one folder
  done
  dw make-experts "$HC" --out "$RUNS/experts-half_cheetah" --overwrite --episodes 3 --noise 0.3 --steps 200 --device "$DEVICE"
  dw imitate "$HC" --expert "$RUNS/experts-half_cheetah" --device "$DEVICE" --out "$RUNS" --run-name imitate-half_cheetah --overwrite
  collect
fi
for task_bundle in "cheetah_hurdle:$HC:uses-hc" "ant_navigation:$ANT:uses-ant"; do
  IFS=: read -r task bundle half <<< "$task_bundle"
  if [ "$stage" = uses ] || [ "$stage" = "$half" ]; then
    limited "$HRL_TIMEOUT" python -m diayn_warp.cli hrl "$bundle" --task "$task" --k 10 --worlds "$HRL_WORLDS" --iterations "$HRL_ITERS" --device "$DEVICE" \
      --out "$RUNS" --run-name "hrl-$task" --overwrite
    limited "$FLAT_TIMEOUT" python -m diayn_warp.cli finetune "$bundle" --task "$task" --from-scratch --steps "$FLAT_STEPS" --worlds "$WORLDS" --device "$DEVICE" \
      --eval-episodes "$EVAL_EPISODES" --skill 0 --out "$RUNS" --run-name "flat_sac-$task" --overwrite
    collect
  fi
done
