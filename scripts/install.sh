#!/usr/bin/env bash
# Create .venv (if missing) and install solnav-pipeline with every extra, editable.
# torch: the CPU build. pip finds torch==2.13.0+cpu on machines that carry it in pip's find-links; elsewhere
# install a CPU torch first (pip install torch --index-url https://download.pytorch.org/whl/cpu) or set
# TORCH_SPEC. habitat-sim is not installed here (conda; see README).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# shellcheck disable=SC1091
. .venv/bin/activate
export PIP_DISABLE_PIP_VERSION_CHECK=1
python -c "import torch" 2>/dev/null || pip install -q "${TORCH_SPEC:-torch==2.13.0}"
pip install -q -e '.[all,test]'
