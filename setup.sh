#!/usr/bin/env bash
# Creates .venv (if missing) and installs gedisc-jax with its pinned dependencies and test extras, plus the
# CUDA build of jax when an NVIDIA GPU answers nvidia-smi.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
extras=dev
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  extras=dev,cuda  # an NVIDIA GPU answers: jax with its CUDA 12 plugin (pyproject.toml's cuda extra)
fi
echo "installing gedisc-jax[$extras] into .venv"
.venv/bin/python -m pip install -q -e ".[$extras]"
