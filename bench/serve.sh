#!/usr/bin/env bash
# Act throughput and latency of `dice serve` over loopback gRPC: 1, 8 and 64 concurrent
# simulated clients (best-of-16, one state each) against one `cpu-small` agent, with
# dynamic batching on (64 rows, 2 ms) and off (1 row), cases run one after another in
# one process; plus the in-process act time of the same checkpoint.
#
#   bash bench/serve.sh [extra `dice bench serve` args, e.g. --seconds 8]
#
# Builds nothing. Environment:
#   DICE_BIN   the binary to time           (default target/release/dice)
#   THREADS    libtorch intra-op threads    (default 2)
# stdout: one line per case, then, as the last line, one JSON object with every case
# (actions_per_s, p50_ms, p99_ms), `batching_speedup_64` and `roundtrip_over_inprocess_1`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

dice=${DICE_BIN:-target/release/dice}
[[ -x $dice ]] || { echo "no $dice: run bash scripts/setup.sh first" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

RUST_LOG=${RUST_LOG:-warn} "$dice" --threads "${THREADS:-2}" bench serve --data-dir "$out" "$@" \
  > "$out/report.json"

python3 - "$out/report.json" <<'PY'
import json, sys
r = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
for c in r["cases"]:
    print(f'{c["clients"]:>3} clients  batching {"on " if c["batching"] else "off"}  '
          f'{c["actions_per_s"]:8.1f} actions/s  p50 {c["p50_ms"]:7.2f} ms  p99 {c["p99_ms"]:7.2f} ms  '
          f'{c["mean_batch_requests"]:5.1f} requests/pass')
print(f'in-process best-of-{r["k"]} act: {r["inprocess_act_ms"]:.2f} ms; 1-client round trip / in-process: '
      f'{r["roundtrip_over_inprocess_1"]:.2f}x; batching speedup at {r["max_clients"]} clients: {r["batching_speedup"]:.2f}x')
r[f'batching_speedup_{r["max_clients"]}'] = r["batching_speedup"]
print(json.dumps(r))
PY
