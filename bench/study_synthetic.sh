#!/usr/bin/env bash
# Does normal assistance help? (a) depth only, (b) + NNet, (c) (b) + consistency module and L_c,
# trained with the same budget on one seeded synthetic split and evaluated on its held-out scenes
# (overall and per planar/textureless region) and on DeMoN samples; (a) and (b) again with a
# second seed for the spread. The small configuration of `nassd demo` (CPU scale by default).
#   bash bench/study_synthetic.sh OUT_DIR [STEPS] [DEMON_DIR]
# (c) is (b)'s checkpoint at 2/3 of STEPS plus STEPS/3 steps of stage 2: the same total.
set -euo pipefail
OUT=${1:?usage: study_synthetic.sh OUT_DIR [STEPS] [DEMON_DIR]}
STEPS=${2:-600}
DEMON=${3:-}
NASSD=${NASSD:-nassd}
SIZE=64x96
mkdir -p "$OUT"
cat >"$OUT/model.yaml" <<YAML
model: {num_planes: 32, mindepth: 0.5, feature_channels: 16, feature_base: 8,
        feature_blocks: [1, 1, 1, 1], volume_channels: 8, context_widths: [16, 16, 16, 16, 16, 16],
        nnet_channels: 8, nnet_widths: [16, 16, 16, 16, 16, 16]}
data: {dataset: synthetic, path: $OUT/data, num_sources: 2, batch_size: 2, jitter: false}
optim: {lr: 0.001}
YAML
[ -f "$OUT/data/train.txt" ] || $NASSD synth "$OUT/data" --scenes 24 --height 64 --width 96 --seed 0
train() {  # NAME SEED STEPS [extra flags]
  local name=$1 seed=$2 steps=$3
  shift 3
  [ -f "$OUT/$name/checkpoints/step_$(printf %08d "$steps").pt" ] && return 0
  $NASSD train --config "$OUT/model.yaml" --seed "$seed" --steps "$steps" --ckpt-every $((STEPS / 6)) \
    --keep-last 3 --out-dir "$OUT/$name" --no-progress "$@"
}
evaluate() {  # NAME
  local ckpt=$OUT/$1/checkpoints/step_$(printf %08d "$2").pt data=(--data "synthetic=$OUT/data")
  [ -n "$DEMON" ] && data+=(--data "demon=$DEMON")
  $NASSD evaluate --checkpoint "$ckpt" "${data[@]}" --size $SIZE --no-progress --out-dir "$OUT/eval_$1"
}
for seed in 0 1; do
  train "a_seed$seed" "$seed" "$STEPS" --set model.with_nnet=false
  train "b_seed$seed" "$seed" "$STEPS"
done
train c_seed0 0 $((STEPS / 3)) --stage 2 --init-from "$OUT/b_seed0/checkpoints/step_$(printf %08d $((2 * STEPS / 3))).pt"
for run in a_seed0 b_seed0 a_seed1 b_seed1; do evaluate "$run" "$STEPS"; done
evaluate c_seed0 $((STEPS / 3))
