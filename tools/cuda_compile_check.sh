#!/usr/bin/env bash
# Compiles the CUDA kernels on a machine without a GPU, to see compile errors before device time.
# Needs a second Python environment whose torch is a CUDA build (CUDA_PYTHON, default
# .venv-cuda/bin/python) and the matching CUDA toolkit (CUDA_HOME, default /usr/local/cuda).
# The module is built in build/cuda-check and not copied next to the sources: it would not load
# beside a CPU torch.
set -euo pipefail
cd "$(dirname "$0")/.."
CUDA_PYTHON=${CUDA_PYTHON:-.venv-cuda/bin/python}
CUDA_HOME=${CUDA_HOME:-/usr/local/cuda}
# The environment's own cmake first: the C++20 CUDA dialect needs a newer cmake than some systems'.
export PATH="$(dirname "$(command -v "$CUDA_PYTHON")"):$PATH" CUDA_HOME
COPY=0 BUILD_DIR=${BUILD_DIR:-build/cuda-check} PYTHON="$CUDA_PYTHON" NASSD_WITH_CUDA=1 \
  TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0} \
  NASSD_CMAKE_ARGS="-DCUDA_TOOLKIT_ROOT_DIR=$CUDA_HOME ${NASSD_CMAKE_ARGS:-}" bash tools/dev_build.sh
