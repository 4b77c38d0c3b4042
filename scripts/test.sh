#!/usr/bin/env bash
# Every test: set-up, formatting and lints, then the Rust unit and integration tests
# (they drive the real `dice` binary and the real engine; learning tests run on fixed seeds).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

export PATH="$PWD/.venv/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
cargo fmt --all -- --check
cargo clippy --release --locked --all-targets -- -D warnings
# Two test threads on two cores; each test pins libtorch to one intra-op thread, so the
# OpenMP pools never oversubscribe the machine.
cargo test --release --locked -- --test-threads=2
