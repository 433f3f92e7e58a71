# Sourced (with PY and PYTHONPATH set) by the scripts that train the shipped model's
# architecture: DEMO_SETS, the `nassd train --set` flags of DEMO_MODEL
# (python/nassd/training/demo.py), the one place that architecture is written down.
mapfile -t DEMO_SETS < <("$PY" -c "
import json
from nassd.training.demo import DEMO_MODEL
for key, value in DEMO_MODEL.items():
    print('--set')
    print(key + '=' + json.dumps(value, separators=(',', ':')))")
[ "${#DEMO_SETS[@]}" -gt 0 ] || { echo "could not read DEMO_MODEL with $PY" >&2; exit 1; }
