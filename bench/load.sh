#!/usr/bin/env bash
# Load test of `dice serve`: 64 concurrent clients for 120 s with mixed traffic (75%
# best-of-N Act, 23% PushTransitions of 4 steps, 2% Train of 1 step) against one builtin
# agent whose background learner trains at its UTD ratio (its rate limiter holds pushes
# while it is behind, which is most of the push latency), with a replay small enough
# (2,000 transitions) to fill in about a minute, so memory must level off after.
#
#   bash bench/load.sh [extra `dice bench load` args, e.g. --seconds 120 --clients 32]
#   bash bench/load.sh --duration 1800      # the soak: RSS trend over the last 20 minutes
#   SCRAPE=1 bash bench/load.sh              # + /metrics scraped every second in alternate
#                                            #   10 s windows: act p99 on vs off (`scrape`)
#
# Builds nothing. Environment:
#   DICE_BIN   the binary                          (default target/release/dice)
#   THREADS    libtorch intra-op threads (server)  (default 2)
# The last line is JSON: requests, errors by code, p50/p99 latency overall and per kind,
# the server's RSS at start / end / peak and over the part of the run with the replay full,
# and its least-squares trend over the trailing `--rss-window` seconds (default 1200) with
# the replay full, as MiB/min and as the fitted change in % of the mean (target: within 2%).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

dice=${DICE_BIN:-target/release/dice}
[[ -x $dice ]] || { echo "no $dice: run bash scripts/setup.sh first" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# The bench starts its own `dice serve` (this binary, metrics on, a scratch data folder),
# waits for its address and measures its RSS; RUST_LOG reaches it too.
scrape=()
[[ -n ${SCRAPE:-} ]] && scrape=(--scrape)
RUST_LOG=${RUST_LOG:-warn} "$dice" --threads 1 bench load --server-threads "${THREADS:-2}" \
  "${scrape[@]}" "$@" > "$out/report.json"
python3 - "$out/report.json" <<'PY'
import json, sys
r = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
print(f'{r["clients"]} clients, {r["seconds"]:.0f} s: {r["requests"]} requests, errors {r["errors"] or "none"}, '
      f'p50 {r["p50_ms"]:.2f} ms, p99 {r["p99_ms"]:.2f} ms')
for k, v in r["kinds"].items():
    print(f'  {k:<5} {v["ok"]:>7} ok  p50 {v["p50_ms"]:7.2f} ms  p99 {v["p99_ms"]:7.2f} ms')
print(f'server RSS {r["rss_start_mib"]:.0f} MiB at start, {r["rss_end_mib"]:.0f} at end, peak {r["rss_max_mib"]:.0f}; '
      f'replay full: {r["rss_full_first_mib"]:.0f} -> {r["rss_full_last_mib"]:.0f} MiB; '
      f'{r["online_transitions"]} online transitions, {r["grad_steps"]} gradient steps')
print(f'RSS trend over the last {r["rss_window_s"]:.0f} s with the replay full: '
      f'{r["rss_slope_mib_per_min"]:+.2f} MiB/min, {r["rss_window_change_pct"]:+.2f}% of its mean')
if r.get("scrape"):
    s = r["scrape"]
    print(f'/metrics: {s["scrapes"]} scrapes ({s["scrape_mean_ms"]:.1f} ms, {s["scrape_bytes"]} bytes); '
          f'act p99 {s["act_p99_on_ms"]:.2f} ms while scraping vs {s["act_p99_off_ms"]:.2f} ms not '
          f'(x{s["act_p99_ratio"]:.3f}; {s["act_on"]} / {s["act_off"]} acts)')
print(json.dumps(r))
PY
