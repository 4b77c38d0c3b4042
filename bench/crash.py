"""Crash loop for `dice serve`'s durable replay: kill -9 during training, `--resume`, repeat.

Each round starts the server (fresh in round 0, `--resume` after that), lets 3 clients
push synthetic builtin episodes while the background learner trains, and kills the server
with SIGKILL at a random moment. The next start resumes from the newest snapshot plus the
write-ahead log; each client then re-sends the push that got no reply with its original
sequence number, as a real client continuing its push session would, and the round
compares what the server holds with what it acknowledged:

- `acked`: env steps of all acknowledged pushes so far (the re-sent ones included);
- `recovered`: env steps the resumed server counts;
- `lost` = acked - recovered when positive, `double` = recovered - acked when positive;
- episodes, online transitions and open-episode steps are compared the same way, and the
  last acknowledged push of every client must come back as a duplicate.

    bash bench/crash.sh [--rounds 10] [--clients 3] [--seed 0]

The last line is JSON (rounds, totals, `ok`); the exit status is 1 when any round lost or
double-counted a step. Not part of CI: `tests/python/test_trust.py` has a single round.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import dice_rl
import numpy as np

OBS, ACT = 6, 2  # the builtin task
EPISODE_LEN = 7
DURABLE = '[durability]\nenabled = true\nfsync = "always"\nsnapshot_every_s = 2\n'
AGENT = "crash"
OVERRIDES = {
    "seed": 3,
    "pretrain.steps": 200,
    "pretrain.batch_size": 64,
    "learner.batch_size": 64,
    "act.k": 8,
    "learner.learning_starts": 0,
}


@dataclass
class Pusher:
    """One client's push session: what the server acknowledged and what got no reply."""

    env_id: int
    rng: np.random.Generator
    session: str = ""
    next_seq: int = 0
    acked: list[tuple[int, dict[str, np.ndarray]]] = field(default_factory=list)
    pending: tuple[int, dict[str, np.ndarray]] | None = None
    step_in_episode: int = 0

    def batch(self, n: int) -> dict[str, np.ndarray]:
        ends = []
        for _ in range(n):
            self.step_in_episode += 1
            ends.append(self.step_in_episode == EPISODE_LEN)
            if ends[-1]:
                self.step_in_episode = 0
        term = np.array(ends)
        return {
            "env_ids": np.full(n, self.env_id),
            "obs": self.rng.normal(size=(n, OBS)).astype(np.float32),
            "actions": self.rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32),
            "rewards": term.astype(np.float32),
            "terminated": term,
            "truncated": np.zeros(n, dtype=bool),
            "next_obs": self.rng.normal(size=(n, OBS)).astype(np.float32),
        }

    def client(self, address: str) -> dice_rl.Agent:
        agent = dice_rl.Agent(
            address, AGENT, session=self.session or None, next_seq=self.next_seq
        )
        self.session = agent.session
        return agent

    def run(self, address: str, stop: threading.Event) -> None:
        """Pushes 3 steps at a time until `stop` or the server dies (then `pending`)."""
        agent = self.client(address)
        try:
            while not stop.is_set():
                data = self.batch(3)
                seq = agent.next_seq
                try:
                    agent.push(**data)
                except (
                    dice_rl.DiceError
                ):  # the server died mid-push: no reply, maybe stored
                    self.pending = (seq, data)
                    return
                self.acked.append((seq, data))
                self.next_seq = seq + 1
        finally:
            agent.close()

    def resend(self, address: str) -> bool:
        """Re-sends the unanswered push, then the last acknowledged one; True when the
        latter is answered as a duplicate (it must be)."""
        if self.pending is not None:
            seq, data = self.pending
            self.next_seq = seq
            agent = self.client(address)
            agent.push(**data)
            agent.close()
            self.acked.append(self.pending)
            self.next_seq = seq + 1
            self.pending = None
        if not self.acked:
            return True
        seq, data = self.acked[-1]
        agent = dice_rl.Agent(address, AGENT, session=self.session, next_seq=seq)
        try:
            return agent.push(**data).duplicate
        finally:
            agent.close()


def expected(pushers: list[Pusher]) -> dict[str, int]:
    """Counts the acknowledged pushes imply: env steps, episodes, online transitions
    (steps of finished episodes) and staged steps (of open ones)."""
    steps = episodes = finished = 0
    for p in pushers:
        since_end = 0
        for _, b in p.acked:
            for t in b["terminated"]:
                steps += 1
                since_end += 1
                if t:
                    episodes += 1
                    finished += since_end
                    since_end = 0
    return {
        "env_steps": steps,
        "episodes": episodes,
        "online": finished,
        "staged": steps - finished,
    }


def start(
    binary: str, data: Path, cfg: Path, log: Path, resume: bool
) -> dice_rl.Server:
    with open(log, "a") as err:
        return dice_rl.launch_server(
            data,
            binary=binary or None,
            extra_args=["--config", str(cfg)],
            global_args=["--threads", "1"],
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            resume=resume,
            stderr=err,
        )


def newest_snapshot_grad_steps(data: Path) -> int:
    for snap in sorted(
        (data / "durable" / AGENT / "snapshots").glob("[0-9]*"), reverse=True
    ):
        try:
            return int(
                json.loads((snap / "manifest.json").read_text())["counters"][
                    "grad_steps"
                ]
            )
        except (OSError, ValueError, KeyError):
            continue
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--rounds", type=int, default=10, help="kill -9 + --resume rounds (10)"
    )
    p.add_argument("--clients", type=int, default=3, help="pushing clients (3)")
    p.add_argument(
        "--min-s", type=float, default=2.0, help="shortest time to the kill (2 s)"
    )
    p.add_argument(
        "--max-s", type=float, default=8.0, help="longest time to the kill (8 s)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the kill times and data (0)"
    )
    p.add_argument(
        "--binary", default="", help="the dice binary (default: dice_rl.find_binary)"
    )
    p.add_argument(
        "--demos", required=True, help="builtin demo file (`dice demos` writes one)"
    )
    a = p.parse_args()

    rng = np.random.default_rng(a.seed)
    tmp = Path(tempfile.mkdtemp(prefix="dice-crash-"))
    data, cfg, log = tmp / "data", tmp / "server.toml", tmp / "server.log"
    cfg.write_text(DURABLE)
    pushers = [Pusher(i, np.random.default_rng([a.seed, i])) for i in range(a.clients)]
    server = start(a.binary, data, cfg, log, resume=False)
    agent = dice_rl.Agent.create(
        server.address, "builtin", OVERRIDES, agent_id=AGENT, background_training=True
    )
    agent.upload_demos(dice_rl.load_episodes(a.demos))
    agent.pretrain(progress=False)
    agent.close()

    rounds: list[dict[str, object]] = []
    lost_total = double_total = 0
    ok = True
    for r in range(a.rounds):
        stop = threading.Event()
        threads = [
            threading.Thread(target=q.run, args=(server.address, stop)) for q in pushers
        ]
        for t in threads:
            t.start()
        wait = float(rng.uniform(a.min_s, a.max_s))
        time.sleep(wait)
        snapshot_grads = newest_snapshot_grad_steps(data)
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(timeout=30)
        stop.set()
        for t in threads:
            t.join(timeout=60)
        server.close()

        t0 = time.monotonic()
        server = start(a.binary, data, cfg, log, resume=True)
        resume_s = time.monotonic() - t0
        dup = all(q.resend(server.address) for q in pushers)
        client = dice_rl.Agent(server.address, AGENT)
        stats = client.stats()
        client.close()
        want = expected(pushers)
        got = {
            "env_steps": stats.counters.env_steps,
            "episodes": stats.counters.episodes,
            "online": stats.online_transitions,
            "staged": stats.staged_steps,
        }
        lost = max(0, want["env_steps"] - got["env_steps"])
        double = max(0, got["env_steps"] - want["env_steps"])
        resumed = [x for x in log.read_text().splitlines() if "resumed" in x]
        m = re.search(
            r"snapshot (\S+) \+ (\d+) log records", resumed[-1] if resumed else ""
        )
        row = {
            "round": r,
            "killed_after_s": round(wait, 2),
            "acked_steps": want["env_steps"],
            "recovered_steps": got["env_steps"],
            "lost": lost,
            "double": double,
            "counts_match": got == want,
            "last_ack_duplicate": dup,
            "snapshot": Path(m.group(1)).name if m else None,
            "log_records": int(m.group(2)) if m else None,
            "grad_steps_in_snapshot": snapshot_grads,
            "grad_steps_after_resume": stats.counters.grad_steps,
            "resume_s": round(resume_s, 2),
        }
        rounds.append(row)
        lost_total += lost
        double_total += double
        ok = ok and got == want and dup
        print(
            f"round {r}: killed after {wait:.1f} s; acked {want['env_steps']} steps, recovered "
            f"{got['env_steps']} (lost {lost}, double-counted {double}); episodes "
            f"{got['episodes']}/{want['episodes']}, online {got['online']}/{want['online']}, "
            f"staged {got['staged']}/{want['staged']}; last ack duplicate {dup}; snapshot + "
            f"{row['log_records']} log records; grad steps {stats.counters.grad_steps}; "
            f"resume {resume_s:.1f} s",
            flush=True,
        )
    assert server.close() == 0
    print(
        f"{len(rounds)} rounds: lost {lost_total}, double-counted {double_total}, ok {ok}"
    )
    print(
        json.dumps(
            {"rounds": rounds, "lost": lost_total, "double": double_total, "ok": ok}
        )
    )
    shutil.rmtree(tmp, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
