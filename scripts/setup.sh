#!/usr/bin/env bash
# Create .venv (if missing) and install the project with every extra the tests and demos need.
# torch is pinned to 2.13.0: the CPU wheel on disk; any looser spec downloads a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[ros,rl,ray,dev]"
.venv/bin/python -c "import torch, taichi, rclpy; assert torch.__version__.startswith('2.13.0'), torch.__version__" \
  2>&1 | grep -v '^\[Taichi\]' || true
