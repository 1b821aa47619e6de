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
#   scripts/refit_policies.sh                     # OUT=runs/refit, the shipped MAIN
#   MODEL=runs/env-main-bb-w OUT=runs/refit-bbw scripts/refit_policies.sh
#   TINY=1 OUT=/tmp/refit scripts/refit_policies.sh   # a smoke run (tests/test_refit.py)
#   KEYS=runs/keys SCORES_FROM=runs/refit/outcomes OUT=runs/refit-learned \
#     HS_LABELS=reward scripts/refit_policies.sh   # on learned keys, scores copied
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
COMMON=()
if [[ "${TINY:-0}" == 1 ]]; then
  DATA=${DATA:-$OUT/tiny}
  [[ -f "$DATA/manifest.json" ]] || main-env dataset generate --preset tiny --out "$DATA"
  POOL=1 HS_EPISODES=2 PPO_STEPS=96 COPIES=2 SAVE_EVERY=48 EVAL_SEEDS=2 EVAL_EPISODES=1
  SELECT_SEEDS=2
  POLICIES=nocomm,oracle BUDGETS=none COMMON=(--num-drones 3)
fi
COMMON+=(--pool "$POOL")
[[ -n "${MODEL:-}" ]] && COMMON+=(--model "$MODEL")
[[ -n "${DATA:-}" ]] && COMMON+=(--data "$DATA")
[[ -n "${KEYS:-}" ]] && COMMON+=(--key-source learned --key-model "$KEYS")
FROM=()
[[ -n "${SCORES_FROM:-}" ]] && FROM=(--scores-from "$SCORES_FROM")
mkdir -p "$OUT"
log() { echo "[refit $(date +%H:%M:%S)] $*" | tee -a "$OUT/refit.log"; }
TABLE="$OUT/outcomes"

SPLITS=train,test
SEL=()
PPO_DIR="$OUT/ppo"
if [[ -n "$SELECT" ]]; then
  SPLITS=train,$SELECT,test
  SEL=(--select-split "$SELECT" --select-seeds "$SELECT_SEEDS")
  PPO_DIR="$OUT/ppo/best"
fi
log "outcome tables ($SPLITS) in $TABLE"
main-env env precompute --outcomes --split "$SPLITS" --out "$TABLE" "${COMMON[@]}" \
  "${FROM[@]}" --quiet

log "handshake scorer ($HS_EPISODES train episodes)"
main-env policy train --algo handshake --episodes "$HS_EPISODES" --out "$OUT/handshake" \
  --labels "$HS_LABELS" --outcomes "$TABLE" --lambda-bytes "$LAMBDA" "${COMMON[@]}" --quiet

log "PPO over the scorer ($PPO_STEPS agent-steps or $PPO_MINUTES minutes)"
main-env policy train --algo ppo --timesteps "$PPO_STEPS" --copies "$COPIES" \
  --save-every "$SAVE_EVERY" --max-minutes "$PPO_MINUTES" --out "$OUT/ppo" \
  --prior "$OUT/handshake" --outcomes "$TABLE" --lambda-bytes "$LAMBDA" "${COMMON[@]}" \
  "${SEL[@]}" --quiet

log "evaluation on the test table ($EVAL_SEEDS seeds x $EVAL_EPISODES episodes)"
main-env policy eval --outcomes "$TABLE" --lambda-bytes "$LAMBDA" "${COMMON[@]}" \
  --policies "$POLICIES,handshake:$OUT/handshake,ppo:$PPO_DIR" --budgets "$BUDGETS" \
  --seeds "$EVAL_SEEDS" --episodes "$EVAL_EPISODES" --out "$OUT/eval" --quiet

if [[ "${SHIP:-0}" == 1 ]]; then
  # The weights as they are; their JSON with paths relative to the repository (a shipped
  # file names no machine's absolute path: tests/test_shipped.py).
  python - "$OUT" "${WEIGHTS:-main_env/policies/weights}" "$PPO_DIR" <<'PY'
import json, os, shutil, sys
from pathlib import Path

out, w, ppo = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])

def portable(v):
    if isinstance(v, str) and v.startswith("/"):
        return os.path.relpath(v)
    if isinstance(v, dict):
        return {k: portable(x) for k, x in v.items()}
    return [portable(x) for x in v] if isinstance(v, list) else v

for src, dst, stem in ((out / "handshake", w / "handshake-lite", "handshake"),
                       (ppo, w / "ppo-lite", "policy")):
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / f"{stem}.safetensors", dst / f"{stem}.safetensors")
    doc = portable(json.loads((src / f"{stem}.json").read_text()))
    (dst / f"{stem}.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    print(f"shipped {dst}")
PY
fi
log "all done: $OUT/eval/results.json"
