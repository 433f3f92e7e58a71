#!/usr/bin/env bash
# One job of the GPU study (bench/study_drive.py plans the jobs and files what comes back):
# build the extension, regenerate the photographic synthetic data from its seed, continue run
# RUN from its packed checkpoint (or start it), train to its next step target or until the
# wall-clock limit, evaluate on the held-out synthetic scenes and the DeMoN samples, and write
# everything flat into $OUT (at most 7 files, each under 16 MiB):
#   checkpoint.<i>of<n>.pt  the packed stage-1 checkpoint (nassd.training.compact_checkpoint), or for a
#                           stage-2 run model.<i>of<n>.pt: its bf16 weights (stage 2 cannot resume)
#   result.json             setting, seed, steps, card, commit, timings, metrics per data set/region
#   logs.tar.gz             train_log.csv, val_log.csv, config.yaml, eval per_image.csv, job.log
#
#   bash bench/study_job.sh RUN SETTING SEED TOTAL_STEPS JOB_STEPS
# SETTING: a (depth only), b (+ NNet, lambda_n = 3), c (stage 2 on b's stage-1 weights, carried
# as .device_data/study/RUN/init.*). Carried inputs: .device_data/study/RUN/ (packed checkpoint),
# .device_data/textures (the photos), .device_data/demon_samples. NASSD_COMMIT names the commit.
# Scale switches (the CPU test runs it tiny): STUDY_SIZE (HxW, default 240x320), STUDY_SCENES
# (600), STUDY_CONFIG (a YAML of extra settings, e.g. a small model), STUDY_PLANES (64),
# STUDY_BATCH (3), STUDY_LOADERS (data loader processes, 6), STUDY_DEVICE (auto),
# STUDY_WALL (seconds for the whole job, default 540), STUDY_RESERVE (seconds kept for
# evaluation and packing, default 90), STUDY_BUILD=0 (use the extension already built),
# STUDY_WORK (the job's scratch and data, default build/study), STUDY_CARRIED (the carried
# runs' folders, default .device_data/study; study_drive.py --carried).
set -uo pipefail
START=$SECONDS
cd "$(dirname "$0")/.."
RUN=${1:?usage: study_job.sh RUN SETTING SEED TOTAL_STEPS JOB_STEPS}
SETTING=${2:?setting a, b or c}
SEED=${3:?seed}
TOTAL=${4:?total steps of the run}
JOB_STEPS=${5:?steps of this job}
case "$SETTING" in a|b|c) ;; *) echo "SETTING must be a, b or c, got $SETTING" >&2; exit 2 ;; esac
[[ "$RUN" =~ ^[A-Za-z0-9_-]+$ ]] || { echo "RUN must be letters, digits, _ or -: $RUN" >&2; exit 2; }
OUT=${OUT:-$PWD/build/study_out}
mkdir -p "$OUT"
PY=${PYTHON:-$(command -v python || command -v python3)}
export PYTHONPATH="$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
[ -d .device_data/textures ] && export NASSD_TEXTURE_DIR="$PWD/.device_data/textures"
SCRATCH=${STUDY_WORK:-build/study}
WORK=$SCRATCH/$RUN
CARRIED=${STUDY_CARRIED:-.device_data/study}/$RUN
SIZE=${STUDY_SIZE:-240x320}
LOG=$WORK/job.log
rm -rf "$WORK" && mkdir -p "$WORK"
exec > >(tee -a "$LOG") 2>&1
nassd() { "$PY" -m nassd.cli "$@"; }
elapsed() { echo $((SECONDS - START)); }

# The data are written while the extension builds (both take about a minute on 16 cores).
echo "== $(elapsed) s: data"
nassd synth "$SCRATCH/data" --scenes "${STUDY_SCENES:-600}" --views 3 --height "${SIZE%x*}" \
  --width "${SIZE#*x}" --seed 0 --textures photo --workers "$(nproc)" &
SYNTH=$!
if [ "${STUDY_BUILD:-1}" != 0 ]; then
  # bench/gpu.sh builds for sm_90 and checks that the module loads with CUDA; its own files stay
  # out of $OUT (they would crowd the return limit).
  OUT=$PWD/build/study_build GPU_TESTS=0 GPU_BENCH=0 bash bench/gpu.sh || { echo "build failed"; kill "$SYNTH"; exit 1; }
fi
wait "$SYNTH" || { echo "nassd synth failed"; exit 1; }
echo "== $(elapsed) s: data written"

# No activation checkpointing: 320x240 B=3 needs about 10 GiB without it, and recomputation
# would cost about a fifth of every step.
ARGS=(--dataset synthetic --data-path "$SCRATCH/data" --num-sources 2 --crop "$SIZE"
      --batch-size "${STUDY_BATCH:-3}" --planes "${STUDY_PLANES:-64}" --mindepth 0.5
      --workers "${STUDY_LOADERS:-6}" --seed "$SEED"
      --set "data.scale_range=[1.0, 1.15]" --no-checkpoint-activations --ckpt-every 250 --keep-last 1 --log-every 25
      --val-every 250 --set val_samples=60 --device "${STUDY_DEVICE:-auto}"
      --out-dir "$WORK/run" --no-progress)
[ -n "${STUDY_CONFIG:-}" ] && ARGS+=(--config "$STUDY_CONFIG")
START_STEP=0
case "$SETTING" in
  a) ARGS+=(--set model.with_nnet=false) ;;
  c) "$PY" -c "from nassd.training.compact_checkpoint import unpack_checkpoint as u; u('$CARRIED', '$WORK/init.pt', 'init')" \
       || { echo "setting c needs $CARRIED/init.*of*.pt (study_drive.py stage2-init)"; exit 1; }
     START_STEP=$("$PY" -c "import torch; print(torch.load('$WORK/init.pt', weights_only=True)['step'])")
     ARGS+=(--stage 2 --init-from "$WORK/init.pt") ;;
esac
if [ "$SETTING" != c ] && ls "$CARRIED"/checkpoint.*of*.pt >/dev/null 2>&1; then
  "$PY" -c "from nassd.training.compact_checkpoint import unpack_checkpoint as u; u('$CARRIED', '$WORK/resume.pt')" || exit 1
  START_STEP=$("$PY" -c "import torch; print(torch.load('$WORK/resume.pt', weights_only=True)['step'])")
  ARGS+=(--resume "$WORK/resume.pt")
fi
# In the run's steps; a stage-2 run counts from the stage-1 step it starts at, and cannot
# resume (compact_checkpoint.py), so it trains to the end in this job.
TARGET=$(( START_STEP + JOB_STEPS < TOTAL ? START_STEP + JOB_STEPS : TOTAL ))
STEPS=$TARGET
if [ "$SETTING" = c ]; then TARGET=$TOTAL; STEPS=$((TOTAL - START_STEP)); fi
BUDGET=$(( ${STUDY_WALL:-540} - $(elapsed) - ${STUDY_RESERVE:-90} ))
echo "== $(elapsed) s: train $RUN ($SETTING, seed $SEED) from step $START_STEP to $TARGET, budget ${BUDGET} s"
[ "$BUDGET" -gt 10 ] || { echo "no time left to train"; exit 1; }
TRAIN_START=$SECONDS
nassd train "${ARGS[@]}" --steps "$STEPS" --time-budget "$BUDGET" || exit 1
TRAIN_SECONDS=$((SECONDS - TRAIN_START))
CKPT=$(ls "$WORK"/run/checkpoints/step_*.pt | sort | tail -1)

echo "== $(elapsed) s: evaluate $CKPT"
EVAL=(--data "synthetic=$SCRATCH/data")
[ -d .device_data/demon_samples ] && EVAL+=(--data "demon=.device_data/demon_samples")
nassd evaluate --checkpoint "$CKPT" "${EVAL[@]}" --size "$SIZE" --batch-size 4 --no-progress \
  --device "${STUDY_DEVICE:-auto}" --out-dir "$WORK/eval" || exit 1

echo "== $(elapsed) s: pack"
rm -f "$OUT"/checkpoint.*of*.pt "$OUT"/model.*of*.pt
if [ "$SETTING" = c ]; then
  "$PY" -c "
from nassd.training.compact_checkpoint import export_model, pack_checkpoint
export_model('$CKPT', '$WORK/model.pt', 'bf16', '${NASSD_COMMIT:-unknown}', max_bytes=None)
pack_checkpoint('$WORK/model.pt', '$OUT', 'model')" || exit 1
else
  "$PY" -c "from nassd.training.compact_checkpoint import pack_checkpoint; pack_checkpoint('$CKPT', '$OUT')" || exit 1
fi
"$PY" bench/study_result.py --run "$RUN" --setting "$SETTING" --seed "$SEED" --total "$TOTAL" \
  --start-step "$START_STEP" --checkpoint "$CKPT" --metrics "$WORK/eval/metrics.json" \
  --train-seconds "$TRAIN_SECONDS" --job-seconds "$(elapsed)" --commit "${NASSD_COMMIT:-unknown}" \
  --size "$SIZE" --out "$OUT/result.json" || exit 1
cp "$WORK"/run/train_log.csv "$WORK"/run/config.yaml "$WORK"/eval/per_image.csv "$WORK"/ 2>/dev/null
cp "$WORK"/run/val_log.csv "$WORK"/ 2>/dev/null
echo "== $(elapsed) s: done"
tar -czf "$OUT/logs.tar.gz" -C "$WORK" $(cd "$WORK" && ls train_log.csv val_log.csv config.yaml per_image.csv job.log 2>/dev/null)
ls -l "$OUT"
