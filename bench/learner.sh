#!/usr/bin/env bash
# Side by side on CPU: one DICE-RL gradient step of the Rust learner (`dice bench
# learner`) against the plain-PyTorch reference (bench/torch_reference.py), in the
# authors' style and the batched style, each with and without the proposal cache; and
# the Rust learner's bf16 columns (bf16 over f32 on the same inputs, best-of-16 in bf16,
# bf16 FLOP efficiency against this machine's bf16 GEMM, weight publishing) beside the
# batched torch step with the cache under plain `torch.autocast` bf16.
#
#   bash bench/learner.sh [--quick]     # --quick: cpu-small only, fewer steps
#
# Builds nothing. Environment:
#   DICE_BIN   the binary to time           (default target/release/dice)
#   PYTHON     interpreter with torch        (default .venv/bin/python)
#   THREADS    intra-op threads, both sides  (default 2)
#   BENCH_OUT  folder for the raw JSON lines (default a fresh temp folder)
#   DICE_ARGS  extra arguments for `dice bench learner`
# The Rust run and the torch runs of one config follow each other, so they share
# machine conditions. Progress goes to stderr; stdout is a table and, as its last
# line, one JSON object {"configs": {name: {...}}}.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

usage="usage: bash bench/learner.sh [--quick]"
quick=0
for arg in "$@"; do
  case $arg in
    --quick) quick=1 ;;
    -h | --help) echo "$usage"; exit 0 ;;
    *) echo "unknown argument: $arg ($usage)" >&2; exit 2 ;;
  esac
done

dice=${DICE_BIN:-target/release/dice}
py=${PYTHON:-.venv/bin/python}
threads=${THREADS:-2}
read -r -a dice_args <<< "${DICE_ARGS:-}"
if [[ ! -x $dice ]]; then
  echo "error: $dice not found. Build it first:" \
    "LIBTORCH_USE_PYTORCH=1 PATH=\$PWD/.venv/bin:\$PATH cargo build --release --bin dice" \
    "(or point DICE_BIN at a binary)" >&2
  exit 1
fi
if [[ ! -x $py ]]; then
  echo "error: $py not found: create the venv with torch, or set PYTHON." >&2
  exit 1
fi

if ((quick)); then
  configs=(cpu-small) steps=2 paper_steps=1
else
  configs=(cpu-small cpu-ens paper) steps=5 paper_steps=2
fi
out=${BENCH_OUT:-$(mktemp -d -t dice-bench.XXXXXX)}
mkdir -p "$out"
: > "$out/rust.jsonl"
: > "$out/torch.jsonl"
echo "raw results in $out" >&2

run_dice() { # run_dice LOG [ARGS...]: keep only the JSON lines of stdout
  local log=$1
  shift
  "$dice" bench learner --json --threads "$threads" "$@" ${dice_args[@]+"${dice_args[@]}"} \
    > "$log" || return 1
  grep '^{' "$log" >> "$out/rust.jsonl" || true
}

per_config=1
for cfg in "${configs[@]}"; do
  if ((per_config)); then
    echo "[$cfg] rust: $dice bench learner --configs $cfg" >&2
    if ! run_dice "$out/rust.$cfg.log" --configs "$cfg"; then
      if [[ $cfg != "${configs[0]}" ]]; then
        echo "error: dice failed on $cfg (log: $out/rust.$cfg.log)" >&2
        exit 1
      fi
      # Older binaries may not take --configs: one run for all, not interleaved.
      echo "[$cfg] dice rejected --configs; running all its configs once now" >&2
      per_config=0
      run_dice "$out/rust.all.log" || {
        echo "error: $dice bench learner failed (log: $out/rust.all.log)" >&2
        exit 1
      }
    fi
  fi
  echo "[$cfg] torch: authors + batched, cache off + on" >&2
  "$py" bench/torch_reference.py --json --threads "$threads" --configs "$cfg" \
    --style both --cache both --steps "$steps" --paper-steps "$paper_steps" \
    >> "$out/torch.jsonl"
  echo "[$cfg] torch: batched + cache under autocast bf16" >&2
  "$py" bench/torch_reference.py --json --threads "$threads" --configs "$cfg" \
    --style batched --cache on --precision bf16 --steps "$steps" --paper-steps "$paper_steps" \
    >> "$out/torch.jsonl"
done

"$py" - "$out" "${configs[@]}" << 'EOF'
import json
import sys
from pathlib import Path

out, configs = Path(sys.argv[1]), sys.argv[2:]


def rows(name: str) -> list[dict]:
    return [json.loads(x) for x in (out / name).read_text().splitlines() if x.strip()]


rust = {r["config"]: r for r in rows("rust.jsonl") if "config" in r}
torch = {
    (r["config"], r["impl"], r["cache"], r.get("precision", "f32")): r for r in rows("torch.jsonl")
}


def get(row: dict | None, key: str) -> float | None:
    return None if row is None or row.get(key) is None else float(row[key])


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else round(a / b, 3)


summary = {}
for cfg in configs:
    r = rust.get(cfg)
    a, ac = torch.get((cfg, "torch-authors", False, "f32")), torch.get((cfg, "torch-authors", True, "f32"))
    b, bc = torch.get((cfg, "torch-batched", False, "f32")), torch.get((cfg, "torch-batched", True, "f32"))
    bcb = torch.get((cfg, "torch-batched", True, "bf16"))
    rs, rc = get(r, "steps_per_s"), get(r, "cached_steps_per_s")
    sa, sb = get(a, "steps_per_s"), get(b, "steps_per_s")
    summary[cfg] = {
        "rust_steps_per_s": rs,
        "authors_steps_per_s": sa,
        "batched_steps_per_s": sb,
        "ratio_vs_authors": ratio(rs, sa),
        "ratio_vs_batched": ratio(rs, sb),
        "cached_ratio_vs_authors": ratio(rc, sa),
        "act_ms_1": get(r, "act_ms_1"),
        "act_ms_64": get(r, "act_ms_64"),
        "rust_cached_steps_per_s": rc,
        "rust_step_ms_median": get(r, "step_ms_median"),
        "authors_cached_steps_per_s": get(ac, "steps_per_s"),
        "batched_cached_steps_per_s": get(bc, "steps_per_s"),
        "authors_prior_share": get(a, "prior_share"),
        "torch_act_ms_1": get(b, "act_ms_1"),
        "torch_act_ms_64": get(b, "act_ms_64"),
        # bf16 (same engine, same inputs; 0 where this machine has no native bf16)
        "bf16_vs_f32": get(r, "bf16_vs_f32"),
        "best_of_16_1_ms": get(r, "best_of_16_1_ms"),
        "best_of_16_64_ms": get(r, "best_of_16_64_ms"),
        "bf16_step_gflops": get(r, "bf16_step_gflops"),
        "bf16_gemm_gflops": get(r, "bf16_gemm_gflops"),
        "bf16_efficiency": ratio(get(r, "bf16_step_gflops"), get(r, "bf16_gemm_gflops")),
        "publish_f32_ms": get(r, "publish_f32_ms"),
        "publish_bf16_ms": get(r, "publish_bf16_ms"),
        # plain autocast: the batched torch step with the cache, f32 over bf16 step time
        "torch_bf16_vs_f32": ratio(get(bc, "step_ms_median"), get(bcb, "step_ms_median")),
        "rust_bf16_cached_step_ms": get(r, "cached_bf16_step_ms_median"),
        "torch_bf16_cached_step_ms": get(bcb, "step_ms_median"),
        "rust_vs_torch_bf16": ratio(get(bcb, "step_ms_median"), get(r, "cached_bf16_step_ms_median")),
    }


def f(x: float | None, spec: str = ".3g") -> str:
    return "-" if x is None else format(x, spec)


cols = ["config", "rust", "rust+c", "authors", "auth+c", "batched", "batch+c",
        "r/auth", "r/batch", "rc/auth", "act1 ms", "act64 ms", "t-act1", "t-act64"]
print("steps/s per config (+c: proposal cache; r/...: Rust speed-up; act: best-of-16)")
print(" ".join(f"{c:>9}" for c in cols))
for cfg, s in summary.items():
    vals = [s["rust_steps_per_s"], s["rust_cached_steps_per_s"], s["authors_steps_per_s"],
            s["authors_cached_steps_per_s"], s["batched_steps_per_s"],
            s["batched_cached_steps_per_s"], s["ratio_vs_authors"], s["ratio_vs_batched"],
            s["cached_ratio_vs_authors"], s["act_ms_1"], s["act_ms_64"],
            s["torch_act_ms_1"], s["torch_act_ms_64"]]
    print(f"{cfg:>9} " + " ".join(f"{f(v):>9}" for v in vals))
cols = ["config", "bf16/f32", "t-bf16/f32", "r/t bf16", "bo16-1 ms", "bo16-64", "bf16 eff",
        "pub f32", "pub bf16"]
print("bf16 (cached step, bf16 over f32, Rust and torch autocast; Rust over torch in bf16;"
      " best-of-16 all bf16; step GFLOP/s over bf16 GEMM; publishing weights, ms)")
print(" ".join(f"{c:>9}" for c in cols))
for cfg, s in summary.items():
    vals = [s["bf16_vs_f32"], s["torch_bf16_vs_f32"], s["rust_vs_torch_bf16"],
            s["best_of_16_1_ms"], s["best_of_16_64_ms"],
            s["bf16_efficiency"], s["publish_f32_ms"], s["publish_bf16_ms"]]
    print(f"{cfg:>9} " + " ".join(f"{f(v):>9}" for v in vals))
print(json.dumps({"configs": summary}))
EOF
