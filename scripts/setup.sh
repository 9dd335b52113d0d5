#!/usr/bin/env bash
# Create .venv (Python 3.11) and install the project from a lock file (exact versions, sha256
# of every file: pip --require-hashes). Idempotent: does nothing when the venv already holds
# this lock (a stamp in .venv records the lock's sha256).
#
#   bash scripts/setup.sh            # requirements/test.lock: everything (tests, importers, bench)
#   bash scripts/setup.sh serve      # requirements/serve.lock: what `lamp serve` needs (scripts/run.sh)
#
# torch: the locks pin PyPI's torch 2.14.1 / torchvision 0.29.1. On Linux x86_64 that wheel is a
# CUDA build: with its nvidia-* libraries about 5.5 GB in the venv (a machine whose pip has a
# local wheel directory takes them from disk). For the CPU-only build, point LAMP_TORCH_INDEX at
# a wheel index that has it, e.g. LAMP_TORCH_INDEX=https://download.pytorch.org/whl/cpu: torch
# and torchvision then come from there (same versions, not hash-checked: that index's files are
# not in the lock) and the rest of the lock is installed without the CUDA libraries.
# Refresh the locks: bash scripts/lock.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
set_name="${1:-${LAMP_INSTALL:-test}}"
case "$set_name" in
  test|serve) ;;
  *) echo "setup.sh: unknown install set '$set_name' (test or serve)" >&2; exit 2 ;;
esac
lock="requirements/$set_name.lock"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
torch_index="${LAMP_TORCH_INDEX:-}"
stamp() { echo "$(cat "requirements/$1.lock" pyproject.toml | sha256sum | cut -d' ' -f1) torch=${torch_index:-pypi}"; }
# Already installed from this lock (the test set includes the serve set): nothing to do.
if [ "$(cat ".venv/.lamp-$set_name.lock" 2>/dev/null)" = "$(stamp "$set_name")" ] \
   || { [ "$set_name" = serve ] && [ "$(cat .venv/.lamp-test.lock 2>/dev/null)" = "$(stamp test)" ]; }; then
  exit 0
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
python -m pip install -q --require-hashes -r requirements/pip.lock  # pip itself first (locked too)
if [ -n "$torch_index" ]; then
  echo "setup.sh: torch 2.14.1 / torchvision 0.29.1 from $torch_index, then $lock without the torch stack"
  python -m pip install -q --index-url "$torch_index" torch==2.14.1 torchvision==0.29.1
  rest="$(mktemp)"
  trap 'rm -f "$rest"' EXIT
  python scripts/lock_without_torch.py "$lock" >"$rest"
  python -m pip install -q --require-hashes --no-deps -r "$rest"
else
  if python -c "import torch, sys; sys.exit(0 if torch.__version__.split('+')[0] == '2.14.1' else 1)" 2>/dev/null; then
    echo "setup.sh: installing $lock (torch $(python -c 'import torch; print(torch.__version__)') already in .venv)"
  else
    echo "setup.sh: installing $lock, with PyPI's torch 2.14.1 (on Linux x86_64 a CUDA build, about 5.5 GB" \
         "with its nvidia-* libraries; set LAMP_TORCH_INDEX to a CPU wheel index for the CPU-only build)"
  fi
  python -m pip install -q --require-hashes -r "$lock"
fi
# The project itself, editable, from this tree (its dependencies are all in the lock).
python -m pip install -q --no-deps --no-build-isolation -e .
python -m pip check >/dev/null || { python -m pip check >&2; exit 1; }
stamp "$set_name" >".venv/.lamp-$set_name.lock"
echo "setup.sh: done ($lock)"
