#!/usr/bin/env bash
# The main job: set-up, then the end-to-end finetune on a real MuJoCo task (robosuite Lift,
# Panda + OSC_POSE, state observations) with `dice-rl finetune`'s defaults: scripted demos
# -> `dice serve` -> pretrain a flow prior -> DICE-RL online with parallel envs ->
# evaluations of the prior and the policy on the same fixed seeds. About 21 minutes on 2
# CPU cores. Files (metrics.jsonl, curve.png, checkpoints) go to $QUICKSTART_OUT
# (default runs/quickstart-<time>); extra args go to `dice-rl finetune`. The last line is
# JSON: {"prior_success":..., "finetuned_success":..., "env_steps":..., "wall_s":..., ...}
#
# The built-in pure-Rust task's pipeline (3 minutes) stays one command away:
#   target/release/dice --threads 2 demo --task builtin --json
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh >&2
export DICE_BIN="${DICE_BIN:-${CARGO_TARGET_DIR:-target}/release/dice}"
out=${QUICKSTART_OUT:-runs/quickstart-$(date +%Y%m%d-%H%M%S)}
exec .venv/bin/dice-rl finetune --task robosuite/lift --out "$out" "$@"
