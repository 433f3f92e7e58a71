#!/usr/bin/env bash
# The first stage of the small model that models/nassd_synthetic_bf16.pt holds (the second:
# GM_INIT=<this model> bash bench/gpu_model.sh, a fine-tune on a GPU; until the GPU study ships
# its full-width one, bench/study_drive.py ship): the architecture of `nassd demo` (DEMO_MODEL in
# python/nassd/training/demo.py: 32 planes from 0.5 m, feature_base 8), trained on the CPU on
# photographic synthetic scenes, exported in bf16 and scored against its untrained self.
#
#   bash bench/train_cpu_model.sh WORK [SECONDS]
# WORK holds the data (300 scenes of 3 views at 240x320, seed 0) and the run; SECONDS is the
# training time budget (default 5700: about 5000 steps on a 2-core VM). Then:
#   models/nassd_synthetic_bf16.pt   the last checkpoint's weights in bf16, its config, the commit
#   bench/results/cpu-model.json     trained vs untrained, synthetic test scenes and DeMoN samples
# NASSD_REALISM passes --realism to `nassd synth` (default none: the data of the shipped model;
# e.g. all, or lights,photometric). NASSD_COMMIT names the commit (default: git rev-parse --short
# HEAD). The steps done within the time budget depend on the machine; the file records them.
# Fine-tuning: NASSD_INIT_FROM=MODEL starts from the weights of MODEL (a checkpoint or an exported
# model of this architecture, e.g. the shipped one) with a fresh optimizer, at NASSD_LR (default
# 1e-3, halved every 3000 steps). NASSD_MODEL_OUT and NASSD_SCORE_JSON move the two outputs (e.g.
# into WORK, for runs side by side; NASSD_SCORE_JSON set empty skips the scoring); NASSD_STEPS
# stops training at that step (default 20000) if the time budget has not stopped it first. The
# data seed is 0 in every case. NASSD_SCHEDULE=cosine (with NASSD_WARMUP steps of linear warm-up,
# default 0) anneals the rate from NASSD_LR to 0 at NASSD_STEPS instead of halving it.
# Run again on the same WORK, the script continues the run from its latest checkpoint (exactly:
# weights, optimizer, step, data order, RNG) for another SECONDS, then exports and scores the new
# last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:?usage: train_cpu_model.sh WORK [SECONDS]}
BUDGET=${2:-5700}
DEMON=${NASSD_SAMPLE_DATA:-data/demon_samples}
COMMIT=${NASSD_COMMIT:-$(git rev-parse --short HEAD)}
REALISM=${NASSD_REALISM:-none}
LR=${NASSD_LR:-1e-3}
STEPS=${NASSD_STEPS:-20000}
SCHEDULE=${NASSD_SCHEDULE:-step}
WARMUP=${NASSD_WARMUP:-0}
MODEL_OUT=${NASSD_MODEL_OUT:-models/nassd_synthetic_bf16.pt}
SCORE_JSON=${NASSD_SCORE_JSON-bench/results/cpu-model.json}
PY=${PYTHON:-$(command -v python || command -v python3)}
export PYTHONPATH="$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
nassd() { "$PY" -m nassd.cli "$@"; }
source bench/_demo_model.sh
# NASSD_MODEL_SETS: model settings over DEMO_MODEL's, e.g. "feature_base=16 volume_channels=16"
# (a wider model; the settings go into the exported file).
read -r -a EXTRA <<< "${NASSD_MODEL_SETS:-}"
SETS=("${DEMO_SETS[@]}")
for kv in ${EXTRA[@]+"${EXTRA[@]}"}; do SETS+=(--set "model.$kv"); done

[ -f "$WORK/data/train.txt" ] || nassd synth "$WORK/data" --scenes 300 --views 3 --height 240 \
  --width 320 --seed 0 --textures photo --realism "$REALISM" --workers "$(nproc)"
RESUME=()
compgen -G "$WORK/run/checkpoints/step_*.pt" > /dev/null && RESUME=(--resume)
[ -n "${NASSD_INIT_FROM:-}" ] && RESUME+=(--init-from "$NASSD_INIT_FROM")
# Crops of 128x160 keep the focal length of the 240x320 images (the model is run at 240x320);
# lr halves every 3000 steps (the "step" schedule).
nassd train "${SETS[@]}" --dataset synthetic --data-path "$WORK/data" --num-sources 2 \
  --crop 128x160 --batch-size 2 --lr "$LR" --set optim.schedule="$SCHEDULE" --set optim.step_size=3000 \
  --set optim.warmup_steps="$WARMUP" \
  --steps "$STEPS" --time-budget "$BUDGET" --log-every 50 --ckpt-every 500 --keep-last 2 \
  --val-every 1000 --set val_samples=30 --seed 0 --device cpu --out-dir "$WORK/run" --no-progress ${RESUME[@]+"${RESUME[@]}"}
CKPT=$(ls "$WORK"/run/checkpoints/step_*.pt | sort | tail -1)
mkdir -p "$(dirname "$MODEL_OUT")"
"$PY" -c "from nassd.training.compact_checkpoint import export_model as e; print(e('$CKPT', '$MODEL_OUT', 'bf16', '$COMMIT'))"
[ -z "$SCORE_JSON" ] || "$PY" bench/score_model.py "$MODEL_OUT" --data "synthetic=$WORK/data" \
  --data "demon=$DEMON" --size 240x320 --json "$SCORE_JSON"
