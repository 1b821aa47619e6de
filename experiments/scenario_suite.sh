#!/usr/bin/env bash
# The scenario benchmark (experiments/results/scenarios.md), resumable stage by stage:
#   1. per scenario, an outcome table of the training split's first STEPS steps
#      (askers=needing, pools of POOL), built TABLE_JOBS at a time;
#   2. the guarded rule tuned on those tables (a grid of its options, TUNE_SEEDS seeds);
#   3. one suite policy trained on every scenario's table (MINUTES), on the swarm's mean
#      reward in the TEAM scenarios; and for each of them a suite policy trained on its
#      table alone (OUT/suite-SCENARIO); one subsetvalue policy regressed on every table
#      (OUT/subsetvalue-suite) and one per ALONE scenario (OUT/subsetvalue-SCENARIO);
#   4. every policy evaluated live on the test split, pools of 8 (SEEDS x EPISODES, in
#      parts of CHUNK seeds, OUT/eval/SCENARIO/seedFIRST; scenario_report.py merges them).
# Usage: experiments/scenario_suite.sh DATA [OUT]   (DATA: a swarm-city-v1 recording)
#   SCENARIOS="registered unseen-dirt ..." (default: every registered scenario, SCENARIOS)
#   STEPS=6 POOL=1 MINUTES=20 SEEDS=64 CHUNK=16 EPISODES=4 TABLE_JOBS=2
#   SUITE=DIR evaluates that suite policy (e.g. the shipped one's folder) instead of
#   the one stage 3 trains; TUNED: the rule evaluated (default guarded2), and
#   RULES="SCENARIO=RULE ..." a scenario's own (default contention's, tuned on its table);
#   TEAM: the scenarios of a shared reply budget (default contention); ALONE: those with
#   a subsetvalue policy of their own (default: every scenario); seeds per table and
#   round: SV_SUITE_SEEDS=48 for the one on every table, SV_SEEDS=64 for each alone.
# Every job runs on one thread (MAIN_ENV_THREADS=1); a finished stage's output is kept.
set -euo pipefail
DATA=${1:?usage: experiments/scenario_suite.sh DATA [OUT]}
OUT=${2:-runs/scenarios}
SCENARIOS=${SCENARIOS:-$(python -c "from main_env.env.scenarios import SCENARIOS; print(*SCENARIOS)")}
STEPS=${STEPS:-6}
POOL=${POOL:-1}
MINUTES=${MINUTES:-20}
SEEDS=${SEEDS:-64}
CHUNK=${CHUNK:-16}
EPISODES=${EPISODES:-4}
TABLE_JOBS=${TABLE_JOBS:-2}
TUNE_SEEDS=${TUNE_SEEDS:-8}
export MAIN_ENV_THREADS=1
mkdir -p "$OUT/logs"

table() {  # scenario
  local dir="$OUT/tables/$1"
  main-env env precompute --outcomes --scenario "$1" --data "$DATA" --split train \
    --degradation-pool "$POOL" --pose-noise-pool "$POOL" --max-steps "$STEPS" --askers needing \
    --out "$dir" --quiet > "$OUT/logs/table-$1.log" 2>&1
}
echo "== tables ($TABLE_JOBS at a time)"
running=0
for s in $SCENARIOS; do
  table "$s" &
  running=$((running + 1))
  if [ "$running" -ge "$TABLE_JOBS" ]; then wait -n; running=$((running - 1)); fi
done
wait

train_args=(--fixed-start --max-cycles "$STEPS" --degradation-pool "$POOL" --pose-noise-pool "$POOL"
            --split train --seeds "$TUNE_SEEDS" --episodes 4 --quiet)
echo "== guarded tuned on the training tables"
GRID=${GRID:-"guarded guarded:min_confirm=0.2 guarded:min_confirm=0.4 guarded:backoff=1 guarded:backoff=6 guarded2 guarded:backoff=1,min_dirt=0.1 guarded:backoff=1,min_dirt=0.1,min_share=0.4 guarded:backoff=1,min_dirt=0.1,min_share=0.6"}
for s in $SCENARIOS; do
  dir="$OUT/tune/$s"
  [ -f "$dir/results.json" ] && continue
  main-env policy eval --scenario "$s" --data "$DATA" --outcomes "$OUT/tables/$s" \
    --policies "$(echo "$GRID" | tr ' ' ',')" "${train_args[@]}" --out "$dir" \
    > "$OUT/logs/tune-$s.log" 2>&1
done

TEAM=${TEAM:-contention}
team=()
for s in $TEAM; do [[ " $SCENARIOS " == *" $s "* ]] && team+=("$s"); done
echo "== suite policy"
suite_args=(--data "$DATA" --max-cycles "$STEPS" --degradation-pool "$POOL"
            --pose-noise-pool "$POOL" --minutes "$MINUTES")
if [ ! -f "$OUT/ppo-suite/suite.safetensors" ]; then
  runs=()
  for s in $SCENARIOS; do runs+=(--run "$s=$OUT/tables/$s"); done
  main-env policy suite "${runs[@]}" "${suite_args[@]}" --out "$OUT/ppo-suite" \
    ${team[@]:+--team-reward "${team[@]}"} > "$OUT/logs/suite.log" 2>&1
fi
for s in "${team[@]}"; do
  [ -f "$OUT/suite-$s/suite.safetensors" ] && continue
  main-env policy suite --run "$s=$OUT/tables/$s" "${suite_args[@]}" --out "$OUT/suite-$s" \
    --team-reward > "$OUT/logs/suite-$s.log" 2>&1
done

echo "== subsetvalue policies"
SV_SUITE_SEEDS=${SV_SUITE_SEEDS:-48}
SV_SEEDS=${SV_SEEDS:-64}
sv_args=(--data "$DATA" --max-cycles "$STEPS" --degradation-pool "$POOL"
         --pose-noise-pool "$POOL" --epochs 40 --quiet)
if [ ! -f "$OUT/subsetvalue-suite/subsetvalue.safetensors" ]; then
  runs=()
  for s in $SCENARIOS; do runs+=(--run "$s=$OUT/tables/$s"); done
  main-env policy subsetvalue "${runs[@]}" "${sv_args[@]}" --seeds "$SV_SUITE_SEEDS" \
    --out "$OUT/subsetvalue-suite" \
    > "$OUT/logs/subsetvalue.log" 2>&1
fi
for s in ${ALONE:-$SCENARIOS}; do
  [ -f "$OUT/subsetvalue-$s/subsetvalue.safetensors" ] && continue
  main-env policy subsetvalue --run "$s=$OUT/tables/$s" "${sv_args[@]}" --seeds "$SV_SEEDS" \
    --out "$OUT/subsetvalue-$s" > "$OUT/logs/subsetvalue-$s.log" 2>&1
done

echo "== evaluation on the test split"
TUNED=${TUNED:-guarded2}
RULES=${RULES:-"contention=guarded:backoff=1,min_dirt=0.1,min_share=0.6"}
SUITE=${SUITE:-$OUT/ppo-suite}
for first in $(seq 0 "$CHUNK" $((SEEDS - 1))); do
  for s in $SCENARIOS; do
    dir="$OUT/eval/$s/seed$first"
    [ -f "$dir/results.json" ] && continue
    extra=bestsubset1
    [ "$s" = contention ] && extra=bestsubset1,bestjoint
    rule=$TUNED
    for r in $RULES; do [ "${r%%=*}" = "$s" ] && rule=${r#*=}; done
    [ -f "$OUT/suite-$s/suite.safetensors" ] && extra="$extra,suite:$OUT/suite-$s"
    for sv in "$OUT/subsetvalue-suite" "$OUT/subsetvalue-$s"; do
      [ -f "$sv/subsetvalue.safetensors" ] && extra="$extra,subsetvalue:$sv"
    done
    main-env policy eval --scenario "$s" --data "$DATA" --split test \
      --policies "nocomm,allcomm,poseoverlap,$rule,suite:$SUITE,oracle,$extra" \
      --max-cycles "$STEPS" --seed "$first" --seeds "$CHUNK" --episodes "$EPISODES" \
      --cache-mb 3072 --out "$dir" --quiet > "$OUT/logs/eval-$s-$first.log" 2>&1 &
    if [ "$(jobs -r | wc -l)" -ge "$TABLE_JOBS" ]; then wait -n; fi
  done
done
wait
echo "done: $OUT"
