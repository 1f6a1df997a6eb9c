#!/usr/bin/env bash
# Make (or reuse) the project's virtual environment and install mavnav into it.
# The CPU torch wheel is pinned here, first, so that resolving the "torch>=" range in
# pyproject.toml never pulls a multi-GB CUDA build on a CPU-only machine.
#
# TORCH=cuda (make setup TORCH=cuda) installs the registry's default Linux build of the same
# torch version instead: that one is the CUDA build (with its nvidia-* libraries, several GB).
# "===" (arbitrary equality) matches that version string exactly, so a CPU wheel of the same
# version ("2.13.0+cpu", which "==" would accept) is never taken for it. A CPU torch already in
# the environment is replaced.
#
# TORCH_DRY_RUN=FILE only resolves the chosen torch build (pip --dry-run --report FILE, no
# dependencies) and stops: nothing is installed or upgraded (tests/test_setup.py).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
TORCH=${TORCH:-cpu}
TORCH_VERSION=2.13.0
case "$TORCH" in
  cpu) TORCH_REQ="torch==$TORCH_VERSION" ;;
  cuda) TORCH_REQ="torch===$TORCH_VERSION" ;;
  *) echo "TORCH=$TORCH: expected cpu or cuda" >&2; exit 2 ;;
esac
if [ -n "${TORCH_DRY_RUN:-}" ]; then
  PIPPY="$VENV/bin/python"
  [ -x "$PIPPY" ] || PIPPY="$PY"
  exec "$PIPPY" -m pip install --dry-run --report "$TORCH_DRY_RUN" --ignore-installed --no-deps \
    --only-binary=:all: --progress-bar off "$TORCH_REQ"
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
if [ "$TORCH" = cuda ]; then
  if "$VENV/bin/python" -c "import sys, torch; sys.exit(0 if torch.version.cuda else 1)" 2>/dev/null; then
    :  # a CUDA build is there already
  else
    "$VENV/bin/python" -m pip uninstall -q -y torch 2>/dev/null || true
    "$VENV/bin/python" -m pip install -q "$TORCH_REQ"
    "$VENV/bin/python" -c "import torch; assert torch.version.cuda, 'torch ' + torch.__version__ + ' has no CUDA'"
  fi
elif ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q "$TORCH_REQ"
fi
"$VENV/bin/python" -m pip install -q -e ".[dev]"
echo "mavnav environment ready in $VENV (torch: $TORCH)"
