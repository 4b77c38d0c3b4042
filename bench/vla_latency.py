"""Act latency of a remote VLA client (external prior, K proposals per state).

A VLA client owns the generative policy: for every state it embeds the raw observation
into a latent, samples K base chunks from K noise draws, and sends latents, chunks and
noise to the server, which scores (critic ensemble) and corrects (residual actor) them
and returns the chunk to execute. This script measures where the time of one such step
goes, per act call:

- client model: `embed` + `sample` of K chunks (`dice_rl.vla.act_kwargs` around a
  `TorchFlowPolicy`: an MLP encoder of the raw observation into a latent of D values and
  a `FlowMLP` velocity net integrated with forward Euler; parameter counts are printed);
- server: `ActTimings` of the reply (`queue_us` in the act batcher, `compute_us` of the
  batched forward pass, `total_us` received to replied);
- wire: the client-measured round trip of the `Act` RPC minus the server's `total_us`
  (loopback transport plus the client's request encoding and reply decoding);
- per step: client model + round trip; throughput in acts/s over all clients; the mean
  `batch_requests` / `batch_rows` of the forward passes the requests rode in.

Cases, each `--seconds` long after a warm-up, against `dice serve` with the default
batcher (`--max-batch-rows 64`, `--max-wait-us 2000`) and then against a second server
with batching off (`--max-batch-rows 1`):

- 1 client, and `--clients` concurrent clients, each running its model on this machine;
- `--clients` concurrent clients whose model runs elsewhere (a VLA on its own GPU): each
  call sleeps for the 1-client case's median model time, then sends one of 64 requests
  its model made beforehand. On a small machine the clients' models otherwise compete
  with the server for the same cores, and these rows show the server's side alone.

Each client is its own process (no shared GIL) with its own `Agent` connection, its own
copy of the model (one torch thread) and one state per call, back to back (closed loop).

The agent: preset `can+cpu-small` (residual actor and 2 critics of 256 x 3) with
`prior.kind = "external"`, task dims of robosuite Can (act 7, horizon 4) and latents of D
values. It gets random-but-valid demos (Gaussian raw observations, uniform actions in
[-1, 1], proposals from the client model) and `Pretrain`, which for an external prior
only fits the normaliser and fills the demo buffer. No gradient step is needed:
`mode = "best_of_n"` is served from the initial weights (the warm-up only changes the
default mode); the script checks this and trains a few steps only if acting is refused.
Latency does not depend on the weights' values, only on the network sizes.

Prints a markdown table and, as the last line, one JSON object with every number.

    OMP_NUM_THREADS=1 .venv/bin/python bench/vla_latency.py --seconds 20 \\
        --out bench/results/vla-latency.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.context import SpawnProcess
from multiprocessing.queues import Queue
from pathlib import Path
from typing import Any

import numpy as np

# robosuite Can: low-dim state, OSC_POSE + gripper, chunks of 4 steps.
OBS_DIM, ACT_DIM, HORIZON = 23, 7, 4
PRESET = "can+cpu-small"
WARMUP_CALLS = 10
POOL = 64  # precomputed requests per client when the model is simulated off-machine


@dataclass(frozen=True)
class ModelSpec:
    """The client-side model every worker builds (same seed: the same weights)."""

    latent_dim: int
    hidden: tuple[int, ...]
    encoder_hidden: int
    flow_steps: int
    seed: int = 0


def build_policy(spec: ModelSpec) -> Any:
    """The client's `TorchFlowPolicy`: MLP encoder (23 -> D) and a `FlowMLP` on the latent."""
    import torch
    from dice_rl import vla
    from torch import nn

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.seed)
        encoder = nn.Sequential(
            nn.Linear(OBS_DIM, spec.encoder_hidden),
            nn.SiLU(),
            nn.Linear(spec.encoder_hidden, spec.latent_dim),
            nn.Tanh(),
        )
    net = vla.FlowMLP(spec.latent_dim, HORIZON, ACT_DIM, spec.hidden, seed=spec.seed)
    return vla.TorchFlowPolicy(net, encoder=encoder, steps=spec.flow_steps)


def param_counts(policy: Any) -> dict[str, int]:
    """Parameters of the encoder, the velocity net and both."""
    enc = sum(p.numel() for p in policy.encoder.parameters())
    vel = sum(p.numel() for p in policy.velocity.parameters())
    return {"encoder": enc, "velocity": vel, "total": enc + vel}


# -- the client processes ------------------------------------------------------------


def worker(
    index: int, spec: ModelSpec, k: int, commands: Queue[Any], out: Queue[Any]
) -> None:
    """One VLA client: per case, connect, warm up, report ready, run until told `t_end`."""
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    import torch

    torch.set_num_threads(1)
    from dice_rl import Agent
    from dice_rl.vla import act_kwargs

    policy = build_policy(spec)
    rng = np.random.default_rng(1000 + index)
    out.put(("started", index))
    while True:
        cmd = commands.get()
        if cmd is None:
            return
        address, agent_id, model_sleep = cmd
        agent = Agent(address, agent_id, timeout=60.0)
        try:
            pool = []
            for _ in range(POOL if model_sleep is not None else WARMUP_CALLS):
                raw = rng.standard_normal((1, OBS_DIM))
                kw = act_kwargs(agent, policy, raw, rng, mode="best_of_n", k=k)
                pool.append(kw)
            for kw in pool[:WARMUP_CALLS]:
                agent.act(**kw)
            out.put(("ready", index))
            t_end = commands.get()
            rows: list[tuple[float, ...]] = []
            while time.time() < t_end:
                raw = rng.standard_normal((1, OBS_DIM)).astype(np.float32)
                t0 = time.perf_counter()
                if model_sleep is None:
                    kw = act_kwargs(agent, policy, raw, rng, mode="best_of_n", k=k)
                else:  # the model runs elsewhere: its time passes, this CPU idles
                    time.sleep(model_sleep)
                    kw = pool[len(rows) % len(pool)]
                t1 = time.perf_counter()
                t = agent.act(**kw).timings
                t2 = time.perf_counter()
                rows.append(
                    (t1 - t0, t2 - t1, t.queue_us * 1e-6, t.compute_us * 1e-6,
                     t.total_us * 1e-6, t.batch_rows, t.batch_requests, t0)
                )  # fmt: skip
            out.put(("done", index, rows))
        finally:
            agent.close()


class Clients:
    """`n` persistent client processes (spawned once: torch imports are slow)."""

    def __init__(self, n: int, spec: ModelSpec, k: int) -> None:
        ctx = mp.get_context("spawn")
        self.out: Queue[Any] = ctx.Queue()
        self.commands: list[Queue[Any]] = [ctx.Queue() for _ in range(n)]
        self.procs: list[SpawnProcess] = [
            ctx.Process(target=worker, args=(i, spec, k, q, self.out), daemon=True)
            for i, q in enumerate(self.commands)
        ]
        for p in self.procs:
            p.start()
        self._expect("started", n)

    def _expect(self, what: str, n: int) -> list[Any]:
        got = []
        while len(got) < n:
            try:
                msg = self.out.get(timeout=180)
            except Exception as err:
                dead = [p.pid for p in self.procs if not p.is_alive()]
                raise RuntimeError(
                    f"clients: no {what!r} message (dead: {dead})"
                ) from err
            if msg[0] != what:
                raise RuntimeError(f"clients: expected {what!r}, got {msg[0]!r}")
            got.append(msg)
        return got

    def run(
        self,
        n: int,
        address: str,
        agent_id: str,
        seconds: float,
        model_sleep: float | None = None,
    ) -> list[tuple]:
        """Clients 0..n-1 act for `seconds` (all start at once); every call's record.

        With `model_sleep`, each call replays a precomputed request after sleeping that
        long instead of running the model here (a client whose model has its own chip).
        """
        for q in self.commands[:n]:
            q.put((address, agent_id, model_sleep))
        self._expect("ready", n)
        t_end = time.time() + seconds
        for q in self.commands[:n]:
            q.put(t_end)
        rows: list[tuple] = []
        for msg in self._expect("done", n):
            rows.extend(msg[2])
        return rows

    def close(self) -> None:
        for q in self.commands:
            q.put(None)
        for p in self.procs:
            p.join(timeout=20)
            if p.is_alive():
                p.kill()


# -- the server side -----------------------------------------------------------------


def random_demos(n: int, steps: int, seed: int) -> list[Any]:
    """Random-but-valid episodes: Gaussian raw observations, uniform actions, success."""
    from dice_rl import Episode

    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        rewards = np.zeros(steps, np.float32)
        rewards[-1] = 1.0
        eps.append(
            Episode(
                rng.standard_normal((steps + 1, OBS_DIM)).astype(np.float32),
                rng.uniform(-1, 1, (steps, ACT_DIM)).astype(np.float32),
                rewards,
                True,
            )
        )
    return eps


def make_agent(
    address: str, policy: Any, k: int, m: int
) -> tuple[Any, int, dict[str, Any]]:
    """An external-prior agent with demos, ready for best-of-N; returns it, the gradient
    steps it needed before best-of-N acting was accepted, and the overrides."""
    from dice_rl import Agent, DiceError, vla

    overrides = {
        "seed": 0,
        **vla.external_overrides(policy, proposals=m),
        "act.k": k,
    }
    agent = Agent.create(address, PRESET, overrides)
    vla.upload_demos(agent, policy, random_demos(8, 40, 0), seed=0)
    agent.pretrain(progress=False)
    rng = np.random.default_rng(0)
    trained = 0
    while True:
        raw = rng.standard_normal((1, OBS_DIM))
        kw = vla.act_kwargs(agent, policy, raw, rng, mode="best_of_n", k=k)
        try:
            agent.act(**kw)
            break
        except DiceError:
            if trained >= 50:
                raise
            trained += int(agent.train(10)["grad_steps"])
    return agent, trained, overrides


# -- statistics and the table ----------------------------------------------------------


def dist(
    x: Sequence[float] | np.ndarray, scale: float = 1e3, q: Sequence[int] = (50, 90, 99)
) -> dict[str, float]:
    """The percentiles `q` (`p50`, `p90`, ...) and the mean, times `scale` (s -> ms)."""
    a = np.asarray(x, dtype=np.float64) * scale
    out = {
        f"p{p}": round(float(v), 3) for p, v in zip(q, np.percentile(a, q), strict=True)
    }
    return {**out, "mean": round(float(a.mean()), 3)}


def emit(result: dict[str, Any], out: Path | None) -> None:
    """Prints `result` as the last line, one JSON object; also to `out`, indented."""
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


def summarise(
    name: str, clients: int, max_rows: int, rows: list[tuple]
) -> dict[str, Any]:
    if not rows:
        raise RuntimeError(f"{name}: no act call completed")
    a = np.array(rows, dtype=np.float64)
    model, rtt, queue, compute, total, b_rows, b_reqs, t0 = a.T
    span = float((t0 + model + rtt).max() - t0.min())
    return {
        "case": name,
        "clients": clients,
        "max_batch_rows": max_rows,
        "calls": len(rows),
        "seconds": round(span, 2),
        "acts_per_s": round(len(rows) / span, 1),
        "model_ms": dist(model),
        "rtt_ms": dist(rtt),
        "wire_ms": dist(rtt - total),
        "queue_ms": dist(queue),
        "compute_ms": dist(compute),
        "server_total_ms": dist(total),
        "step_ms": dist(model + rtt),
        "batch_requests_mean": round(float(b_reqs.mean()), 2),
        "batch_rows_mean": round(float(b_rows.mean()), 2),
    }


def ratios(on: dict[str, Any], off: dict[str, Any]) -> dict[str, float]:
    """Batching on over off: throughput, and p50 of step, server total and compute."""
    out = {"acts_per_s": round(on["acts_per_s"] / off["acts_per_s"], 3)}
    for key in ("step_ms", "server_total_ms", "compute_ms", "queue_ms"):
        out[f"{key[:-3]}_p50"] = round(on[key]["p50"] / max(off[key]["p50"], 1e-3), 3)
    return out


def table(cases: list[dict[str, Any]]) -> str:
    def cell(d: dict[str, float]) -> str:
        return f"{d['p50']:.2f} / {d['p90']:.2f} / {d['p99']:.2f}"

    cols = [
        ("client model", "model_ms"),
        ("wire", "wire_ms"),
        ("server queue", "queue_ms"),
        ("server compute", "compute_ms"),
        ("server total", "server_total_ms"),
        ("step (model + RTT)", "step_ms"),
    ]
    head = ["case", "clients", "max batch rows", "acts/s"]
    head += [f"{c} ms p50/p90/p99" for c, _ in cols]
    head += ["mean batch requests", "mean batch rows"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        cells = [
            c["case"],
            str(c["clients"]),
            str(c["max_batch_rows"]),
            f"{c['acts_per_s']}",
        ]
        cells += [cell(c[key]) for _, key in cols]
        cells += [f"{c['batch_requests_mean']:.2f}", f"{c['batch_rows_mean']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument(
        "--seconds", type=float, default=20.0, help="measured seconds per case"
    )
    p.add_argument("--clients", type=int, default=8, help="concurrent clients")
    p.add_argument("--k", type=int, default=16, help="proposals (candidates) per state")
    p.add_argument("--latent-dim", type=int, default=256, help="D, the latent sent")
    p.add_argument(
        "--proposals", type=int, default=16, help="M per demo state (replay)"
    )
    p.add_argument(
        "--hidden", type=int, nargs="+", default=[512, 512, 512], help="FlowMLP widths"
    )
    p.add_argument(
        "--encoder-hidden", type=int, default=512, help="encoder hidden width"
    )
    p.add_argument("--flow-steps", type=int, default=10, help="Euler steps per sample")
    p.add_argument("--server-threads", type=int, default=1, help="dice --threads")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    if min(args.seconds, args.clients, args.k, args.latent_dim, args.flow_steps) <= 0:
        raise SystemExit("--seconds, --clients, --k, --latent-dim, --flow-steps: > 0")

    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    import torch
    from dice_rl import launch_server

    torch.set_num_threads(1)
    spec = ModelSpec(
        args.latent_dim, tuple(args.hidden), args.encoder_hidden, args.flow_steps
    )
    policy = build_policy(spec)
    params = param_counts(policy)
    child_env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    n = args.clients
    remote = "model off-machine (sleep)"
    # (name, clients, max batch rows, model simulated off this machine)
    cases_spec = [
        ("1 client, batched", 1, 64, False),
        (f"{n} clients, batched", n, 64, False),
        (f"{n} clients, batched, {remote}", n, 64, True),
        ("1 client, batching off", 1, 1, False),
        (f"{n} clients, batching off", n, 1, False),
        (f"{n} clients, batching off, {remote}", n, 1, True),
    ]
    model_sleep: float | None = None
    t_start = time.time()
    clients = Clients(args.clients, spec, args.k)
    cases: list[dict[str, Any]] = []
    prep: dict[int, dict[str, Any]] = {}
    overrides: dict[str, Any] = {}
    try:
        for max_rows in sorted({c[2] for c in cases_spec}, reverse=True):
            extra = ["--max-batch-rows", str(max_rows)]
            with launch_server(
                extra_args=extra, threads=args.server_threads, env=child_env
            ) as server:
                agent, trained, overrides = make_agent(
                    server.address, policy, args.k, args.proposals
                )
                prep[max_rows] = {"grad_steps_needed": trained}
                with agent:
                    for name, clients_n, m, offload in cases_spec:
                        if m != max_rows:
                            continue
                        print(f"running: {name} ({args.seconds:g} s)", file=sys.stderr)
                        sleep = model_sleep if offload else None
                        rows = clients.run(
                            clients_n,
                            server.address,
                            agent.agent_id,
                            args.seconds,
                            sleep,
                        )
                        case = summarise(name, clients_n, max_rows, rows)
                        case["model_simulated_sleep_ms"] = (
                            None if sleep is None else round(sleep * 1e3, 3)
                        )
                        cases.append(case)
                        if model_sleep is None:  # the first case: 1 client, inline
                            model_sleep = case["model_ms"]["p50"] * 1e-3
    finally:
        clients.close()
    order = {c[0]: i for i, c in enumerate(cases_spec)}
    cases.sort(key=lambda c: order[c["case"]])

    one, many, many_remote, one_off, off, off_remote = cases
    result: dict[str, Any] = {
        "bench": "vla_latency",
        "config": {
            "preset": PRESET,
            "overrides": overrides,
            "task": {"raw_obs_dim": OBS_DIM, "act_dim": ACT_DIM, "horizon": HORIZON},
            "k": args.k,
            "server_threads": args.server_threads,
            "max_wait_us": 2000,
            "demos": "8 random episodes x 40 steps (Gaussian obs, uniform actions)",
            "grad_steps_needed_before_best_of_n": prep[64]["grad_steps_needed"],
        },
        "client_model": {
            "kind": "TorchFlowPolicy(FlowMLP) with an MLP encoder",
            "encoder": f"Linear({OBS_DIM},{spec.encoder_hidden})-SiLU-"
            f"Linear({spec.encoder_hidden},{spec.latent_dim})-Tanh",
            "flow_hidden": list(spec.hidden),
            "flow_steps": spec.flow_steps,
            "params": params,
            "torch_threads": 1,
            "device": "cpu",
        },
        "seconds_per_case": args.seconds,
        "cases": cases,
        "batching": {
            f"{n}_clients_on_over_off": ratios(many, off),
            f"{n}_clients_model_off_machine_on_over_off": ratios(
                many_remote, off_remote
            ),
            "1_client_on_over_off": ratios(one, one_off),
            "step_p50_many_over_one_batched": round(
                many["step_ms"]["p50"] / one["step_ms"]["p50"], 3
            ),
        },
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "wall_s": round(time.time() - t_start, 1),
    }

    print(
        f"\nconfig: preset {PRESET} + prior.kind=external, latent D={spec.latent_dim}, "
        f"act {ACT_DIM}, horizon {HORIZON}, K={args.k}, M={args.proposals}; "
        f"client model {params['total']:,} params (encoder {params['encoder']:,}, "
        f"FlowMLP {list(spec.hidden)} {params['velocity']:,}, {spec.flow_steps} Euler "
        f"steps, CPU, 1 thread); random demos; "
        f"{result['config']['grad_steps_needed_before_best_of_n']} gradient steps needed"
    )
    print(table(cases))
    for label, r in result["batching"].items():
        if isinstance(r, dict):
            print(
                f"batching on / off, {label.split('_on_')[0].replace('_', ' ')}: "
                + ", ".join(f"{k} {v}x" for k, v in r.items())
            )
    print()
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
