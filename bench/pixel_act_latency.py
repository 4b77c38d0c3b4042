"""Act latency of a pixel agent over gRPC: one state with two camera images per call.

A robosuite pixel env gives, per step, the 9-value proprio and one uint8 96 x 96 x 3
image of each of two cameras (`agentview_image`, `robot0_eye_in_hand_image`); a pixel
agent (`vision.cameras`) takes all three with every act call, centre-crops each image to
84 and encodes it with that camera's own ResNet-18 (spatial-softmax keypoints); the
residual actor and the critics see `[proprio, features]`. This script measures what one
such act costs, with up to `--clients` simulators acting at once (issue #17: "acting
from images over gRPC, 8 simulators batched"), per act call:

- client: the round trip of `Agent.act(obs[9], images={cam: uint8 [96, 96, 3]},
  mode="best_of_n")`, request encoding and reply decoding included (p50 / p95);
- server: `ActTimings` of the reply (`queue_us` in the act batcher, `compute_us` of the
  batched forward pass, image decoding and encoders included, `total_us` received to
  replied) and the mean `batch_requests` / `batch_rows` of the passes the requests
  rode in;
- throughput: acts/s over all clients; and the serialized `ActRequest`'s size (gRPC and
  HTTP/2 framing not counted; the two images are 2 x 96 * 96 * 3 = 55,296 bytes of it).

The same cases run for a state agent of the same config without cameras (obs 9, the
proprio alone), side by side, so the table shows what the image path adds.

Cases, each `--seconds` long after a warm-up, against `dice serve` with the default
batcher (`--max-batch-rows 64`, `--max-wait-us 2000`) and then against a second server
with batching off (`--max-batch-rows 1`), for the pixel agent of every `--widths` and
the state agent: 1 client, and `--clients` concurrent clients. Each client is its own
process (no shared GIL) with its own `Agent` connection, sending one state per call back
to back (closed loop) from a pool of random proprio vectors and random images made
beforehand (a simulator's rendering is not timed). The server runs with
`--server-threads` libtorch threads (default 1, as `dice_rl.launch_server` recommends
on a small machine).

The agents: preset `lift+cpu-small` with `dice-rl finetune`'s overrides of that size
(`CPU_OVERRIDES`), task dims of robosuite Lift (act 7, horizon 4); the pixel agents also
get `PIXEL_OVERRIDES`, `PIXEL_CPU_OVERRIDES` and the cameras of `--obs pixels`
(`vision.width` 16 is `finetune`'s CPU default, torchvision's is 64). Every agent gets
4 random-but-valid demos (Gaussian proprio, uniform actions in [-1, 1], random images)
and 2 pretraining steps on batches of 16, enough for acting: `mode = "best_of_n"` is
served from those weights (the warm-up of `act.warmup_vector_steps` only changes the
default mode); the script checks this and trains a few steps only if acting is refused.
Latency does not depend on the weights' values, only on the network sizes.

Prints a markdown table and, as the last line, one JSON object with every number.

    OMP_NUM_THREADS=1 .venv/bin/python bench/pixel_act_latency.py --seconds 10 \\
        --out bench/results/pixel-act-latency.json
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import sys
import time
from collections.abc import Sequence
from multiprocessing.queues import Queue
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vla_latency import WARMUP_CALLS, Clients, emit
from vla_latency import dist as vla_dist

TASK = "robosuite/lift"
ACT_DIM, HORIZON = 7, 4  # robosuite Lift: OSC_POSE + gripper, chunks of 4 steps
SIZE = "cpu-small"
POOL = 16  # random states (proprio and images) per client, cycled
BENCH_OVERRIDES: dict[str, Any] = {
    # Enough of a prior to act from; the acting cost depends on the sizes only.
    "pretrain.steps": 2,
    "pretrain.batch_size": 16,
    "pretrain.checkpoint_every": 2,
}
DEMOS, DEMO_STEPS = 4, 16


# -- the client processes ------------------------------------------------------------


def random_state(
    rng: np.random.Generator, obs_dim: int, cameras: dict[str, tuple[int, ...]]
) -> dict[str, Any]:
    """The `act` arguments of one random state: proprio, and images of every camera."""
    kw: dict[str, Any] = {
        "obs": rng.standard_normal(obs_dim).astype(np.float32),
        "mode": "best_of_n",
    }
    if cameras:
        kw["images"] = {
            cam: rng.integers(0, 256, shape, dtype=np.uint8)
            for cam, shape in cameras.items()
        }
    return kw


def worker(index: int, commands: Queue[Any], out: Queue[Any]) -> None:
    """One simulator's client: per case, connect, warm up, report ready, act."""
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    from dice_rl import Agent

    rng = np.random.default_rng(1000 + index)
    out.put(("started", index))
    while True:
        cmd = commands.get()
        if cmd is None:
            return
        address, agent_id, _ = cmd  # `Clients.run`'s third field: unused here
        agent = Agent(address, agent_id, timeout=60.0)
        try:
            pool = [
                random_state(rng, agent.obs_dim, agent.cameras) for _ in range(POOL)
            ]
            for i in range(WARMUP_CALLS):
                agent.act(**pool[i % POOL])
            out.put(("ready", index))
            t_end = commands.get()
            rows: list[tuple[float, ...]] = []
            while time.time() < t_end:
                kw = pool[len(rows) % POOL]
                t0 = time.perf_counter()
                t = agent.act(**kw).timings
                t1 = time.perf_counter()
                rows.append(
                    (t1 - t0, t.queue_us * 1e-6, t.compute_us * 1e-6,
                     t.total_us * 1e-6, t.batch_rows, t.batch_requests, t0)
                )  # fmt: skip
            out.put(("done", index, rows))
        finally:
            agent.close()


class PixelClients(Clients):
    """`n` persistent client processes running `worker` (`vla_latency.Clients`)."""

    def __init__(self, n: int) -> None:
        ctx = mp.get_context("spawn")
        self.out: Queue[Any] = ctx.Queue()
        self.commands: list[Queue[Any]] = [ctx.Queue() for _ in range(n)]
        self.procs = [
            ctx.Process(target=worker, args=(i, q, self.out), daemon=True)
            for i, q in enumerate(self.commands)
        ]
        for p in self.procs:
            p.start()
        self._expect("started", n)


# -- the server side -----------------------------------------------------------------


def random_demos(
    obs_dim: int, cameras: Sequence[str], image_size: int, seed: int
) -> list[Any]:
    """Random-but-valid episodes: Gaussian proprio, uniform actions, random images."""
    from dice_rl import Episode

    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(DEMOS):
        rewards = np.zeros(DEMO_STEPS, np.float32)
        rewards[-1] = 1.0
        shape = (DEMO_STEPS + 1, image_size, image_size, 3)
        eps.append(
            Episode(
                rng.standard_normal((DEMO_STEPS + 1, obs_dim)).astype(np.float32),
                rng.uniform(-1, 1, (DEMO_STEPS, ACT_DIM)).astype(np.float32),
                rewards,
                True,
                images={
                    c: rng.integers(0, 256, shape, dtype=np.uint8) for c in cameras
                },
            )
        )
    return eps


def agent_overrides(width: int | None, k: int) -> dict[str, Any]:
    """`dice-rl finetune`'s overrides of a cpu-small Lift agent (pixels: `width`)."""
    from dice_rl import tasks
    from dice_rl.finetune import CPU_OVERRIDES, PIXEL_CPU_OVERRIDES, PIXEL_OVERRIDES

    pixels = tasks.pixel_obs(TASK)
    out: dict[str, Any] = dict(CPU_OVERRIDES)
    if width is not None:
        out.update({**PIXEL_OVERRIDES, **PIXEL_CPU_OVERRIDES})
        out.update({
            "vision.cameras": list(pixels.cameras),
            "vision.image_size": 96,
            "vision.channels": 3,
            "vision.width": width,
        })  # fmt: skip
    out.update({"task.obs_dim": 9, "task.act_dim": ACT_DIM, "task.horizon": HORIZON})
    out.update({"seed": 0, **BENCH_OVERRIDES, "act.k": k})
    return out


def make_agent(
    address: str, preset: str, overrides: dict[str, Any]
) -> tuple[Any, int, float]:
    """An agent with demos and a prior, ready for best-of-N; returns it, the gradient
    steps it needed before best-of-N acting was accepted, and the seconds it took."""
    from dice_rl import Agent, DiceError

    t0 = time.time()
    agent = Agent.create(address, preset, overrides)
    cams = list(overrides.get("vision.cameras", []))
    agent.upload_demos(random_demos(agent.obs_dim, cams, 96, 0))
    agent.pretrain(progress=False)
    agent.describe()
    rng = np.random.default_rng(0)
    trained = 0
    while True:
        try:
            agent.act(**random_state(rng, agent.obs_dim, agent.cameras))
            break
        except DiceError:
            if trained >= 50:
                raise
            trained += int(agent.train(10)["grad_steps"])
    return agent, trained, time.time() - t0


def request_bytes(agent: Any) -> dict[str, int]:
    """Serialized size of one `ActRequest` (no gRPC framing), and of its images."""
    from dice_rl.client import act_request

    kw = random_state(np.random.default_rng(0), agent.obs_dim, agent.cameras)
    req = act_request(agent.agent_id, **kw)
    pixels = sum(int(np.prod(s)) for s in agent.cameras.values())
    return {"request": req.ByteSize(), "image_pixels": pixels}


# -- statistics and the table ----------------------------------------------------------


def n_clients(n: int) -> str:
    """`1 client`, `8 clients`."""
    return f"{n} client{'s' * (n != 1)}"


def dist(x: Sequence[float] | np.ndarray) -> dict[str, float]:
    """p50 / p95 / p99 / mean in ms of seconds `x`."""
    return vla_dist(x, q=(50, 95, 99))


def summarise(
    agent: str, clients: int, max_rows: int, rows: list[tuple], sizes: dict[str, int]
) -> dict[str, Any]:
    name = f"{agent}, {n_clients(clients)}, max rows {max_rows}"
    if not rows:
        raise RuntimeError(f"{name}: no act call completed")
    a = np.array(rows, dtype=np.float64)
    rtt, queue, compute, total, b_rows, b_reqs, t0 = a.T
    span = float((t0 + rtt).max() - t0.min())
    return {
        "case": name,
        "agent": agent,
        "clients": clients,
        "max_batch_rows": max_rows,
        "request_bytes": sizes["request"],
        "image_bytes": sizes["image_pixels"],
        "calls": len(rows),
        "seconds": round(span, 2),
        "acts_per_s": round(len(rows) / span, 1),
        "rtt_ms": dist(rtt),
        "wire_ms": dist(rtt - total),
        "queue_ms": dist(queue),
        "compute_ms": dist(compute),
        "server_total_ms": dist(total),
        "batch_requests_mean": round(float(b_reqs.mean()), 2),
        "batch_rows_mean": round(float(b_rows.mean()), 2),
    }


def over(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float]:
    """`a` over `b`: throughput, and p50 of round trip, server total and compute."""
    out = {"acts_per_s": round(a["acts_per_s"] / max(b["acts_per_s"], 1e-9), 3)}
    for key in ("rtt_ms", "server_total_ms", "compute_ms"):
        out[f"{key[:-3]}_p50"] = round(a[key]["p50"] / max(b[key]["p50"], 1e-3), 3)
    return out


def table(cases: list[dict[str, Any]]) -> str:
    head = [
        "agent", "clients", "max batch rows", "request bytes", "acts/s",
        "RTT ms p50 / p95", "server queue ms p50", "server compute ms p50",
        "server total ms p50", "mean batch requests", "mean batch rows",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        cells = [
            c["agent"],
            str(c["clients"]),
            str(c["max_batch_rows"]),
            f"{c['request_bytes']:,}",
            f"{c['acts_per_s']}",
            f"{c['rtt_ms']['p50']:.2f} / {c['rtt_ms']['p95']:.2f}",
            f"{c['queue_ms']['p50']:.2f}",
            f"{c['compute_ms']['p50']:.2f}",
            f"{c['server_total_ms']['p50']:.2f}",
            f"{c['batch_requests_mean']:.2f}",
            f"{c['batch_rows_mean']:.1f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument(
        "--seconds", type=float, default=10.0, help="measured seconds per case"
    )
    p.add_argument("--clients", type=int, default=8, help="concurrent clients")
    p.add_argument(
        "--widths",
        default="16",
        help="ResNet-18 base widths of the pixel agents, comma-separated (e.g. 16,64)",
    )
    p.add_argument("--k", type=int, default=16, help="act.k, candidates per state")
    p.add_argument("--server-threads", type=int, default=1, help="dice --threads")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    try:
        widths = [int(w) for w in args.widths.split(",") if w.strip()]
    except ValueError as err:
        raise SystemExit(
            f"--widths: integers joined by commas, got {args.widths!r}"
        ) from err
    if min(args.seconds, args.clients, args.k, *widths) <= 0 or not widths:
        raise SystemExit("--seconds, --clients, --k, --widths: > 0")

    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    from dice_rl import launch_server, tasks

    preset = f"{tasks.default_preset(TASK)}+{SIZE}"
    child_env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    n = args.clients
    agents: list[tuple[str, int | None]] = [(f"pixels w{w}", w) for w in widths]
    agents.append(("state", None))
    client_counts = [1, n] if n > 1 else [1]

    t_start = time.time()
    clients = PixelClients(n)
    cases: list[dict[str, Any]] = []
    prep: dict[str, dict[str, Any]] = {}
    try:
        for max_rows in (64, 1):
            extra = ["--max-batch-rows", str(max_rows)]
            with launch_server(
                extra_args=extra, threads=args.server_threads, env=child_env
            ) as server:
                for label, width in agents:
                    ov = agent_overrides(width, args.k)
                    agent, trained, secs = make_agent(server.address, preset, ov)
                    sizes = request_bytes(agent)
                    prep.setdefault(label, {"overrides": ov, "request_bytes": sizes})
                    prep[label][f"prep_s_max_rows_{max_rows}"] = round(secs, 1)
                    prep[label][f"grad_steps_needed_max_rows_{max_rows}"] = trained
                    with agent:
                        for clients_n in client_counts:
                            print(
                                f"running: {label}, {n_clients(clients_n)}, max batch "
                                f"rows {max_rows} ({args.seconds:g} s)",
                                file=sys.stderr,
                            )
                            rows = clients.run(
                                clients_n, server.address, agent.agent_id, args.seconds
                            )
                            cases.append(
                                summarise(label, clients_n, max_rows, rows, sizes)
                            )
    finally:
        clients.close()
    order = {label: i for i, (label, _) in enumerate(agents)}
    cases.sort(key=lambda c: (order[c["agent"]], c["clients"], -c["max_batch_rows"]))

    def find(agent: str, clients_n: int, max_rows: int) -> dict[str, Any]:
        return next(
            c
            for c in cases
            if (c["agent"], c["clients"], c["max_batch_rows"])
            == (agent, clients_n, max_rows)
        )

    images_cost: dict[str, Any] = {}
    batching: dict[str, Any] = {}
    for label, width in agents:
        for clients_n in client_counts:
            on, off = find(label, clients_n, 64), find(label, clients_n, 1)
            batching[f"{label}, {n_clients(clients_n)}"] = over(on, off)
            if width is None:
                continue
            for max_rows in (64, 1):
                px, st = (
                    find(label, clients_n, max_rows),
                    find("state", clients_n, max_rows),
                )
                images_cost[f"{label}, {n_clients(clients_n)}, max rows {max_rows}"] = {
                    "rtt_p50_added_ms": round(
                        px["rtt_ms"]["p50"] - st["rtt_ms"]["p50"], 3
                    ),
                    "compute_p50_added_ms": round(
                        px["compute_ms"]["p50"] - st["compute_ms"]["p50"], 3
                    ),
                    "pixels_over_state": over(px, st),
                }

    result: dict[str, Any] = {
        "bench": "pixel_act_latency",
        "config": {
            "preset": preset,
            "agents": prep,
            "task": {"proprio_dim": 9, "act_dim": ACT_DIM, "horizon": HORIZON},
            "k": args.k,
            "mode": "best_of_n",
            "server_threads": args.server_threads,
            "max_wait_us": 2000,
            "demos": f"{DEMOS} random episodes x {DEMO_STEPS} steps (Gaussian proprio, "
            "uniform actions, random images)",
        },
        "seconds_per_case": args.seconds,
        "cases": cases,
        "images_cost": images_cost,
        "batching_on_over_off": batching,
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
            "python": platform.python_version(),
        },
        "wall_s": round(time.time() - t_start, 1),
    }

    print(
        f"\nconfig: preset {preset} (+ finetune's cpu-small overrides), proprio 9, act "
        f"{ACT_DIM}, horizon {HORIZON}, best-of-N K={args.k}; pixel agents: 2 cameras "
        f"of 96x96x3 uint8 (crop 84), ResNet-18 widths {widths}; server --threads "
        f"{args.server_threads}; random demos, 2 pretraining steps"
    )
    print(table(cases))
    for label, r in images_cost.items():
        print(
            f"images, {label}: RTT p50 +{r['rtt_p50_added_ms']:.2f} ms, compute p50 "
            f"+{r['compute_p50_added_ms']:.2f} ms, acts/s "
            f"{r['pixels_over_state']['acts_per_s']}x of the state agent's"
        )
    for label, r in batching.items():
        print(
            f"batching on / off, {label}: "
            + ", ".join(f"{k} {v}x" for k, v in r.items())
        )
    print()
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
