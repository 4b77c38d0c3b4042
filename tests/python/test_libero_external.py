"""bench/libero_external.py end to end: LIBERO through an external (client-side) prior.

The script is run as a user runs it, in a subprocess of this venv, with tiny settings:
demos generated in `.venv-libero`, a flow prior pretrained here, `dice serve` and LIBERO
env servers started, the prior evaluated, then background training with a `VlaRunner`
pushing up to each evaluation point. The tests check what came out (records, the
server's counters, the summary) and that no child process outlives the script, after a
normal exit and after Ctrl-C. Without `.venv-libero` they skip (a failure under
DICE_REQUIRE_LIBERO=1).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import dice_rl

from conftest import CHILD_ENV, REPO, dice_binary

LIBERO_PY = REPO / ".venv-libero" / "bin" / "python"
SCRIPT = REPO / "bench" / "libero_external.py"
if os.environ.get("DICE_REQUIRE_LIBERO") == "1" and not LIBERO_PY.exists():
    raise RuntimeError(f"DICE_REQUIRE_LIBERO=1 but {LIBERO_PY} is missing")
pytestmark = pytest.mark.skipif(
    not LIBERO_PY.exists(),
    reason=f"no LIBERO venv at {LIBERO_PY.parent.parent} (run `bash scripts/setup_libero.sh`)",
)

Proc = tuple[int, str]  # (pid, start time in clock ticks): a pid cannot be reused unseen


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (None: no such process)."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return raw.rsplit(")", 1)[1].split()


def descendants(root: int) -> set[Proc]:
    """Every live process below `root` (children, their children, ...)."""
    parent: dict[int, int] = {}
    start: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := _stat(int(entry.name))) is not None:
            parent[int(entry.name)], start[int(entry.name)] = int(fields[1]), fields[19]
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, ppid in parent.items() if ppid in frontier} - found
        found |= frontier
    return {(pid, start[pid]) for pid in found}


def alive(procs: set[Proc]) -> set[Proc]:
    """Those of `procs` still running (the same process, not a zombie)."""
    out = set()
    for pid, started in procs:
        fields = _stat(pid)
        if fields is not None and fields[19] == started and fields[0] != "Z":
            out.add((pid, started))
    return out


def start(out: Path, *args: str) -> subprocess.Popen[str]:
    """The script in its own process group (as a terminal runs it), output to files."""
    cmd = [sys.executable, str(SCRIPT), "--out", str(out), "--quiet", *args]
    env = {**CHILD_ENV, "DICE_BIN": str(dice_binary())}
    out.mkdir(parents=True)
    return subprocess.Popen(
        cmd,
        stdout=(out / "stdout.txt").open("w"),
        stderr=(out / "stderr.txt").open("w"),
        text=True,
        env=env,
        cwd=REPO,
        start_new_session=True,
    )


def watch(
    proc: subprocess.Popen[str], out: Path, timeout: float, until: str | None = None
) -> set[Proc]:
    """Waits for `proc` to exit (or for `until` in OUT/log.txt); the children it had."""
    seen: set[Proc] = set()
    log = out / "log.txt"
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        seen |= descendants(proc.pid)
        if until is not None and log.is_file() and until in log.read_text():
            return seen
        time.sleep(0.5)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"the script ran past {timeout} s")
    return seen


def stopped_within(procs: set[Proc], seconds: float) -> set[Proc]:
    """Those of `procs` still running `seconds` later (the slack of SIGTERM's grace)."""
    deadline = time.monotonic() + seconds
    while alive(procs) and time.monotonic() < deadline:
        time.sleep(0.2)
    return alive(procs)


def test_a_tiny_run_records_every_eval_and_the_server_counts_every_step(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    proc = start(
        out, "--demos", "2", "--flow-steps", "200", "--env-steps", "200",
        "--eval-every", "100", "--eval-episodes", "2", "--num-envs", "2",
        "-s", "learner.learning_starts=50",
    )  # fmt: skip
    children = watch(proc, out, 240)
    stderr = (out / "stderr.txt").read_text()
    assert proc.returncode == 0, stderr[-4000:]
    # dice serve, 2 + 2 env servers, the demo generator, 2 vector-env workers (train).
    assert len(children) >= 6, children
    assert not stopped_within(children, 5), "children outlived the script"

    summary = json.loads((out / "stdout.txt").read_text().strip().splitlines()[-1])
    assert summary["task"] == "libero/libero_object/0" and summary["out"] == str(out)
    assert summary["env_steps"] == 200
    # The server counted every step the runner executed and pushed, no more.
    assert summary["pushed_steps"] == summary["server_env_steps"] == 200
    assert summary["grad_steps"] > 0  # background training ran past learning_starts
    assert summary["demos"] == 2 and summary["demo_attempts"] >= 2
    assert summary["eval_episodes"] == 2 and summary["num_envs"] == 2
    for key in ("prior_success", "finetuned_success"):
        assert summary[key] in (0.0, 0.5, 1.0), summary
    steps = ("demos", "flow_pretrain", "startup", "upload_pretrain", "prior_eval")
    assert set(summary["timings"]) == {*steps, "train", "eval", "total"}
    assert all(v > 0 for v in summary["timings"].values()), summary["timings"]
    assert summary["wall_s"] == summary["timings"]["total"]

    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    # Whole chunks of 2 envs x h = 4: the first point is the first multiple of 8 >= 100.
    assert [r["env_steps"] for r in records] == [104, 200]
    for r in records:
        assert r["pushed_steps"] == r["server_env_steps"] == r["env_steps"], r
        assert r["eval_episodes"] == 2 and r["success"] in (0.0, 0.5, 1.0)
        assert r["prior_success"] == summary["prior_success"]
        assert r["env_steps_per_s"] > 0 and r["eval_s"] > 0 and r["window_s"] > 0
        assert "critic/loss" in r["learner"], r["learner"]
    assert records[0]["grad_steps"] <= records[1]["grad_steps"] == summary["grad_steps"]
    assert records[0]["wall_s"] < records[1]["wall_s"] <= summary["wall_s"]
    assert records[-1]["success"] == summary["finetuned_success"]

    # The demos as generated in the LIBERO venv, and the external agent's config.
    demos = dice_rl.load_episodes(out / "demos.pb")
    assert len(demos) == 2 and all(e.obs.shape[1] == 65 and e.terminated for e in demos)
    config = (out / "config.toml").read_text()
    assert 'kind = "external"' in config and "proposal_cache = 16" in config
    assert "obs_dim = 65" in config and "learning_starts = 50" in config
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = (out / "log.txt").read_text()
    assert "prior success" in log and "eval @ 200 env steps" in log


def test_ctrl_c_stops_every_child_process(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = start(
        out, "--demos", "1", "--flow-steps", "20", "--env-steps", "100000",
        "--eval-every", "100000", "--eval-episodes", "1", "--num-envs", "2",
    )  # fmt: skip
    # Evaluating the prior: dice serve, 2 + 1 env servers and the train envs' 2
    # vector-env workers are up.
    children = watch(proc, out, 180, until="uploaded")
    assert proc.poll() is None, (out / "stderr.txt").read_text()[-4000:]
    time.sleep(1.0)
    children |= descendants(proc.pid)
    assert len(alive(children)) >= 6, children
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("the script did not exit within 60 s of Ctrl-C")
    assert proc.returncode != 0
    assert not stopped_within(children, 5), "children outlived the script"
    assert not (out / "metrics.jsonl").exists()
