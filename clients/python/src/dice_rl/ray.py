"""Simulator workers as Ray actors, all pushing to one `dice serve` (`pip install 'dice-rl[ray]'`).

Each worker (`SimWorker`, one Ray actor) steps its own simulators with the project's
`VectorRunner` (one act call per chunk, every executed step pushed) against one agent of
one server, under a push session of its own. `WorkerPool` (the driver side) starts N of
them, gives each its share of an env-step budget, gathers their episode statistics and
replaces a worker that fails, and `run_workers` does all of that once:

    >>> import ray, dice_rl.ray
    >>> ray.init()                                                      # doctest: +SKIP
    >>> stats = dice_rl.ray.run_workers(                                # doctest: +SKIP
    ...     "10.0.0.5:50051", "lift", "robosuite/lift", num_workers=16, env_steps=100_000)
    >>> dice_rl.ray.summarize(stats)["env_steps"]                       # doctest: +SKIP
    100000

Seeds: worker i's simulators and act calls are seeded from `worker_seed(seed, i)`; its
r-th replacement from `worker_seed(seed, i, r)`, so a replacement does not replay the
episodes of the worker it replaces.

Exact step accounting: a push session is one worker's, across its replacements. Every push
of a worker is one `VectorRunner` step, `envs_per_worker * horizon` env steps, so the
session's sequence numbers count its steps; a worker's share of the budget is a number of
pushes (the budget is rounded up to whole pushes). The driver learns the session's next
`seq_no` from each report of the worker (every `report_s` seconds). When a worker dies
(killed, its node lost, an error), its replacement continues the same session from the
driver's last known `seq_no`, which may be behind the server: pushes the dead worker made
after its last report were stored and acknowledged to nobody. Its first push tells: stored,
or answered as a duplicate, meaning that `seq_no` holds the dead worker's data. Then the
replacement asks the server for the next one: a push with a `seq_no` past the window is
refused with FAILED_PRECONDITION naming the next expected `seq_no` (`dice.v1`
`PushTransitionsRequest.seq_no`), and nothing is stored; the replacement pushes its own
steps there, and counts the pushes it skipped as its session's (`inherited_pushes`). Until
its first push is stored it never retries on its own, so a duplicate can only mean another
incarnation's data. Nothing is lost or counted twice: the sum of the workers' `env_steps`
equals what the server counts (`stats().counters.env_steps`, `pushed_steps`) when only
they push.

What a dead worker takes with it: the episode statistics of its last report interval (its
steps are counted, its finished episodes there are not), and its open episodes, whose
steps stay staged on the server (counted in `env_steps`, never committed to replay). A
replacement uses new env ids (`env_id_offset`), so the server never joins a dead worker's
open episode to a new one.
"""

from __future__ import annotations

import functools
import math
import re
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import gymnasium as gym
import numpy as np

from dice_rl._proto.dice.v1 import agent_pb2
from dice_rl.client import ActMode, Agent
from dice_rl.credentials import Credentials
from dice_rl.errors import DiceError, from_rpc_error
from dice_rl.gym import VectorRunner
from dice_rl.tensor import to_numpy

__all__ = [
    "BudgetReached",
    "EnvFactory",
    "SimWorker",
    "WorkerPool",
    "WorkerSpec",
    "WorkerStats",
    "init_ray",
    "run_workers",
    "served_envs",
    "summarize",
    "worker_seed",
]

EnvFactory = Callable[[int], gym.Env[Any, Any]]
"""Makes one simulator in a worker, called with its number `index * envs_per_worker + j`
(worker `index`'s j-th); picklable, e.g. a module-level function or a `functools.partial`
of one (`served_envs`)."""

_PROBE_SEQ = 2**64 - 1
"""A `seq_no` past any session's window: refused, with the next expected one named."""
_NEXT_SEQ = re.compile(r"expected (\d+) \(the next\)")
"""How the server's FAILED_PRECONDITION names it (server/src/host/handle.rs)."""


def _import_ray() -> Any:
    """The `ray` package, or ModuleNotFoundError with the line that installs it."""
    try:
        import ray
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "ray is not installed; install it with: pip install 'dice-rl[ray]'", name="ray"
        ) from None
    return ray


def init_ray(address: str, *, log_to_driver: bool = True) -> None:
    """Connects to (or starts) Ray, unless this process already did.

    Args:
        address: `local` starts a Ray instance on this machine (no dashboard); `auto`
            connects to the cluster this machine belongs to (`ray start`, `RAY_ADDRESS`);
            anything else is a cluster address (`HOST:6379`, `ray://HOST:10001`).
        log_to_driver: Print the workers' stdout and stderr here (else they stay in Ray's
            session logs, `/tmp/ray/session_latest/logs` on each node).
    """
    ray = _import_ray()
    if ray.is_initialized():
        return
    if address == "local":
        ray.init(include_dashboard=False, log_to_driver=log_to_driver)
    else:
        ray.init(address=address, log_to_driver=log_to_driver)


def _served_env(
    addresses: tuple[str, ...], credentials: Credentials | None, number: int
) -> gym.Env[Any, Any]:
    from dice_rl.env_server import RemoteEnv

    return RemoteEnv(addresses[number % len(addresses)], credentials=credentials)


def served_envs(addresses: Sequence[str], credentials: Credentials | None = None) -> EnvFactory:
    """An `EnvFactory` of simulators served as Env services (`dice serve-env`, `serve_env`).

    Simulator n is a `RemoteEnv` of `addresses[n % len(addresses)]`: give one address per
    simulator (an Env service serves one episode at a time).

    Args:
        addresses: `host:port` of each served env.
        credentials: Token and/or TLS of the Env services.
    """
    if not addresses:
        raise ValueError("addresses: expected at least one Env service address, got none")
    return functools.partial(_served_env, tuple(addresses), credentials)


def worker_seed(seed: int, index: int, incarnation: int = 0) -> int:
    """The seed of worker `index` (its `incarnation`-th replacement), in [0, 2**32).

    A function of the three numbers only (numpy's `SeedSequence`), the same in every process.

    Example:
        >>> worker_seed(0, 1) == worker_seed(0, 1), worker_seed(0, 1) != worker_seed(0, 2)
        (True, True)
    """
    return int(np.random.SeedSequence([seed, index, incarnation]).generate_state(1)[0])


class BudgetReached(Exception):  # noqa: N818 - a signal, not an error
    """The session already holds the pushes this worker was asked for.

    A replacement found that the worker it replaces had made them; the steps just executed
    are not pushed.
    """


class _SessionAgent(Agent):
    """An `Agent` whose push session may be continued from an earlier client of it.

    With `resume`, the session's `next_seq` is only a lower bound (what the driver knew):
    the pushes an earlier client of the session made after that are found and skipped (see
    the module docstring). `stop_seq` refuses to push at or past it (`BudgetReached`).
    """

    def __init__(
        self,
        address: str,
        agent_id: str,
        *,
        session: str,
        next_seq: int,
        resume: bool,
        timeout: float | None = 60.0,
        credentials: Credentials | None = None,
    ) -> None:
        super().__init__(
            address,
            agent_id,
            timeout=timeout,
            credentials=credentials,
            session=session,
            next_seq=next_seq,
        )
        self._resolved = not resume
        self.stop_seq: int | None = None
        """Pushes at this `seq_no` or later raise `BudgetReached` (None: no limit)."""
        self.acked_pushes = 0
        """Pushes this client got stored."""
        self.acked_steps = 0
        """Steps of those pushes."""
        self.inherited_pushes = 0
        """Pushes of this session an earlier client stored after `next_seq` given here."""

    def _push_request(
        self, req: agent_pb2.PushTransitionsRequest
    ) -> agent_pb2.PushTransitionsResponse:
        """Sends one push; skips `seq_no`s that an earlier client of the session holds."""
        # Before the first push of a resumed session is stored, a duplicate can only be an
        # earlier client's data, so that push is not retried on its own (a retry's
        # duplicate is this push's own first attempt, stored).
        reply, retried = self._send(req, retry=self._resolved)
        while reply.duplicate and not retried:
            next_seq = self._next_stored(req)
            self.inherited_pushes += next_seq - req.seq_no
            req.seq_no = self._next_seq = next_seq
            if self.stop_seq is not None and next_seq >= self.stop_seq:
                raise BudgetReached(f"session {self.session!r} holds {next_seq} pushes")
            reply, retried = self._send(req, retry=False)
        self._resolved = True
        self.acked_pushes += 1
        self.acked_steps += len(to_numpy(req.env_ids))
        return reply

    def _send(
        self, req: agent_pb2.PushTransitionsRequest, *, retry: bool
    ) -> tuple[agent_pb2.PushTransitionsResponse, bool]:
        """The reply, and whether it answers a retry (once, on UNAVAILABLE, with `retry`)."""
        try:
            return self._stub.PushTransitions(req, timeout=self.timeout), False
        except grpc.RpcError as err:
            unavailable = isinstance(err, grpc.Call) and err.code() == grpc.StatusCode.UNAVAILABLE
            if retry and unavailable:
                return self._unary(self._stub.PushTransitions, req), True
            raise from_rpc_error(err, self.address) from None

    def _next_stored(self, req: agent_pb2.PushTransitionsRequest) -> int:
        """The session's next `seq_no` as the server reports it (it holds `req.seq_no`).

        A push with a `seq_no` past the session's window is refused with
        FAILED_PRECONDITION naming the next expected one; nothing is stored. Should the
        message not name it, `req.seq_no + 1` (tried in turn by the caller).
        """
        probe = agent_pb2.PushTransitionsRequest()
        probe.CopyFrom(req)
        probe.seq_no = _PROBE_SEQ
        try:
            self._stub.PushTransitions(probe, timeout=self.timeout)
        except grpc.RpcError as err:
            code = err.code() if isinstance(err, grpc.Call) else None
            if code != grpc.StatusCode.FAILED_PRECONDITION:
                raise from_rpc_error(err, self.address) from None
            found = _NEXT_SEQ.search((err.details() if isinstance(err, grpc.Call) else "") or "")
            return int(found.group(1)) if found else req.seq_no + 1
        raise DiceError(
            grpc.StatusCode.INTERNAL,
            f"session {self.session!r}: a push with seq_no {_PROBE_SEQ} was stored",
        )


@dataclass(frozen=True)
class WorkerSpec:
    """What one worker incarnation needs (sent to its actor).

    Attributes:
        address: `host:port` of the dice server.
        agent_id: The agent to act with and push to.
        task: A task id (`dice_rl.tasks`: `robosuite/lift`, `gym/<id>`, ...) or an
            `EnvFactory`.
        index: The worker's index in its pool.
        incarnation: 0, then 1 for its first replacement, and so on.
        seed: The pool's base seed (`worker_seed(seed, index, incarnation)` is this one's).
        session: The worker's push session (the same for its replacements).
        start_seq: The session's next `seq_no` as far as the driver knows.
        envs: Simulators of this worker (one `SyncVectorEnv`, autoreset in the same step).
        env_id_offset: Env ids pushed are `env_id_offset + j`.
        mode: Act mode (None: the agent's rollout default).
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        credentials: Bearer token and/or TLS of the server.
        timeout: Deadline of each call in seconds.
    """

    address: str
    agent_id: str
    task: str | EnvFactory
    index: int
    incarnation: int
    seed: int
    session: str
    start_seq: int = 0
    envs: int = 1
    env_id_offset: int = 0
    mode: ActMode | None = None
    k: int | None = None
    credentials: Credentials | None = None
    timeout: float | None = 60.0


def _make_env(task: str | EnvFactory, number: int) -> gym.Env[Any, Any]:
    """Simulator `number`: `task`'s env, or what the factory makes of the number."""
    if callable(task):
        return task(number)
    from dice_rl.finetune import _quiet_env  # robosuite's log quieted, as in finetune

    return _quiet_env(task)


class SimWorker:
    """One worker incarnation: simulators stepped by a `VectorRunner` under a push session.

    Plain Python (`WorkerPool` runs it as a Ray actor; it runs in any process).

    Args:
        spec: What to run and against which server.
    """

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        self.seed = worker_seed(spec.seed, spec.index, spec.incarnation)
        envs = gym.vector.SyncVectorEnv(
            [
                functools.partial(_make_env, spec.task, spec.index * spec.envs + j)
                for j in range(spec.envs)
            ],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        try:
            self.agent = _SessionAgent(
                spec.address,
                spec.agent_id,
                session=spec.session,
                next_seq=spec.start_seq,
                resume=spec.incarnation > 0,
                timeout=spec.timeout,
                credentials=spec.credentials,
            )
            # Act call j uses seed `seed * 2**32 + j`: apart from every other worker's.
            self.runner = VectorRunner(
                envs, self.agent, mode=spec.mode, k=spec.k, act_seed=self.seed << 32,
                env_id_offset=spec.env_id_offset,
            )  # fmt: skip
        except BaseException:
            envs.close()
            raise
        self.push_steps = spec.envs * self.agent.horizon
        """Env steps of every push (one `VectorRunner` step)."""
        self._segment, self._segment_start, self._reported = -1, 0, 0
        self._busy_s = 0.0

    def ready(self) -> int:
        """The worker's index, once it is constructed (the pool waits for it)."""
        return self.spec.index

    def run(self, target_seq: int, segment: int = 0, max_seconds: float = 0.5) -> dict[str, Any]:
        """Steps chunks until the session holds `target_seq` pushes or `max_seconds` pass.

        Args:
            target_seq: The session's push count to reach (its `next_seq`).
            segment: The driver's segment (an evaluation window): an episode is in
                `in_window` when it started after the worker's first call of the segment.
            max_seconds: Return after this long (at a chunk boundary) to report.

        Returns:
            The report (`WorkerPool` reads it): `next_seq`, `done`, `acked_steps`,
            `acked_pushes`, `inherited_pushes`, `push_steps`, `executed_steps`, `act_calls`,
            `busy_s`, and `episodes`: the `VectorRunner.episodes` records that ended since
            the last report, each with `worker` and `in_window` added.
        """
        if segment != self._segment:
            self._segment, self._segment_start = segment, self.runner.env_steps
        self.agent.stop_seq = target_seq
        t0 = time.perf_counter()
        chunks = 0
        while self.agent.next_seq < target_seq and (
            chunks == 0 or time.perf_counter() - t0 < max_seconds
        ):
            ended = len(self.runner.episodes)
            try:
                self.runner.run(1, seed=self.seed if self.runner.act_calls == 0 else None)
            except BudgetReached:
                # Those steps were not pushed: neither their episodes nor the episodes
                # they were part of count; the next push starts fresh episodes.
                del self.runner.episodes[ended:]
                self.runner.reset()
            chunks += 1
        self._busy_s += time.perf_counter() - t0
        start = self._segment_start
        episodes = [
            {**e, "worker": self.spec.index, "in_window": e["start_env_steps"] >= start}
            for e in self.runner.episodes[self._reported :]
        ]
        self._reported = len(self.runner.episodes)
        return {
            "next_seq": self.agent.next_seq,
            "done": self.agent.next_seq >= target_seq,
            "acked_steps": self.agent.acked_steps,
            "acked_pushes": self.agent.acked_pushes,
            "inherited_pushes": self.agent.inherited_pushes,
            "push_steps": self.push_steps,
            "executed_steps": self.runner.env_steps,
            "act_calls": self.runner.act_calls,
            "busy_s": self._busy_s,
            "episodes": episodes,
        }

    def close(self) -> None:
        """Closes the simulators and the channel."""
        self.runner.close()
        self.agent.close()


@dataclass
class WorkerStats:
    """One worker's totals over its incarnations.

    Attributes:
        index: The worker's index.
        session: Its push session.
        seed: `worker_seed(seed, index)` of its first incarnation.
        env_steps: Steps of its session stored on the server (its replacements' and the
            pushes they found a dead incarnation had made included).
        pushes: Pushes of its session (its `next_seq`).
        episodes: Episodes finished and reported.
        successes: Of those, the successful ones.
        returns: Their returns, in report order.
        restarts: Replacements started for it.
        inherited_pushes: Pushes a replacement found its dead predecessor had made after
            its last report.
        executed_steps: Env steps its reporting incarnations executed (steps a replacement
            executed but did not push because the budget was met included).
        act_calls: Act calls of its reporting incarnations.
        busy_s: Seconds its incarnations spent stepping, as of their last report.
    """

    index: int
    session: str
    seed: int
    env_steps: int = 0
    pushes: int = 0
    episodes: int = 0
    successes: int = 0
    returns: list[float] = field(default_factory=list)
    restarts: int = 0
    inherited_pushes: int = 0
    executed_steps: int = 0
    act_calls: int = 0
    busy_s: float = 0.0


@dataclass
class _Slot:
    """The driver's view of one worker: its stats, actor, budget and call in flight."""

    stats: WorkerStats
    target_seq: int = 0
    incarnation: int = 0
    actor: Any = None
    ref: Any = None
    # Totals of earlier incarnations, and the session's steps when this one started.
    base_steps: int = 0
    base: dict[str, float] = field(default_factory=dict)


class WorkerPool:
    """N simulator workers as Ray actors against one server; the driver side.

    Call `ray.init(...)` (or `init_ray`) first. `advance(env_steps)` gives the workers that
    many more env steps (rounded up to whole pushes, split evenly) and returns when they
    are stored, replacing a failed worker (up to `max_restarts` times in all); the actors
    live until `close()`, so simulators keep their episodes across calls.

    Args:
        address: `host:port` of the dice server, reachable from every Ray node.
        agent_id: The agent (pretrained: the workers act with it).
        task: A task id (`dice_rl.tasks`) or an `EnvFactory` (called in the worker).
        num_workers: Workers (Ray actors).
        seed: Base seed (see `worker_seed`).
        envs_per_worker: Simulators per worker, stepped by one `VectorRunner`.
        mode: Act mode (None: the agent's rollout default).
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        credentials: Bearer token and/or TLS of the server (sent to the actors).
        timeout: Deadline of each call of a worker, seconds.
        num_cpus: CPUs Ray reserves for each worker (a fraction shares a CPU; a node
            places at most its CPUs / `num_cpus` workers).
        max_restarts: Replacements started in all before `advance` gives up.
        report_s: A worker reports (and may be replaced from) every this many seconds.
        env_id_base: Env ids start here (keep other pushers' ids apart).
        session_prefix: Sessions are `<prefix>-w<index>` (None: a random prefix).
        actor_options: More `ray.remote` options of the actors (`runtime_env`, ...).
        start_timeout_s: `start` gives up (RuntimeError) when the workers are not all
            constructed after this long (Ray could not place them, say).

    Example:
        >>> with WorkerPool(address, agent_id, "robosuite/lift", 8) as pool:  # doctest: +SKIP
        ...     episodes = pool.advance(10_000)
        ...     pool.env_steps >= 10_000
        True
    """

    def __init__(
        self,
        address: str,
        agent_id: str,
        task: str | EnvFactory,
        num_workers: int,
        *,
        seed: int = 0,
        envs_per_worker: int = 1,
        mode: ActMode | None = None,
        k: int | None = None,
        credentials: Credentials | None = None,
        timeout: float | None = 60.0,
        num_cpus: float = 1.0,
        max_restarts: int = 3,
        report_s: float = 0.5,
        env_id_base: int = 0,
        session_prefix: str | None = None,
        actor_options: Mapping[str, Any] | None = None,
        start_timeout_s: float = 600.0,
    ) -> None:
        for name, value in (("num_workers", num_workers), ("envs_per_worker", envs_per_worker)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        self._ray = _import_ray()
        self.address, self.agent_id, self.task = address, agent_id, task
        self.num_workers, self.envs_per_worker = num_workers, envs_per_worker
        self.seed, self.mode, self.k = seed, mode, k
        self.credentials, self.timeout = credentials, timeout
        self.max_restarts, self.report_s, self.env_id_base = max_restarts, report_s, env_id_base
        self.num_cpus, self.start_timeout_s = num_cpus, start_timeout_s
        with Agent(address, agent_id, timeout=timeout, credentials=credentials) as probe:
            self.horizon = probe.horizon
        self.push_steps = envs_per_worker * self.horizon
        """Env steps of every push."""
        prefix = session_prefix or uuid.uuid4().hex[:12]
        self._slots = [
            _Slot(WorkerStats(index=i, session=f"{prefix}-w{i}", seed=worker_seed(seed, i)))
            for i in range(num_workers)
        ]
        options = {"num_cpus": num_cpus, "max_restarts": 0, **(actor_options or {})}
        self._actor_class = self._ray.remote(SimWorker).options(**options)
        self._segment = 0
        self._closed = False
        self.restarts = 0
        """Replacements started (all workers)."""

    # -- driving ----------------------------------------------------------------------

    def start(self) -> None:
        """Starts the actors that are not running and waits until they are constructed."""
        for slot in self._slots:
            if slot.actor is None:
                self._spawn(slot)
        pending = {slot.actor.ready.remote(): slot for slot in self._slots}
        deadline = time.monotonic() + self.start_timeout_s
        while pending:
            left = max(0.0, deadline - time.monotonic())
            ready, _ = self._ray.wait(list(pending), num_returns=1, timeout=left)
            if not ready:
                cpus = self._ray.cluster_resources().get("CPU", 0)
                raise RuntimeError(
                    f"{len(pending)} of {self.num_workers} workers not started after "
                    f"{self.start_timeout_s} s: each asks for num_cpus={self.num_cpus}, "
                    f"the Ray cluster has {cpus} CPUs"
                )
            slot = pending.pop(ready[0])
            try:
                self._ray.get(ready[0])
            except self._ray.exceptions.RayError as err:
                self._replace(slot, err)
                pending[slot.actor.ready.remote()] = slot

    def advance(
        self, env_steps: int, progress: Callable[[int], None] | None = None
    ) -> list[dict[str, Any]]:
        """Runs the workers until `env_steps` more steps (whole pushes) are stored.

        Args:
            env_steps: Steps to add, rounded up to a multiple of `push_steps` and split
                evenly over the workers (the ones that had fewer get the extra pushes).
            progress: Called with `env_steps` (the property) after every report.

        Returns:
            The episodes reported during this call (`VectorRunner.episodes` records with
            `worker` and `in_window`: it started during this call).

        Raises:
            RuntimeError: More than `max_restarts` replacements were needed.
        """
        if env_steps < 0:
            raise ValueError(f"env_steps: expected >= 0, got {env_steps}")
        self._check_open()
        pushes = math.ceil(env_steps / self.push_steps)
        by_target = sorted(self._slots, key=lambda s: (s.target_seq, s.stats.index))
        for j, slot in enumerate(by_target):
            slot.target_seq += pushes // self.num_workers + (j < pushes % self.num_workers)
        self._segment += 1
        self.start()
        episodes: list[dict[str, Any]] = []
        while True:
            for slot in self._slots:
                if slot.ref is None and slot.stats.pushes < slot.target_seq:
                    slot.ref = slot.actor.run.remote(slot.target_seq, self._segment, self.report_s)
            running = {slot.ref: slot for slot in self._slots if slot.ref is not None}
            if not running:
                return episodes
            ready, _ = self._ray.wait(list(running), num_returns=1)
            slot = running[ready[0]]
            slot.ref = None
            try:
                report = self._ray.get(ready[0])
            except self._ray.exceptions.RayError as err:
                self._replace(slot, err)
                continue
            episodes.extend(self._record(slot, report))
            if slot.stats.pushes < slot.target_seq:  # on again before anything else
                slot.ref = slot.actor.run.remote(slot.target_seq, self._segment, self.report_s)
            if progress is not None:
                progress(self.env_steps)

    @property
    def env_steps(self) -> int:
        """Env steps the workers' sessions hold, as reported so far."""
        return sum(slot.stats.env_steps for slot in self._slots)

    def stats(self) -> list[WorkerStats]:
        """Each worker's totals, as reported so far (copies)."""
        return [
            WorkerStats(**{**vars(slot.stats), "returns": list(slot.stats.returns)})
            for slot in self._slots
        ]

    def actor(self, index: int) -> Any:
        """The Ray actor handle of worker `index` now (None before `start`)."""
        return self._slots[index].actor

    def close(self) -> None:
        """Ends every actor; idempotent."""
        if self._closed:
            return
        self._closed = True
        for slot in self._slots:
            if slot.actor is not None:
                self._ray.kill(slot.actor)
                slot.actor = slot.ref = None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"WorkerPool({self.address!r}, {self.agent_id!r}, {self.task!r}, "
            f"num_workers={self.num_workers})"
        )

    # -- plumbing ---------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self!r} is closed")

    def _spawn(self, slot: _Slot) -> None:
        """Starts the slot's current incarnation, continuing its session."""
        i, r = slot.stats.index, slot.incarnation
        spec = WorkerSpec(
            address=self.address, agent_id=self.agent_id, task=self.task, index=i,
            incarnation=r, seed=self.seed, session=slot.stats.session,
            start_seq=slot.stats.pushes, envs=self.envs_per_worker,
            env_id_offset=self.env_id_base + (r * self.num_workers + i) * self.envs_per_worker,
            mode=self.mode, k=self.k, credentials=self.credentials, timeout=self.timeout,
        )  # fmt: skip
        slot.actor = self._actor_class.remote(spec)
        slot.base_steps = slot.stats.env_steps
        slot.base = {
            "inherited_pushes": slot.stats.inherited_pushes,
            "executed_steps": slot.stats.executed_steps,
            "act_calls": slot.stats.act_calls,
            "busy_s": slot.stats.busy_s,
        }

    def _replace(self, slot: _Slot, err: BaseException) -> None:
        """Ends the slot's actor and starts a replacement (RuntimeError past the limit)."""
        self._ray.kill(slot.actor)
        if self.restarts >= self.max_restarts:
            raise RuntimeError(
                f"worker {slot.stats.index} failed after {self.restarts} replacements "
                f"(max_restarts={self.max_restarts}): {err}"
            ) from err
        self.restarts += 1
        slot.stats.restarts += 1
        slot.incarnation += 1
        self._spawn(slot)

    def _record(self, slot: _Slot, report: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Takes one report of the slot's actor into its stats; the episodes it brought."""
        s = slot.stats
        s.pushes = int(report["next_seq"])
        own = int(report["acked_steps"]) + int(report["inherited_pushes"]) * self.push_steps
        s.env_steps = slot.base_steps + own
        for key in ("inherited_pushes", "executed_steps", "act_calls", "busy_s"):
            setattr(s, key, type(getattr(s, key))(slot.base[key] + report[key]))
        episodes = list(report["episodes"])
        s.episodes += len(episodes)
        s.successes += sum(bool(e["success"]) for e in episodes)
        s.returns.extend(float(e["r"]) for e in episodes)
        return episodes


def run_workers(
    address: str,
    agent_id: str,
    task: str | EnvFactory,
    *,
    num_workers: int,
    env_steps: int,
    seed: int = 0,
    **options: Any,
) -> list[WorkerStats]:
    """Starts `num_workers` Ray workers, runs `env_steps` env steps in all, ends them.

    Args:
        address: `host:port` of the dice server.
        agent_id: The (pretrained) agent.
        task: A task id (`dice_rl.tasks`) or an `EnvFactory`.
        num_workers: Workers.
        env_steps: Steps in all (rounded up to whole pushes).
        seed: Base seed (see `worker_seed`).
        **options: More `WorkerPool` arguments (`envs_per_worker`, `mode`, `credentials`,
            `num_cpus`, `max_restarts`, ...).

    Returns:
        Each worker's totals (see `summarize`).
    """
    with WorkerPool(address, agent_id, task, num_workers, seed=seed, **options) as pool:
        pool.advance(env_steps)
        return pool.stats()


def summarize(stats: Sequence[WorkerStats]) -> dict[str, Any]:
    """Totals over workers.

    Returns:
        `workers`, `env_steps`, `pushes`, `episodes`, `successes`, `success_rate` and
        `mean_return` (NaN without episodes), `restarts`, `inherited_pushes`, and
        `env_steps_per_busy_s` (each worker's executed steps per second stepping, summed).
    """
    returns = [r for s in stats for r in s.returns]
    episodes = sum(s.episodes for s in stats)
    return {
        "workers": len(stats),
        "env_steps": sum(s.env_steps for s in stats),
        "pushes": sum(s.pushes for s in stats),
        "episodes": episodes,
        "successes": sum(s.successes for s in stats),
        "success_rate": sum(s.successes for s in stats) / episodes if episodes else math.nan,
        "mean_return": float(np.mean(returns)) if returns else math.nan,
        "restarts": sum(s.restarts for s in stats),
        "inherited_pushes": sum(s.inherited_pushes for s in stats),
        "env_steps_per_busy_s": sum(s.executed_steps / s.busy_s for s in stats if s.busy_s > 0),
    }
