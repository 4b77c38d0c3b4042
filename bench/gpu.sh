#!/usr/bin/env bash
# The prepared GPU check (issues #12 and #17): one command, under 8 minutes, on a machine
# with an NVIDIA GPU and its own PyTorch, no package registry and no Rust toolchain.
#
#   bash bench/gpu.sh [DICE]       # DICE: the binary (default target/libtorch/dice)
#
# The binary is built here, on the development machine, against a PyTorch of the GPU
# machine's version (scripts/build_for_libtorch.sh: 2.11 for the machine lent to this
# project) and carried there (about 13 MB stripped); it runs against that machine's own
# libtorch, found through its `python3 -c 'import torch'` (or TORCH_LIB). Each step has
# its own time limit and writes its output to OUT (default $OUT, else a fresh folder);
# a step that fails or runs out of time is reported and the next one runs:
#
#   1. what the machine has: nvidia-smi, torch's version and CUDA build, the CPU;
#   2. `dice bench step --device cuda`: CUDA available to the engine (tch), a gradient step;
#   3. `dice bench learner --device cuda`: the gradient step and best-of-16 acting at the
#      cpu-small / cpu-ens / paper shapes, f32 and bf16 (tensor cores), `bf16_vs_f32`;
#   4. the same for the paper config on the CPU (all cores), for GPU / CPU side by side;
#   5. `dice bench vision --device cuda`: the image encoder (issue #17), widths 16 and 64;
#   6. `dice bench serve --device cuda`: act throughput and latency over loopback gRPC,
#      8 clients, batching on and off;
#   7. `dice demo --device cuda`: pretrain, finetune and evaluate the built-in task.
#
# The last line is JSON: per step its exit status and wall seconds, and the files.
# Environment: OUT, TORCH_LIB (libtorch's lib/ folder), BUDGET_S (default 450: the steps'
# limits are scaled to fit in it), DEVICE (default cuda; `DEVICE=cpu` rehearses the script
# on a machine without a GPU).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

dice=$(realpath "${1:-target/libtorch/dice}")
[[ -x $dice ]] || { echo "no binary $dice: build it with scripts/build_for_libtorch.sh" >&2; exit 1; }
out=${OUT:-$(mktemp -d)}
mkdir -p "$out"
device=${DEVICE:-cuda}
budget=${BUDGET_S:-450}
if [[ -z ${TORCH_LIB:-} ]]; then
  TORCH_LIB=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))') || {
    echo "no PyTorch for python3: set TORCH_LIB to libtorch's lib/ folder" >&2; exit 1; }
fi
export LD_LIBRARY_PATH="$TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
cores=$(getconf _NPROCESSORS_ONLN)  # not nproc: it follows OMP_NUM_THREADS
start=$SECONDS
steps=()

# step NAME SHARE CMD...: runs CMD with SHARE percent of the budget as its limit.
step() {
  local name=$1 share=$2
  shift 2
  local limit=$((budget * share / 100)) t0=$SECONDS rc
  echo "== $name (limit ${limit}s): $*" >&2
  timeout --kill-after=10 "$limit" "$@" > "$out/$name.out" 2> "$out/$name.err"
  rc=$?
  tail -n 25 "$out/$name.out" >&2
  [[ $rc -ne 0 ]] && { echo "-- $name: exit $rc" >&2; tail -n 15 "$out/$name.err" >&2; }
  steps+=("\"$name\": {\"rc\": $rc, \"wall_s\": $((SECONDS - t0))}")
}

{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
  python3 -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda,
    "available", torch.cuda.is_available())' || true
  lscpu | grep -E "Model name|^CPU\(s\)" || true
  echo "libtorch: $TORCH_LIB"
  "$dice" --version
} > "$out/machine.out" 2>&1
cat "$out/machine.out" >&2

step cuda_step 5 "$dice" bench step --device "$device" --steps 3
step learner_gpu 22 "$dice" bench learner --device "$device" --steps 10 --json
step learner_cpu 15 "$dice" bench learner --device cpu --threads "$cores" --configs paper \
  --steps 2 --json
step vision_gpu 10 "$dice" bench vision --device "$device" --widths 16,64 --reps 5
step serve_gpu 10 "$dice" bench serve --device "$device" --clients 8 --seconds 5
step demo_gpu 35 "$dice" demo --task builtin --device "$device" --threads "$cores" --json

joined=$(IFS=,; echo "${steps[*]}")
echo "{\"device\": \"$device\", \"out\": \"$out\", \"wall_s\": $((SECONDS - start)), \"steps\": {$joined}}"
