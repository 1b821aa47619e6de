#!/usr/bin/env bash
# The registered swarm's environment table: NoComm, AllComm, one random peer, the
# coverage Oracle's peer and the hindsight best single peer, for each alignment at each
# pose noise, on the demo test episodes (pool 1, one pose draw per episode, 64 seeds x 4
# episodes), live MAIN (each job computed once and cached). Resumable: a finished row
# (OUT/ALIGN-NOISE/results.json) is skipped. Usage: experiments/registered_sweep.sh [OUT]
#   ALIGNMENTS="pose pose+learned" NOISES="0,0 0.2,0.2 1,1 2,2 5,5" SEEDS=64 EPISODES=4
#   CACHE_MB=4096 (every distinct job of a row stays cached: none is computed twice)
set -euo pipefail
OUT=${1:-runs/registered-sweep}
ALIGNMENTS=${ALIGNMENTS:-"pose pose+learned"}
NOISES=${NOISES:-"0,0 0.2,0.2 1,1 2,2 5,5"}
SEEDS=${SEEDS:-64}
EPISODES=${EPISODES:-4}
POLICIES=${POLICIES:-nocomm,allcomm,random1,oracle,bestsubset1}
for align in $ALIGNMENTS; do
  for noise in $NOISES; do
    dir="$OUT/${align/+/-}-${noise/,/_}"
    if [ -f "$dir/results.json" ]; then echo "skip $dir"; continue; fi
    echo "== $align $noise -> $dir"
    /usr/bin/time -f "%e s" main-env policy eval --policies "$POLICIES" --degradation-pool 1 \
      --alignment "$align" --pose-noise "$noise" --pose-noise-pool 1 \
      --seeds "$SEEDS" --episodes "$EPISODES" --cache-mb "${CACHE_MB:-4096}" --out "$dir" \
      --quiet "${@:2}"
  done
done
