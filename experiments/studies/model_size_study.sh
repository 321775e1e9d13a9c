#!/bin/bash
# Choose MAPF-GPT's size by closed-loop success, not validation loss. One data stream (data
# seed 0), one schedule (2,400 steps of 64 = 153,600 samples, cosine 1e-3 -> 1e-4 after 30 warmup
# steps, bf16), three shapes: 2l64, 3l128 (v1's shape) and the official 2M; and 2l64 again at 5x the
# steps (equal CPU time to 3l128, see ARMS below). Then each finished model plays the held-out
# closed-loop set of gpt_learning_curve.py (paired episodes and keys).
#
#   DATA=data RUNS=runs/size experiments/studies/model_size_study.sh
#
# Resumable at every stage: the data is kept, each training resumes exactly from its train_state
# (--resume), the curve skips checkpoints it has already scored (sha256). Rerun the same command
# after an interruption. STOP=N stops every training at step N (the 2l64x5 arm at 5N; the schedules
# are unchanged).
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
DATA=${DATA:?set DATA (dataset directory, outside the repo)}
RUNS=${RUNS:?set RUNS (run directory, outside the repo)}
STOP=${STOP:-2400}
OUT=${OUT:-experiments/results/model_size.json}
[ -f "$DATA/train/manifest.json" ] || python -m steam_jax.cli data --out "$DATA/train" --budget 160000 --quiet
[ -f "$DATA/val/manifest.json" ] || python -m steam_jax.cli data --out "$DATA/val" --map-seed-offset 1000000 --budget 9000 --quiet
# ARMS picks a subset by name (e.g. ARMS="2l64x5"). 2l64x5 is 2l64 at 5x the steps (its own cosine over
# 12,000 steps = 768,000 samples, v2's count, the same data repeated ~4.8 times): 3l128's training CPU
# time (a 2l64 step costs 1/5.1 of a 3l128 step, experiments/bench/network.py --parts gpt-train), so it compares the
# shapes per CPU-hour, not per sample.
ARMS=${ARMS:-2l64 3l128 2M 2l64x5}  # and 2l64v2, 2l64d2 (below), only by name
for m in "2l64:2400:--n-layer 2 --n-head 2 --n-embd 64" "3l128:2400:--n-layer 3 --n-head 4 --n-embd 128" \
         "2M:2400:--model 2M" "2l64x5:12000:--n-layer 2 --n-head 2 --n-embd 64"; do
  name=${m%%:*}; rest=${m#*:}; iters=${rest%%:*}; args=${rest#*:}; run=$RUNS/$name
  [[ " $ARMS " == *" $name "* ]] || continue
  stop=$(( STOP * iters / 2400 ))
  resume=(); [ -f "$run/train_state.msgpack" ] && resume=(--resume)
  # shellcheck disable=SC2086  # $args is a list of flags
  python -m steam_jax.cli train --data "$DATA/train" --val "$DATA/val" --out "$run" $args --batch-size 64 \
      --micro-batch 32 --dtype bfloat16 --max-iters "$iters" --warmup-iters 30 --lr 1e-3 --stop-step "$stop" \
      --quiet "${resume[@]}"
  if [ "$stop" -ge "$iters" ]; then
    python experiments/eval/gpt_learning_curve.py --out "$OUT" --checkpoint "$name-$iters=$run/policy.msgpack"
  fi
done
# 2l64v2: v2's recipe on the small shape, so the two differ in shape only. v2 = v1 (3l128, 2,400 steps) +
# a phase 3 that resumed it with a cosine restart (lr 5e-4, to step 12,000) over the grown dataset: the
# rest of epoch 0, then all 129 shards (map seeds 128..643). Here phase 3 resumes the 2l64 arm's
# step-2,400 state the same way. DATA_V2 = a dataset directory holding DATA/train's shards (hard links)
# grown to v2's 129: `steam-jax data --out DATA_V2 --budget 100000000 --max-shards 129 --maps-per-shard 4`.
if [[ " $ARMS " == *" 2l64v2 "* ]]; then
  DATA_V2=${DATA_V2:?the 2l64v2 arm needs DATA_V2, the 129 shards v2 saw (see above)}
  run=$RUNS/2l64v2; stop=$(( STOP * 5 ))
  from=(--resume-from "$RUNS/2l64/train_state.msgpack"); [ -f "$run/train_state.msgpack" ] && from=(--resume)
  python -m steam_jax.cli train --data "$DATA_V2" --val "$DATA/val" --out "$run" --n-layer 2 --n-head 2 --n-embd 64 \
      --batch-size 64 --micro-batch 32 --dtype bfloat16 --max-iters 12000 --warmup-iters 30 --lr 5e-4 \
      --allow-change max_iters --allow-change lr --stop-step "$stop" --quiet "${from[@]}"
  if [ "$stop" -ge 12000 ]; then
    python experiments/eval/gpt_learning_curve.py --out "$OUT" --checkpoint "2l64v2-12000=$run/policy.msgpack"
  fi
fi
# 2l64d2: the small shape on 2x the *distinct* data, from scratch. Continuing 2l64v2 over the same 1.0M
# samples to step 24,000 lowered validation CE but not closed-loop success, so this arm asks
# whether new samples do what repeated ones do not: 24,000 steps of 64 = 1,536,000 samples, all within
# epoch 0 of DATA_V3 (v2's 129 shards grown to 258, 1,978,820 samples, map seeds 128..1159), one cosine
# 1e-3 -> 1e-4. DATA_V3: `mkdir $DATA_V3 && ln $DATA_V2/* $DATA_V3/ && steam-jax data --out $DATA_V3
# --budget 100000000 --max-shards 258 --maps-per-shard 4`. Only by name.
if [[ " $ARMS " == *" 2l64d2 "* ]]; then
  DATA_V3=${DATA_V3:?the 2l64d2 arm needs DATA_V3, the v2 shards grown to 258 (see above)}
  run=$RUNS/2l64d2; stop=$(( STOP * 10 ))
  resume=(); [ -f "$run/train_state.msgpack" ] && resume=(--resume)
  python -m steam_jax.cli train --data "$DATA_V3" --val "$DATA/val" --out "$run" --n-layer 2 --n-head 2 --n-embd 64 \
      --batch-size 64 --micro-batch 32 --dtype bfloat16 --max-iters 24000 --warmup-iters 30 --lr 1e-3 \
      --stop-step "$stop" --quiet "${resume[@]}"
  if [ "$stop" -ge 24000 ]; then
    python experiments/eval/gpt_learning_curve.py --out "$OUT" --checkpoint "2l64d2-24000=$run/policy.msgpack"
  fi
fi
