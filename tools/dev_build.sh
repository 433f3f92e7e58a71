#!/usr/bin/env bash
# Developer build: compiles nassd_ext/_C in build/dev and copies it next to the Python sources,
# so `PYTHONPATH=.:python` runs the working tree without an install. Uses the python on PATH
# (or $PYTHON). Users install with `pip install --no-build-isolation .` instead.
# COPY=0 compiles only (e.g. a CUDA build checked for compile errors on a machine without a GPU,
# whose module would not load beside the CPU torch there).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
BUILD=${BUILD_DIR:-build/dev}
mkdir -p "$(dirname "$BUILD")"
cmake -S . -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE="$(command -v "$PY")" \
  ${NASSD_CMAKE_ARGS:-} >"$BUILD.configure.log" 2>&1 || { cat "$BUILD.configure.log"; exit 1; }
cmake --build "$BUILD" -j "${JOBS:-2}"
if [ "${COPY:-1}" = 0 ]; then
  echo "built $(ls "$BUILD"/_C*.so) (not copied: COPY=0)"
else
  cp "$BUILD"/_C*.so nassd_ext/
  echo "built $(ls nassd_ext/_C*.so)"
fi
