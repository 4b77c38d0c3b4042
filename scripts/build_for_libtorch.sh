#!/usr/bin/env bash
# Builds the `dice` binary against another libtorch than the project's (issue #12): for a
# machine that has its own PyTorch (say 2.11 with CUDA on a GPU machine with no package
# registry), where the project's torch 2.15 wheel (4 GB with its CUDA libraries) cannot go.
#
#   bash scripts/build_for_libtorch.sh TORCH_DIR [OUT]
#
# TORCH_DIR is a PyTorch install's `torch/` folder (site-packages/torch, with include/ and
# lib/) or an unpacked libtorch; get one of the target's version here with
#   python3 -m venv /tmp/t && /tmp/t/bin/pip install --no-deps torch==2.11.0
# OUT (default target/libtorch/dice) receives the stripped binary, about 13 MB: small
# enough to carry to the other machine, where it runs against that machine's own torch:
#   LD_LIBRARY_PATH=$(python3 -c 'import torch, os; print(os.path.dirname(torch.__file__))')/lib \
#       ./dice --version
# (bench/gpu.sh does that). It is linked against libtorch_cuda when TORCH_DIR has it, so
# `--device cuda` works there. tch's C++ wrappers of ops that TORCH_DIR's libtorch lacks are
# replaced by errors (scripts/patch_torch_sys.py; the engine uses none of them), through a
# cargo patch given on the command line: Cargo.toml and Cargo.lock are left as they were.
# About 20 minutes on 2 cores (a separate target folder, target/libtorch/build).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

torch=${1:?usage: build_for_libtorch.sh TORCH_DIR [OUT]}
out=${2:-target/libtorch/dice}
torch=$(cd "$torch" && pwd)
[[ -d $torch/include/torch && -d $torch/lib ]] || {
  echo "TORCH_DIR $torch: expected include/torch and lib/ in it" >&2; exit 1; }
build=target/libtorch/build
patched=$PWD/target/libtorch/torch-sys
mkdir -p "$build" "$(dirname "$out")"

python3 scripts/patch_torch_sys.py --libtorch "$torch" --out "$patched"

# The patch rewrites Cargo.lock's torch-sys source; the project's lock file is put back.
lock=$(mktemp)
cp Cargo.lock "$lock"
trap 'cp "$lock" Cargo.lock; rm -f "$lock"' EXIT
env -u LIBTORCH_USE_PYTORCH LIBTORCH="$torch" LIBTORCH_BYPASS_VERSION_CHECK=1 \
  cargo build --release -p dice-cli --bin dice --target-dir "$build" \
  --config "patch.crates-io.torch-sys.path=\"$patched\""
strip -o "$out" "$build/release/dice"
echo "built $out against $torch ($(du -h "$out" | cut -f1))"
