#!/usr/bin/env bash
# Idempotent set-up: system library for open3d, a virtual environment in .venv, the CPU build
# of torch on machines without an NVIDIA GPU (a bare `torch` requirement would pull a multi-GB
# CUDA build), then monojsg itself (editable) with its test tools.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
TORCH_CPU_VERSION="${MONOJSG_TORCH_VERSION:-2.13.0}"

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing libusb-1.0-0 (needed by open3d)"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
VPY="$ROOT/.venv/bin/python"

stamp_src="$(cat pyproject.toml setup.py scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f .venv/.setup-stamp ] && [ "$(cat .venv/.setup-stamp)" = "$stamp_src" ]; then
  exit 0
fi

if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "[setup] NVIDIA GPU found: installing the default (CUDA) torch build"
    "$VPY" -m pip install -q torch
  else
    echo "[setup] no GPU: installing the CPU build torch==$TORCH_CPU_VERSION"
    "$VPY" -m pip install -q "torch==$TORCH_CPU_VERSION"
  fi
fi
echo "[setup] installing monojsg and its dependencies"
"$VPY" -m pip install -q -e ".[dev]"
echo "$stamp_src" > .venv/.setup-stamp
echo "[setup] done: $("$VPY" -c 'import torch, monojsg; print("monojsg", monojsg.__version__, "torch", torch.__version__)')"
