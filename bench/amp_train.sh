#!/usr/bin/env bash
# Does bf16 autocast training itself raise the normal term? The same short fine-tune twice, from
# the same weights on the same batches (same seed), once in float32 and once under bf16
# autocast; the per-step loss terms of both runs side by side.
#
#   bash bench/amp_train.sh WORK DATA INIT [STEPS] [DEVICE]
#
# WORK: a new folder for the two runs; DATA: a DeMoN-layout folder (`nassd synth ... --realism
# all`); INIT: the model to start from. Batch 4, lr 5e-4 after 50 warm-up steps, cosine over
# STEPS (40), the shipped architecture (bench/_demo_model.sh) with the kernels, as
# bench/gpu_model.sh trains it; DEVICE cpu (default) or cuda.
# Asked by bench/RESULTS.md, "Two more cycles on a GPU": the normal term of a bf16 run on an
# H100 started at twice that of the float32 run before it (0.121 against 0.054 at step 20).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 3 ] || { echo "usage: bash bench/amp_train.sh WORK DATA INIT [STEPS] [DEVICE]" >&2; exit 2; }
WORK=$1 DATA=$2 INIT=$3 STEPS=${4:-40} DEVICE=${5:-cpu}
PY=${PY:-python}
export PYTHONPATH="$PWD:$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
source bench/_demo_model.sh
mkdir -p "$WORK"
for amp in none bf16; do
  "$PY" -m nassd.cli train "${DEMO_SETS[@]}" --dataset synthetic --data-path "$DATA" \
    --num-sources 2 --batch-size 4 --amp "$amp" --lr 5e-4 --set optim.schedule=cosine \
    --set optim.warmup_steps=50 --steps "$STEPS" --log-every 1 --ckpt-every 100000 \
    --keep-last 1 --val-every 100000 --seed 0 --device "$DEVICE" --workers 1 --no-efficient \
    --no-checkpoint-activations --out-dir "$WORK/$amp" --no-progress --init-from "$INIT" \
    >"$WORK/$amp.log" 2>&1
done
"$PY" - "$WORK" <<'PY'
import csv, sys
from pathlib import Path
work = Path(sys.argv[1])
runs = {amp: list(csv.DictReader(open(work / amp / "train_log.csv"))) for amp in ("none", "bf16")}
print(f"{'step':>5} {'normal fp32':>12} {'normal bf16':>12} {'depth fp32':>11} {'depth bf16':>11}")
for a, b in zip(runs["none"], runs["bf16"]):
    print(f"{a['step']:>5} {float(a['normal']):12.4f} {float(b['normal']):12.4f} "
          f"{float(a['depth']):11.4f} {float(b['depth']):11.4f}")
for amp, rows in runs.items():
    n = [float(r["normal"]) for r in rows]
    print(f"{amp}: normal term mean {sum(n) / len(n):.4f} over {len(n)} steps, "
          f"first {n[0]:.4f}, last 10 {sum(n[-10:]) / len(n[-10:]):.4f}")
PY
