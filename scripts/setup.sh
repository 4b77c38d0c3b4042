#!/usr/bin/env bash
# Set-up on a fresh machine: the project venv with libtorch (PyPI torch==2.15.0) and the
# Python package `dice_rl` (editable, with its test extras: grpcio, gymnasium, mujoco==3.3.7,
# pytest), then a release build of `dice` linked against libtorch (rpath baked in: nothing
# to export at run time).
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.15.0')" 2>/dev/null; then
  .venv/bin/pip install --quiet --upgrade pip
  .venv/bin/pip install --quiet torch==2.15.0 numpy
fi
# mujoco 4.x breaks robosuite 1.5.2: the pin rides along as a constraint.
.venv/bin/pip install --quiet -e "clients/python[test]" "mujoco==3.3.7"

export PATH="$PWD/.venv/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
cargo build --release --locked
echo "built ${CARGO_TARGET_DIR:-target}/release/dice"
