#!/usr/bin/env bash
# Which width of the CPU model gives the best accuracy per CPU hour (issue 35): the recipe of
# bench/train_cpu_model.sh (same data, crops, batch, schedule) from scratch at three widths, run
# side by side with one thread each for the same wall time, so each gets the same CPU time; then
# all three scored on the held-out synthetic views and the DeMoN samples.
#
#   bash bench/width_study.sh WORK [SECONDS]
# WORK holds the data (made once, shared) and one folder per width; SECONDS is each run's budget
# (default 7200). Output: WORK/widths.json (bench/score_model.py; print it with
# bench/score_table.py). Run again on the same WORK, every run continues from its checkpoint for
# another SECONDS (train_cpu_model.sh resumes exactly).
# Widths: x1 is the shipped model's (feature_base 8, 0.1 M parameters); x1.5 and x2 scale every
# channel count by that factor.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:?usage: width_study.sh WORK [SECONDS]}
BUDGET=${2:-7200}
DEMON=${NASSD_SAMPLE_DATA:-data/demon_samples}
PY=${PYTHON:-$(command -v python || command -v python3)}
export PYTHONPATH="$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
declare -A WIDTHS=(
  [x1]=""
  [x1.5]="feature_channels=24 feature_base=12 volume_channels=12 context_widths=[24,24,24,24,24,24] nnet_channels=12 nnet_widths=[24,24,24,24,24,24]"
  [x2]="feature_channels=32 feature_base=16 volume_channels=16 context_widths=[32,32,32,32,32,32] nnet_channels=16 nnet_widths=[32,32,32,32,32,32]"
)
mkdir -p "$WORK"
[ -f "$WORK/data/train.txt" ] || "$PY" -m nassd.cli synth "$WORK/data" --scenes 300 --views 3 \
  --height 240 --width 320 --seed 0 --textures photo --workers "$(nproc)"
pids=()
for w in "${!WIDTHS[@]}"; do
  mkdir -p "$WORK/$w"
  ln -sfn ../data "$WORK/$w/data"
  OMP_NUM_THREADS=1 NASSD_MODEL_SETS="${WIDTHS[$w]}" NASSD_MODEL_OUT="$WORK/$w/model.pt" \
    NASSD_SCORE_JSON= bash bench/train_cpu_model.sh "$WORK/$w" "$BUDGET" > "$WORK/$w.log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
[ "$status" -eq 0 ] || { echo "a run failed: see $WORK/*.log" >&2; exit 1; }
"$PY" bench/score_model.py "$WORK/x1/model.pt" --against "x1.5=$WORK/x1.5/model.pt" \
  --against "x2=$WORK/x2/model.pt" --data "synthetic=$WORK/data" --data "demon=$DEMON" \
  --size 240x320 --json "$WORK/widths.json"
