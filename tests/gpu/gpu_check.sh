#!/usr/bin/env bash
# GPU check of the CUDA backend, for a bare machine with an NVIDIA GPU and the working tree
# (the device README: run from the repo root, e.g. `bash tests/gpu/gpu_check.sh`).
# Uses the machine's python3 (it has torch with CUDA, numpy, scipy, numba, cuda-bindings);
# wheels in .whl/ (carried with the tree) are installed first when present.
# Steps: NVRTC compile of the variants it runs (cached per run), point sampling vs the numpy
# evaluator, CUDA vs CPU images, fused kernel vs PyTorch fp32/fp16, 1024² DVR frame times.
# Budget ~8 minutes; exit status 1 when a correctness threshold is missed.
set -euo pipefail
cd "$(dirname "$0")/../.."
export PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
if compgen -G ".whl/*.whl" > /dev/null; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/neuvol-site .whl/*.whl
  export PYTHONPATH=/tmp/neuvol-site${PYTHONPATH:+:$PYTHONPATH}
fi
# `import neuvol` maps to the repo root (pyproject package-dir), without installing it.
mkdir -p /tmp/neuvol-pkg && ln -sfn "$PWD" /tmp/neuvol-pkg/neuvol
export PYTHONPATH=/tmp/neuvol-pkg${PYTHONPATH:+:$PYTHONPATH}
export NEUVOL_CACHE_DIR=${NEUVOL_CACHE_DIR:-/tmp/neuvol-cuda-cache}
export OUT=${OUT:-/tmp/neuvol-gpu-check}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
"$PY" -c "import numpy, cuda.bindings, torch; print('numpy', numpy.__version__, 'cuda-bindings', cuda.bindings.__version__, 'torch', torch.__version__, 'cuda', torch.cuda.is_available())"
exec timeout 540 "$PY" tests/gpu/gpu_check.py
