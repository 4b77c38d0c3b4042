#!/usr/bin/env bash
# Every test: set-up, formatting and lints (Rust and Python), the Rust unit and integration
# tests, then the Python tests. They drive the real `dice` binary over loopback gRPC, the
# real engine and real MuJoCo simulators; learning tests run on fixed seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# LIBERO (robosuite 1.4.0, mujoco 2.3.7) in its own venv `.venv-libero` for
# tests/python/test_libero.py: about 45 s cold (2.1 GB), 4 s when present.
bash scripts/setup_libero.sh
export DICE_REQUIRE_LIBERO=1
# pi-zero-pytorch and openpi-client (numpy 2) in `.venv-vla` for tests/python/test_vla_pi0.py:
# about 1 min cold (1.1 GB; torch is linked from the project venv), 10 s when present.
bash scripts/setup_vla.sh
export DICE_REQUIRE_VLA=1
# The disk left once everything is installed (a CI machine ran out of it once).
df -h . | tail -1

export PATH="$PWD/.venv/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
# The integration tests (Rust and Python) drive this binary, wherever cargo put it.
target_dir=${CARGO_TARGET_DIR:-target}
[[ $target_dir = /* ]] || target_dir="$PWD/$target_dir"
export DICE_BIN="${DICE_BIN:-$target_dir/release/dice}"
python scripts/check_layers.py
cargo fmt --all -- --check
cargo clippy --release --locked --all-targets -- -D warnings
# Two test threads on two cores; each test pins libtorch to one intra-op thread, so the
# OpenMP pools never oversubscribe the machine.
cargo test --release --locked -- --test-threads=2

ruff check clients/python tests/python bench scripts
ruff format --check clients/python tests/python bench scripts
# The platform wheel (the package + `dice`) in a fresh venv, outside the checkout: about
# 30 s (torch==2.15.0 and its CUDA wheels are linked in from the project venv).
bash scripts/test_wheel.sh
# pytest exits 5 when it collects nothing: that is a broken suite here, not a pass.
status=0
python -m pytest -q tests/python || status=$?
if [ "$status" -eq 5 ]; then
  echo "pytest collected no tests under tests/python" >&2
fi
exit "$status"
