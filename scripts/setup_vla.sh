#!/usr/bin/env bash
# VLA policies in their own venv, .venv-vla, for `dice_rl.vla_pi0` and `dice_rl.vla_openpi`
# (tests/python/test_vla_pi0.py drives it from the project venv):
#
#   - pi-zero-pytorch 0.5.17: a pi0-style model (a transformer over image, language and
#     joint-state tokens with a flow-matching action expert; random weights, any size).
#     Its opencv-python>=4.13 needs numpy>=2, which the project venv cannot take
#     (robosuite 1.5.2 pins numpy<2), hence the second venv. 0.5.17 imports
#     adam_atan2_pytorch without declaring it: adam-atan2-pytorch 0.4.1 is named here;
#   - openpi-client 0.1.2: the client of openpi's websocket policy server. It declares
#     numpy<2, which no opencv-python that pi-zero-pytorch accepts resolves beside, so it is
#     installed with --no-deps and its other requirements (dm-tree, msgpack, pillow,
#     websockets) are named here; its msgpack-numpy codec works on numpy 2 (the tests
#     round-trip arrays through it);
#   - torch 2.15.0 (the project venv's, and the `dice` binary's libtorch);
#   - the `dice_rl` client package without extras (editable).
#
# About 1.1 GB on disk of its own: torch 2.15.0 and its CUDA wheels are hard links to the
# project venv's (scripts/share_dists.py; 6.4 GB and a 3 GB download without one); about
# 1 min cold, seconds when present. Idempotent: a venv that already has the pinned
# packages is only re-linked to the checkout's dice_rl.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=.venv-vla
PI0=("pi-zero-pytorch==0.5.17" "adam-atan2-pytorch==0.4.1" "torch==2.15.0")
OPENPI="openpi-client==0.1.2"
OPENPI_DEPS=("dm-tree>=0.1.8" "msgpack>=1.0.5" "pillow>=9.0.0" "websockets>=11.0")

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --upgrade pip
fi
holds() { # holds VENV DIST VERSION: VENV holds exactly that version of DIST
  [ -x "$1/bin/python" ] && "$1/bin/python" -c \
    "import importlib.metadata as m, sys; sys.exit(m.version('$2') != '$3')" 2>/dev/null
}
has() { holds "$VENV" "$@"; } # has DIST VERSION: this venv holds it
# torch and its CUDA wheels come from the project venv as hard links when it has the same
# torch (5 GB shared instead of a 3 GB download and 5 GB more on disk).
if ! has torch 2.15.0 && holds .venv torch 2.15.0; then
  .venv/bin/python scripts/share_dists.py torch --to "$VENV"
fi
if ! has pi-zero-pytorch 0.5.17 || ! has adam-atan2-pytorch 0.4.1 || ! has torch 2.15.0; then
  "$VENV/bin/pip" install --quiet "${PI0[@]}"
fi
if ! has openpi-client 0.1.2; then
  "$VENV/bin/pip" install --quiet "${OPENPI_DEPS[@]}"
  "$VENV/bin/pip" install --quiet --no-deps "$OPENPI"
fi
# The base package only (grpcio, protobuf, gymnasium, numpy, tqdm); the pins ride along so
# that nothing moves.
"$VENV/bin/pip" install --quiet -e clients/python "${PI0[@]}"
check="import dice_rl, dice_rl.vla_pi0, dice_rl.vla_openpi, pi_zero_pytorch, openpi_client
import numpy, torch
print(torch.__version__, numpy.__version__)"
if ! out=$("$VENV/bin/python" -c "$check" 2>&1); then
  echo "setup_vla.sh: the VLA venv does not import:" >&2
  echo "$out" >&2
  exit 1
fi
read -r torch_v numpy_v <<<"${out##*$'\n'}"
echo "VLA venv ready: $VENV (torch $torch_v, numpy $numpy_v)"
