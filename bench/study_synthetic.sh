#!/usr/bin/env bash
# Does normal assistance help? (a) depth only, (b) + NNet, (c) (b) + consistency module and L_c,
# trained with the same steps on one seeded synthetic split, once per training seed, and
# evaluated on its held-out scenes (overall and per planar/textureless region) and on DeMoN
# samples. The small configuration of `nassd demo` (CPU scale by default).
#   bash bench/study_synthetic.sh OUT_DIR [STEPS] [DEMON_DIR]
# (c) is (b)'s checkpoint at 2/3 of STEPS plus STEPS/3 steps of stage 2: the same total, and
# the same seed as the (b) it starts from, so each seed gives one paired (a, b, c).
# Environment: SEEDS (training seeds, default "0 1 2 3"), TEXTURES (solid or photo, default
# solid), SIZE (default 64x96), NASSD (the command, default nassd). Every run is kept and skipped
# when its last checkpoint is there, so a stopped study resumes at the run it was in.
# Then: python bench/study_table.py OUT_DIR (mean, spread and the paired differences per seed).
set -euo pipefail
OUT=${1:?usage: study_synthetic.sh OUT_DIR [STEPS] [DEMON_DIR]}
STEPS=${2:-600}
DEMON=${3:-}
NASSD=${NASSD:-nassd}
SEEDS=${SEEDS:-0 1 2 3}
TEXTURES=${TEXTURES:-solid}
SIZE=${SIZE:-64x96}
mkdir -p "$OUT"
cat >"$OUT/model.yaml" <<YAML
model: {num_planes: 32, mindepth: 0.5, feature_channels: 16, feature_base: 8,
        feature_blocks: [1, 1, 1, 1], volume_channels: 8, context_widths: [16, 16, 16, 16, 16, 16],
        nnet_channels: 8, nnet_widths: [16, 16, 16, 16, 16, 16]}
data: {dataset: synthetic, path: $OUT/data, num_sources: 2, batch_size: 2, jitter: false}
optim: {lr: 0.001}
YAML
[ -f "$OUT/data/train.txt" ] || $NASSD synth "$OUT/data" --scenes 24 --height "${SIZE%x*}" \
  --width "${SIZE#*x}" --seed 0 --textures "$TEXTURES"
step_file() { printf '%s/%s/checkpoints/step_%08d.pt' "$OUT" "$1" "$2"; }
train() {  # NAME SEED STEPS [extra flags]
  local name=$1 seed=$2 steps=$3
  shift 3
  [ -f "$(step_file "$name" "$steps")" ] && return 0
  $NASSD train --config "$OUT/model.yaml" --seed "$seed" --steps "$steps" --ckpt-every $((STEPS / 6)) \
    --keep-last 3 --out-dir "$OUT/$name" --no-progress "$@"
}
evaluate() {  # NAME STEP
  local data=(--data "synthetic=$OUT/data")
  [ -f "$OUT/eval_$1/metrics.json" ] && return 0
  [ -n "$DEMON" ] && data+=(--data "demon=$DEMON")
  $NASSD evaluate --checkpoint "$(step_file "$1" "$2")" "${data[@]}" --size "$SIZE" --no-progress \
    --out-dir "$OUT/eval_$1"
}
for seed in $SEEDS; do
  train "a_seed$seed" "$seed" "$STEPS" --set model.with_nnet=false
  evaluate "a_seed$seed" "$STEPS"
  train "b_seed$seed" "$seed" "$STEPS"
  evaluate "b_seed$seed" "$STEPS"
  train "c_seed$seed" "$seed" $((STEPS / 3)) --stage 2 --init-from "$(step_file "b_seed$seed" $((2 * STEPS / 3)))"
  evaluate "c_seed$seed" $((STEPS / 3))
done
