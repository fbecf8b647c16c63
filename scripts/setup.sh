#!/usr/bin/env bash
# Idempotent set-up: system library for open3d, a virtual environment in .venv, the CPU build
# of torch on machines without an NVIDIA GPU (a bare `torch` requirement would pull a multi-GB
# CUDA build), then monojsg itself (editable) with its test tools.
#
# Each step prints one line saying what it installs and from where, then the installer's own
# output (pip's "Collecting … / Downloading …" lines, so minutes of work are never silent); the
# last line gives the time taken. Steps already done are skipped with a line saying so.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
TORCH_CPU_VERSION="${MONOJSG_TORCH_VERSION:-2.13.0}"
T0=$SECONDS

say() { echo "[setup] $*"; }
elapsed() {
  local s=$((SECONDS - T0))
  if [ "$s" -ge 60 ]; then echo "$((s / 60)) min $((s % 60)) s"; else echo "$s s"; fi
}

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  say "1/4 libusb-1.0-0 (the system library open3d loads) with apt-get, from the system's package sources"
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -q && $SUDO apt-get install -y -q libusb-1.0-0
else
  say "1/4 libusb-1.0-0 (needed by open3d): already on the system"
fi

if [ ! -x .venv/bin/python ]; then
  say "2/4 a virtual environment in .venv with $("$PY" --version 2>&1) ($(command -v "$PY"))"
  "$PY" -m venv .venv
else
  say "2/4 virtual environment .venv: already there ($(.venv/bin/python --version 2>&1))"
fi
VPY="$ROOT/.venv/bin/python"

# Where pip takes packages from: its default index unless pip's configuration or environment names others.
pip_sources() {
  local cfg
  cfg="$("$VPY" -m pip config list 2>/dev/null | sed -nE "s/^[^.]*\.(index-url|extra-index-url|find-links)='(.*)'$/\1 \2/p" \
    | sort -u | paste -sd ';' - | sed 's/;/; /g')"
  if [ -z "$cfg" ] || ! printf '%s' "$cfg" | grep -q '^index-url\|; index-url'; then
    cfg="PyPI (pip's default index)${cfg:+; $cfg}"
  fi
  echo "$cfg"
}

stamp_src="$(cat pyproject.toml setup.py scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f .venv/.setup-stamp ] && [ "$(cat .venv/.setup-stamp)" = "$stamp_src" ]; then
  say "3/4 torch and 4/4 monojsg: .venv is up to date with pyproject.toml and setup.py (nothing to install)"
  say "done in $(elapsed)"
  exit 0
fi
SOURCES="$(pip_sources)"

if "$VPY" -c "import torch" >/dev/null 2>&1; then
  say "3/4 torch: already installed ($("$VPY" -c 'import torch; print(torch.__version__)'))"
elif command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  say "3/4 torch, the default (CUDA) build since an NVIDIA GPU is present, with pip from: $SOURCES"
  "$VPY" -m pip install torch
else
  # PyPI's Linux torch wheels bundle CUDA (gigabytes); PyTorch's own CPU index serves the +cpu build,
  # which pip prefers to PyPI's (a local version sorts above the plain one). It is used only when it
  # answers, so a machine without it (a mirror, an offline wheel folder) is not slowed by retries.
  TORCH_CPU_INDEX="${MONOJSG_TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}"
  if "$VPY" -c "import sys, urllib.request; urllib.request.urlopen(sys.argv[1].rstrip('/') + '/torch/', timeout=5)" \
      "$TORCH_CPU_INDEX" >/dev/null 2>&1; then
    say "3/4 torch==$TORCH_CPU_VERSION, the CPU build (no GPU here), with pip from: PyTorch's CPU index ($TORCH_CPU_INDEX); $SOURCES"
    "$VPY" -m pip install "torch==$TORCH_CPU_VERSION" --extra-index-url "$TORCH_CPU_INDEX"
  else
    say "3/4 torch==$TORCH_CPU_VERSION, the CPU build (no GPU here), with pip from: $SOURCES" \
        "(PyTorch's CPU index $TORCH_CPU_INDEX does not answer; set MONOJSG_TORCH_CPU_INDEX to another)"
    "$VPY" -m pip install "torch==$TORCH_CPU_VERSION"
  fi
  if [ "$("$VPY" -c 'import torch; print(torch.version.cuda is None)')" != "True" ]; then
    say "warning: pip's sources gave a CUDA build of torch (a large download this machine cannot use);" \
        "point MONOJSG_TORCH_CPU_INDEX at an index that serves torch==$TORCH_CPU_VERSION+cpu and rerun after 'rm -rf .venv'"
  fi
fi
say "4/4 monojsg (editable, this folder) and its dependencies with the dev extra (pyproject.toml), with pip from: $SOURCES"
"$VPY" -m pip install -e ".[dev]"
echo "$stamp_src" > .venv/.setup-stamp
say "done in $(elapsed): $("$VPY" -c 'import torch, monojsg; print("monojsg", monojsg.__version__, "torch", torch.__version__)') in .venv"
