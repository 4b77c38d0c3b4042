#!/usr/bin/env bash
# Crash loop (issue #13): kill -9 `dice serve` during training with 3 pushing clients, then
# `--resume`, 10 times; prints per round the acknowledged and the recovered env steps
# (target: 0 lost, 0 double-counted, every round). See bench/crash.py for what is compared.
#
#   bash bench/crash.sh [--rounds 10] [--clients 3] [--seed 0] [--min-s 2] [--max-s 8]
#
# Builds nothing. Environment: DICE_BIN (default target/release/dice), PYTHON (default
# .venv/bin/python, with dice_rl installed by scripts/setup.sh).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

dice=${DICE_BIN:-target/release/dice}
python=${PYTHON:-.venv/bin/python}
[[ -x $dice ]] || { echo "no $dice: run bash scripts/setup.sh first" >&2; exit 1; }
demos=$(mktemp --suffix=.pb)
trap 'rm -f "$demos"' EXIT
"$dice" --threads 1 demos --task builtin --episodes 20 --seed 0 --out "$demos" > /dev/null
"$python" bench/crash.py --binary "$dice" --demos "$demos" "$@"
