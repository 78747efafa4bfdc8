#!/usr/bin/env bash
# The locomotion study of docs/results.md: arms of `diayn-warp train` run side by side on one GPU,
# each for SECONDS of its own clock (--time-limit; compile and capture included), then one table
# row per arm from its last evaluation (tools/skill_study.py).
#
#   bash tools/skill_study.sh RUNS SECONDS ARM [ARM ...]
#   bash tools/skill_study.sh runs/study 480 hc-obs hc-xy hc-vx hc-vx-alpha0.1 ant-xy ant-vxy
#
# EXTRA="--flag value ..." comes last, so it overrides the flags above.
# Arms run concurrently and share the card, so each gets a fraction of it: compare arms of one
# call with each other, not with a run that had the card alone.
set -euo pipefail
[ $# -ge 3 ] || { echo "usage: skill_study.sh RUNS SECONDS ARM [ARM ...]" >&2; exit 2; }
RUNS=$1 SECONDS_LIMIT=$2; shift 2
[[ $SECONDS_LIMIT =~ ^[0-9]+$ ]] || { echo "skill_study.sh: SECONDS must be whole seconds (got '$SECONDS_LIMIT')" >&2; exit 2; }
DEVICE=${DEVICE:-cuda}
# 1024 worlds x 8 updates per collected batch: the update-to-data ratio that made ant skills walk
# apart (docs/results.md); the fast update (compiled, bf16, cuBLASLt).
read -r -a FAST <<< "${FAST---compile-update --bf16 --cublaslt}"  # FAST= on the CPU
COMMON=(--device "$DEVICE" --worlds "${WORLDS:-1024}" --updates-per-iteration "${UTD:-8}" "${FAST[@]}" --no-save-buffer --eval-episodes-per-skill 1 --eval-steps 1000 --log-interval "${LOG_INTERVAL:-2000000}"
        --no-progress --no-report --time-limit "$SECONDS_LIMIT" --out "$RUNS")
HC=(--env half_cheetah --skills 50)
ANT=(--env ant --skills 10)
# x-velocity of the root: half_cheetah's observation entry 8 (qvel[0]); ant's 13 and 14 (qvel[0:2]).
declare -A ARMS=(
  [hc-obs]="${HC[*]} --sac.autotune-alpha"
  [hc-obs-alpha0.1]="${HC[*]}"
  [hc-xy]="${HC[*]} --disc.input xy --sac.autotune-alpha"
  [hc-xy-norm]="${HC[*]} --disc.input xy --disc.normalize --sac.autotune-alpha"
  [hc-vx-norm]="${HC[*]} --disc.input indices --disc.indices 8 --disc.normalize --sac.autotune-alpha"
  [hc-vx]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha"
  [hc-vx-alpha0.1]="${HC[*]} --disc.input indices --disc.indices 8"
  [hc-obsxy]="${HC[*]} --include-xy True --sac.autotune-alpha"
  [hc-obsxy-norm]="${HC[*]} --include-xy True --sac.autotune-alpha --sac.normalize-obs --sac.critic-layer-norm"
  [hc-xy-seen]="${HC[*]} --disc.input xy --include-xy True --sac.autotune-alpha"
  [hc-xy-seen-ln]="${HC[*]} --disc.input xy --include-xy True --sac.autotune-alpha --sac.critic-layer-norm"
  [hc-xy-seen-norm]="${HC[*]} --disc.input xy --include-xy True --sac.autotune-alpha --sac.normalize-obs --sac.critic-layer-norm"
  [hc-vx-ln]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm"
  [ant-xy]="${ANT[*]} --disc.input xy --sac.autotune-alpha"
  [ant-xy-norm]="${ANT[*]} --disc.input xy --disc.normalize --sac.autotune-alpha"
  [ant-vxy]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha"
  [ant-vxy-ln]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm"
  [ant-vxy-norm]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.normalize-obs --sac.critic-layer-norm"
  [hc-vx-ln-n3]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --sac.n-step 3"
  [ant-vxy-ln-n3]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --sac.n-step 3"
  [hc-vx-ln-z0.3]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.3"
  [hc-vx-ln-z0.6]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.6"
  [hc-vx-ln-z1.2]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 1.2"
  [ant-vxy-ln-z0.3]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.3"
  [ant-vxy-ln-z0.6]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.6"
  [hc-vx-ln-z0.3-d]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.3 --disc.noise-decay 8000000 14000000"
  [hc-vx-ln-z0.6-d]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.6 --disc.noise-decay 6000000 12000000"
  [ant-xy-alpha0.1]="${ANT[*]} --disc.input xy"
  # channels that do not close (--disc.noise-final): skills left at the start stay indistinguishable
  # (run at the preset's arrangement: WORLDS=4096 UTD=32 EXTRA="--batch-size 8192 --buffer-size 4000000")
  [hc-vx-ln-z0.6-d-f0.15]="${HC[*]} --disc.input indices --disc.indices 8 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.6 --disc.noise-decay 10000000 16000000 --disc.noise-final 0.15"
  [ant-vxy-ln-z0.2-d-f0.05]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.2 --disc.noise-decay 25000000 40000000 --disc.noise-final 0.05"
  # ... held at 0.1 m/s (5 m in a 50 s episode), and episodes that never end early: a skill can't fall to escape
  [ant-vxy-ln-z0.2-d-f0.1-nt]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 0.2 --disc.noise-decay 25000000 40000000 --disc.noise-final 0.1 --terminate-when-unhealthy False"
  # ... closing as the ant preset's, with alpha tuned to more entropy (-4 against -8, the action count)
  [ant-vxy-ln-z0.2-d-te-4]="${ANT[*]} --disc.input indices --disc.indices 13 14 --sac.autotune-alpha --sac.critic-layer-norm --sac.target-entropy -4 --disc.noise 0.2 --disc.noise-decay 25000000 40000000"
  # the x-y centre of mass (DIAYN+prior) through a noisy channel, in metres
  [ant-xy-ln-z1]="${ANT[*]} --disc.input xy --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 1.0"
  [ant-xy-ln-z2-d]="${ANT[*]} --disc.input xy --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 2.0 --disc.noise-decay 10000000 25000000"
  [hc-xy-ln-z4-d]="${HC[*]} --disc.input xy --sac.autotune-alpha --sac.critic-layer-norm --disc.noise 4.0 --disc.noise-decay 6000000 12000000"
  [ant-xy-seen]="${ANT[*]} --disc.input xy --include-xy True --sac.autotune-alpha"
  [ant-xy-seen-norm]="${ANT[*]} --disc.input xy --include-xy True --sac.autotune-alpha --sac.normalize-obs --sac.critic-layer-norm"
)
for arm in "$@"; do
  [ -n "${ARMS[$arm]:-}" ] || { echo "skill_study.sh: unknown arm '$arm' (arms: ${!ARMS[*]})" >&2; exit 2; }
done
mkdir -p "$RUNS"
pids=()
for arm in "$@"; do
  # shellcheck disable=SC2086
  python -m diayn_warp.cli train ${ARMS[$arm]} "${COMMON[@]}" ${EXTRA:-} --run-name "$arm" > "$RUNS/$arm.log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
runs=()
for arm in "$@"; do runs+=("$RUNS/$arm"); tail -n 3 "$RUNS/$arm.log"; done
python tools/skill_study.py "${runs[@]}" | tee "$RUNS/study.md"
exit $status
