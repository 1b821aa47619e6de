#!/usr/bin/env bash
# Re-fit the who-to-ask policies to a MAIN (by default the shipped one), at table speed:
# build the outcome tables of the demo preset's train, val and test splits for that MAIN,
# fit the handshake scorer on the train table, train PPO over it (stable-baselines3, images
# pooled 4 x 4; every checkpoint scored on the val split, the best kept: SELECT= for none),
# and evaluate every policy on the test table (64 seeds x 4 episodes).
# Each phase resumes: the table by episode, PPO by checkpoint, so a stopped run is rerun
# with the same OUT. With SHIP=1 the two policies are then copied over the shipped ones
# (or into WEIGHTS=DIR).
#
#   experiments/refit_policies.sh                     # OUT=runs/refit, the shipped MAIN
#   MODEL=runs/env-main-bb-w OUT=runs/refit-bbw experiments/refit_policies.sh
#   TINY=1 OUT=/tmp/refit experiments/refit_policies.sh   # a smoke run (tests/test_refit.py)
#   KEYS=runs/keys SCORES_FROM=runs/refit/outcomes OUT=runs/refit-learned \
#     HS_LABELS=reward experiments/refit_policies.sh   # on learned keys, scores copied
#
# A registered swarm: REGISTER= the registration flags every phase shares,
# GEOMETRY=1 the geometric shares for the handshake and PPO, MAX_STEPS=M tables of each
# episode's first M steps (trained with --max-cycles M --fixed-start), EVAL_LIVE=1 the
# evaluation on the cached demo preset's test split run live (pool EVAL_POOL, default 1;
# EVAL_DATA= another dataset) instead of a test table, SHIP_AS="ppo-pose handshake-pose"
# the shipped folders' names:
#   DATA=data/swarm-city-v1 POOL=2 MAX_STEPS=2 GEOMETRY=1 EVAL_LIVE=1 OUT=runs/refit-pose \
#     REGISTER="--alignment pose --pose-noise 0.2,0.2 --pose-noise-pool 1 --observe-poses" \
#     POLICIES=nocomm,allcomm,random1,oracle,bestsubset1,poseoverlap,poseoverlap2 \
#     experiments/refit_policies.sh
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=${OUT:-runs/refit}
POOL=${POOL:-4}
LAMBDA=${LAMBDA:-0.01}
HS_EPISODES=${HS_EPISODES:-60}
PPO_STEPS=${PPO_STEPS:-3000000}
PPO_MINUTES=${PPO_MINUTES:-40}
COPIES=${COPIES:-16}
SAVE_EVERY=${SAVE_EVERY:-100000}
POLICIES=${POLICIES:-nocomm,allcomm,random1,random2,oracle}
BUDGETS=${BUDGETS:-none,160000}
EVAL_SEEDS=${EVAL_SEEDS:-64}
EVAL_EPISODES=${EVAL_EPISODES:-4}
HS_LABELS=${HS_LABELS:-oracle}
SELECT=${SELECT-val}
SELECT_SEEDS=${SELECT_SEEDS:-16}
SELECT_EPISODES=${SELECT_EPISODES:-2}
COMMON=()
if [[ "${TINY:-0}" == 1 ]]; then
  DATA=${DATA:-$OUT/tiny}
  [[ -f "$DATA/manifest.json" ]] || main-env dataset generate --preset tiny --out "$DATA"
  POOL=1 HS_EPISODES=2 PPO_STEPS=96 COPIES=2 SAVE_EVERY=48 EVAL_SEEDS=2 EVAL_EPISODES=1
  SELECT_SEEDS=2
  POLICIES=nocomm,oracle BUDGETS=none COMMON=(--num-drones 3)
fi
# shared by every phase: the MAIN, the keys and the registration (no pool, no data: the
# live evaluation may use others)
read -r -a REG <<< "${REGISTER:-}"
COMMON+=("${REG[@]}")
[[ -n "${MODEL:-}" ]] && COMMON+=(--model "$MODEL")
[[ -n "${KEYS:-}" ]] && COMMON+=(--key-source learned --key-model "$KEYS")
EVAL=("${COMMON[@]}")
COMMON+=(--degradation-pool "$POOL")
[[ -n "${DATA:-}" ]] && COMMON+=(--data "$DATA")
FROM=()
[[ -n "${SCORES_FROM:-}" ]] && FROM=(--scores-from "$SCORES_FROM")
TAB=() WINDOW=() GEO=()
if [[ -n "${MAX_STEPS:-}" ]]; then
  TAB=(--max-steps "$MAX_STEPS")
  WINDOW=(--max-cycles "$MAX_STEPS" --fixed-start)
fi
[[ "${GEOMETRY:-0}" == 1 ]] && GEO=(--geometry)
mkdir -p "$OUT"
log() { echo "[refit $(date +%H:%M:%S)] $*" | tee -a "$OUT/refit.log"; }
TABLE="$OUT/outcomes"

SPLITS=train,test
[[ "${EVAL_LIVE:-0}" == 1 ]] && SPLITS=train
SEL=()
PPO_DIR="$OUT/ppo"
if [[ -n "$SELECT" ]]; then
  SPLITS=${SPLITS/train/train,$SELECT}
  SEL=(--select-split "$SELECT" --select-seeds "$SELECT_SEEDS"
       --select-episodes "$SELECT_EPISODES")
  PPO_DIR="$OUT/ppo/best"
fi
log "outcome tables ($SPLITS) in $TABLE"
main-env env precompute --outcomes --split "$SPLITS" --out "$TABLE" "${COMMON[@]}" \
  "${FROM[@]}" "${TAB[@]}" --quiet

log "handshake scorer ($HS_EPISODES train episodes)"
main-env policy train --algo handshake --episodes "$HS_EPISODES" --out "$OUT/handshake" \
  --labels "$HS_LABELS" --outcomes "$TABLE" --lambda-bytes "$LAMBDA" "${COMMON[@]}" \
  "${WINDOW[@]}" "${GEO[@]}" --quiet

log "PPO over the scorer ($PPO_STEPS agent-steps or $PPO_MINUTES minutes)"
main-env policy train --algo ppo --timesteps "$PPO_STEPS" --copies "$COPIES" \
  --save-every "$SAVE_EVERY" --max-minutes "$PPO_MINUTES" --out "$OUT/ppo" \
  --prior "$OUT/handshake" --outcomes "$TABLE" --lambda-bytes "$LAMBDA" "${COMMON[@]}" \
  "${SEL[@]}" "${WINDOW[@]}" "${GEO[@]}" --quiet

if [[ "${EVAL_LIVE:-0}" == 1 ]]; then
  EVAL+=(--degradation-pool "${EVAL_POOL:-1}" --cache-mb "${CACHE_MB:-4096}")
  [[ -n "${EVAL_DATA:-}" ]] && EVAL+=(--data "$EVAL_DATA")
  log "evaluation on the test split, live ($EVAL_SEEDS seeds x $EVAL_EPISODES episodes)"
else
  EVAL=(--outcomes "$TABLE" "${COMMON[@]}")
  log "evaluation on the test table ($EVAL_SEEDS seeds x $EVAL_EPISODES episodes)"
fi
main-env policy eval --lambda-bytes "$LAMBDA" "${EVAL[@]}" \
  --policies "$POLICIES,handshake:$OUT/handshake,ppo:$PPO_DIR" --budgets "$BUDGETS" \
  --seeds "$EVAL_SEEDS" --episodes "$EVAL_EPISODES" --out "$OUT/eval" --quiet

if [[ "${SHIP:-0}" == 1 ]]; then
  # The weights as they are; their JSON with paths relative to the repository (a shipped
  # file names no machine's absolute path: tests/test_shipped.py).
  read -r SHIP_PPO SHIP_HS <<< "${SHIP_AS:-ppo-lite handshake-lite}"
  python - "$OUT" "${WEIGHTS:-policies/weights}" "$PPO_DIR" "$SHIP_PPO" "$SHIP_HS" \
    <<'PY'
import json, os, shutil, sys
from pathlib import Path

out, w, ppo = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
ship_ppo, ship_hs = sys.argv[4], sys.argv[5]

def portable(v):
    if isinstance(v, str) and v.startswith("/"):
        return os.path.relpath(v)
    if isinstance(v, dict):
        return {k: portable(x) for k, x in v.items()}
    return [portable(x) for x in v] if isinstance(v, list) else v

for src, dst, stem in ((out / "handshake", w / ship_hs, "handshake"),
                       (ppo, w / ship_ppo, "policy")):
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / f"{stem}.safetensors", dst / f"{stem}.safetensors")
    doc = portable(json.loads((src / f"{stem}.json").read_text()))
    (dst / f"{stem}.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    print(f"shipped {dst}")
PY
fi
log "all done: $OUT/eval/results.json"
