#!/usr/bin/env bash
# The main job: set-up, then pretrain -> finetune -> evaluate on the built-in task with the
# embedded defaults. The last line is JSON with prior_success and finetuned_success.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh >&2
exec "${CARGO_TARGET_DIR:-target}/release/dice" --threads 2 demo --task builtin --json "$@"
