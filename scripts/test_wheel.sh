#!/usr/bin/env bash
# The platform wheel end to end, as a user without a checkout gets it: builds it from the
# release binary (scripts/build_wheel.py, no cargo run), installs it into a fresh venv in a
# temporary folder (pip resolves the requirements from the index; torch==2.15.0 and its
# CUDA wheels, which a user's pip fetches the same way, are hard links to the project
# venv's: scripts/share_dists.py), then, from that folder, with no DICE_BIN, no
# CARGO_TARGET_DIR, no user site-packages and nothing of the checkout on PATH or
# PYTHONPATH: the `dice` command (`dice demos`), `dice_rl.launch_server()` from the
# installed package, a builtin agent, the demos uploaded, a short pretraining, act; and the
# install line a user sees when metaworld (not an extra) is missing.
#
#   bash scripts/test_wheel.sh          # after scripts/setup.sh (the binary and patchelf)
#
# Disk: about 1 GB of its own in the temporary venv, removed at the end (8 GB at its peak
# with torch fetched anew). Time: the install dominates (see the timings printed).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
build_py=${BUILD_PYTHON:-$repo/.venv/bin/python}
work=$(mktemp -d "${TMPDIR:-/tmp}/dice-wheel-test-XXXXXX")
trap 'rm -rf "$work"' EXIT
t0=$SECONDS

wheel=$("$build_py" "$repo/scripts/build_wheel.py" --out "$work/dist")
echo "test_wheel: built $(basename "$wheel") ($(du -h "$wheel" | cut -f1))"

# Everything below runs as a user would: from the temporary folder, a clean environment.
cd "$work"
"$build_py" -m venv "$work/venv"
"$build_py" "$repo/scripts/share_dists.py" torch --to "$work/venv"
run() {
  env -u DICE_BIN -u CARGO_TARGET_DIR -u PYTHONPATH -u PYTHONHOME -u VIRTUAL_ENV \
    -u LD_LIBRARY_PATH -u DICE_TOKEN -u DICE_TLS_CA -u DICE_TLS_CERT -u DICE_TLS_KEY \
    PYTHONNOUSERSITE=1 PATH="$work/venv/bin:/usr/local/bin:/usr/bin:/bin" "$@"
}
t1=$SECONDS
run "$work/venv/bin/python" -m pip install --quiet --progress-bar off --no-compile "$wheel"
echo "test_wheel: pip install of the wheel and its requirements: $((SECONDS - t1)) s"

cat >"$work/roundtrip.py" <<'EOF'
"""The installed wheel alone: its `dice`, its server, a builtin agent's round trip."""

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import gymnasium as gym

import dice_rl
from dice_rl.server import PACKAGED_BINARY

repo = Path(sys.argv[1])
site = Path(sysconfig.get_paths()["platlib"]).resolve()
package = Path(dice_rl.__file__).resolve()
assert site in package.parents and repo not in package.parents, package
exe = dice_rl.find_binary()
assert exe == PACKAGED_BINARY and site in exe.parents, exe
dice = shutil.which("dice")
assert dice is not None and Path(dice).parent == Path(sys.executable).parent, dice
version = subprocess.run([dice, "--version"], capture_output=True, text=True, check=True)
subprocess.run(
    [dice, "demos", "--threads", "1", "--episodes", "5", "--out", "demos.pb"], check=True
)
demos = dice_rl.load_episodes("demos.pb")
assert len(demos) == 5, len(demos)
with dice_rl.launch_server() as server:
    assert Path(server.proc.args[0]) == PACKAGED_BINARY, server.proc.args
    agent = dice_rl.Agent.create(
        server.address, "builtin", {"pretrain.steps": 50, "pretrain.batch_size": 64}
    )
    agent.upload_demos(demos)
    done = agent.pretrain(progress=False)
    assert done.done, done
    out = agent.act(demos[0].obs[:4], mode="best_of_n", k=8, seed=0)
    assert out.chunks.shape == (4, 4, 2), out.chunks.shape
print(f"round trip: {version.stdout.strip()} from {exe.relative_to(site)}, {out.chunks.shape}")

# The Python way to a Meta-World env names the install line too (metaworld is no extra).
try:
    gym.make("dice_rl/metaworld-pick-place-v3")
except ModuleNotFoundError as err:
    assert "pip install --no-deps metaworld==3.1.1" in str(err), err
else:
    raise AssertionError("metaworld is installed in the fresh venv")
EOF
t2=$SECONDS
run "$work/venv/bin/python" "$work/roundtrip.py" "$repo"
echo "test_wheel: round trip: $((SECONDS - t2)) s"

# metaworld goes in with --no-deps, so it is no extra: its absence must name that line.
status=0
err=$(run "$work/venv/bin/dice-rl" finetune --task metaworld/pick-place-v3 --out "$work/mw" \
  2>&1 >/dev/null) || status=$?
want="pip install --no-deps metaworld==3.1.1"
if [ "$status" -ne 2 ] || [[ $err != *"$want"* ]]; then
  echo "test_wheel: without metaworld, dice-rl finetune exited $status with: $err" >&2
  echo "test_wheel: expected exit 2 and the install line \`$want\`" >&2
  exit 1
fi
echo "test_wheel: missing metaworld: ${err##*$'\n'}"
echo "test_wheel: passed in $((SECONDS - t0)) s"
