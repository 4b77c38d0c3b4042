"""The `Agent` client of the dice.v1 Agent service.

Example:
    >>> import dice_rl
    >>> with dice_rl.launch_server() as server:                      # doctest: +SKIP
    ...     agent = dice_rl.Agent.create(server.address, preset="builtin",
    ...                                  overrides={"pretrain.steps": 200})
    ...     agent.upload_demos(dice_rl.load_episodes("demos.pb"))
    ...     agent.pretrain(progress=False).done
    ...     agent.act([0.1, 0.8, 0.0, 0.0, 0.1, 1.4], seed=0).chunks.shape
    True
    (1, 4, 2)
"""

from __future__ import annotations

import json
import math
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import grpc
import numpy as np
import numpy.typing as npt
from tqdm.auto import tqdm

from dice_rl._proto.dice.v1 import agent_pb2, agent_pb2_grpc, tensor_pb2
from dice_rl.credentials import Credentials, make_channel
from dice_rl.demos import Episode, as_proto
from dice_rl.errors import DiceError, from_code, from_rpc_error
from dice_rl.tensor import to_numpy, to_tensor

__all__ = [
    "ActMode",
    "ActResult",
    "ActTimings",
    "Agent",
    "PretrainProgress",
    "PushResult",
    "Transition",
    "UploadResult",
    "act_request",
    "format_overrides",
    "list_checkpoints",
    "open_channel",
    "server_info",
]

ActMode = Literal["prior_only", "residual", "best_of_n"]
"""How a chunk is chosen; `None` is the agent's rollout default."""

_MODES: dict[str | None, int] = {
    None: agent_pb2.ACT_MODE_UNSPECIFIED,
    "prior_only": agent_pb2.ACT_MODE_PRIOR_ONLY,
    "residual": agent_pb2.ACT_MODE_RESIDUAL,
    "best_of_n": agent_pb2.ACT_MODE_BEST_OF_N,
}
# Large enough for GetServerInfo before the advertised limit is known.
_BOOTSTRAP_MESSAGE_BYTES = 4 * 1024 * 1024
_T = TypeVar("_T")


def open_channel(
    address: str,
    max_message_bytes: int | None = None,
    *,
    credentials: Credentials | None = None,
) -> grpc.Channel:
    """A channel to `address` with the message size limits raised.

    Args:
        address: `host:port` of a dice server.
        max_message_bytes: Send and receive limit; `None` asks the server
            (`GetServerInfo.max_message_bytes`) and uses its advertised limit.
        credentials: Bearer token and/or TLS (None: plaintext, no token).
    """
    if max_message_bytes is None:
        max_message_bytes = (
            server_info(address, credentials=credentials).max_message_bytes
            or _BOOTSTRAP_MESSAGE_BYTES
        )
    limit = min(int(max_message_bytes), 2**31 - 1)
    return make_channel(
        address,
        [
            ("grpc.max_send_message_length", limit),
            ("grpc.max_receive_message_length", limit),
        ],
        credentials,
    )


def _call(
    fn: Callable[..., _T], request: Any, timeout: float | None = None, address: str | None = None
) -> _T:
    try:
        return fn(request, timeout=timeout)
    except grpc.RpcError as err:
        raise from_rpc_error(err, address) from None


def server_info(
    address: str, *, timeout: float | None = 30.0, credentials: Credentials | None = None
) -> agent_pb2.ServerInfo:
    """Version, limits and presets of the server at `address`."""
    with make_channel(address, credentials=credentials) as channel:
        stub = agent_pb2_grpc.AgentStub(channel)
        return _call(stub.GetServerInfo, agent_pb2.GetServerInfoRequest(), timeout, address)


def list_checkpoints(
    address: str, *, timeout: float | None = 30.0, credentials: Credentials | None = None
) -> list[agent_pb2.CheckpointInfo]:
    """The checkpoints in the data directory of the server at `address`."""
    with make_channel(address, credentials=credentials) as channel:
        stub = agent_pb2_grpc.AgentStub(channel)
        reply = _call(stub.ListCheckpoints, agent_pb2.ListCheckpointsRequest(), timeout, address)
        return list(reply.checkpoints)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float | np.integer | np.floating):
        return repr(value.item() if isinstance(value, np.generic) else value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, Sequence | np.ndarray):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"override value {value!r}: expected bool, number, str or a list of them")


def format_overrides(overrides: Mapping[str, Any] | Sequence[str] | None) -> list[str]:
    """`section.key=value` strings; dict values are written as TOML.

    Example:
        >>> format_overrides({"pretrain.steps": 200, "prior.kind": "external",
        ...                   "actor.hidden": [64, 64]})
        ['pretrain.steps=200', 'prior.kind="external"', 'actor.hidden=[64, 64]']
        >>> format_overrides({"learner.filter": False})
        ['learner.filter=false']
    """
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        return [f"{k}={_toml_value(v)}" for k, v in overrides.items()]
    return [str(o) for o in overrides]


@dataclass(frozen=True)
class ActTimings:
    """Where the time of one act call went, microseconds (see `dice.v1.ActTimings`)."""

    queue_us: int
    compute_us: int
    total_us: int
    batch_rows: int
    batch_requests: int


@dataclass(frozen=True)
class ActResult:
    """The chosen chunks of one act call on S states (arrays are read-only views).

    Args:
        chunks: Raw chunks to execute, float32 [S, horizon, act_dim].
        q: Reduced Q of each chosen chunk, float32 [S].
        chosen: Index of the chosen candidate, int64 [S].
        candidates: With `return_candidates`: float32 [S, K, horizon, act_dim], else None.
        q_heads: With `return_candidates`: per-head Q, float32 [E, S, K], else None.
        policy_version: The weights that produced this reply.
        request_id: Echo of the request id.
        timings: Queue, compute and total time, and the batch this request rode in.
    """

    chunks: npt.NDArray[np.float32]
    q: npt.NDArray[np.float32]
    chosen: npt.NDArray[np.int64]
    candidates: npt.NDArray[np.float32] | None
    q_heads: npt.NDArray[np.float32] | None
    policy_version: int
    request_id: str
    timings: ActTimings

    @classmethod
    def from_proto(cls, msg: agent_pb2.ActResponse) -> ActResult:
        """Decodes an `ActResponse` (zero copy)."""
        t = msg.timings
        return cls(
            chunks=to_numpy(msg.chunks),
            q=to_numpy(msg.q),
            chosen=to_numpy(msg.chosen),
            candidates=to_numpy(msg.candidates) if msg.HasField("candidates") else None,
            q_heads=to_numpy(msg.q_heads) if msg.HasField("q_heads") else None,
            policy_version=msg.policy_version,
            request_id=msg.request_id,
            timings=ActTimings(
                t.queue_us, t.compute_us, t.total_us, t.batch_rows, t.batch_requests
            ),
        )


@dataclass(frozen=True)
class PretrainProgress:
    """One progress message of `Pretrain` (see `dice.v1.PretrainProgress`)."""

    step: int
    total: int
    train_loss: float
    val_loss: float
    done: bool
    chosen_step: int
    demo_transitions: int
    checkpoint_steps: tuple[int, ...] = ()
    """With `done`: the kept checkpoints' steps, each selectable with `select_prior`."""


@dataclass(frozen=True)
class UploadResult:
    """What `upload_demos` stored."""

    episodes: int
    steps: int
    pending_demos: int
    demo_transitions: int


@dataclass(frozen=True)
class PushResult:
    """Acknowledgement of one push.

    Args:
        accepted: Steps stored (0 for a duplicate).
        duplicate: This (session, seq_no) had already been stored.
        committed: Chunk transitions committed to replay by episodes this push ended.
        env_steps: The agent's environment-step counter after the push.
        seq_no: The sequence number the push was sent with.
    """

    accepted: int
    duplicate: bool
    committed: int
    env_steps: int
    seq_no: int


@dataclass(frozen=True, kw_only=True)
class Transition:
    """One environment step, for `Agent.push_transitions` (fields by keyword only).

    Every field is named at construction, so `obs` and `next_obs` cannot be swapped by
    position as they can in `Agent.push`'s positional form.

    Args:
        obs: Observation the action was taken in, [obs_dim].
        action: Action as executed (after any clipping), [act_dim].
        reward: Step reward.
        terminated: The episode ended in a terminal state (termination or success).
        truncated: The episode was cut (time limit, a reset mid-episode).
        next_obs: Observation after the step (the final one when the episode ends),
            [obs_dim].
        env_id: Environment the step belongs to (each env's steps in time order).
        images: Agents with cameras (`Agent.cameras`; required then, refused otherwise):
            camera name -> uint8 image [H, W, C] of `obs`.
        next_images: Agents with cameras: the same for `next_obs`; required on a step
            that ends its episode (`terminated` or `truncated`), else optional and not
            sent (the next observation is then its env's next `obs`).

    Example:
        >>> t = Transition(obs=[0.0] * 6, action=[0.1, -0.2], reward=0.0,
        ...                terminated=False, truncated=False, next_obs=[0.1] * 6)
        >>> t.env_id
        0
        >>> Transition([0.0] * 6, [0.1, -0.2], 0.0, False, False, [0.1] * 6)
        Traceback (most recent call last):
        ...
        TypeError: Transition.__init__() takes 1 positional argument but 7 were given
    """

    obs: npt.ArrayLike
    action: npt.ArrayLike
    reward: float
    terminated: bool
    truncated: bool
    next_obs: npt.ArrayLike
    env_id: int = 0
    images: Mapping[str, npt.ArrayLike] | None = None
    next_images: Mapping[str, npt.ArrayLike] | None = None


Images = Mapping[str, npt.ArrayLike]
"""Camera images: camera name -> uint8 array [N, H, W, C] (HWC, as simulators give them)."""


def _image_map(
    field: str, images: Images | None, *, single: bool = False
) -> tensor_pb2.TensorMap | None:
    """`images` as a `TensorMap` of uint8 tensors (None for None or an empty mapping).

    Only the dtype is checked here (the server checks cameras and shapes against the
    agent's `image_specs`): a cast of float images to uint8 would silently ruin them.

    Args:
        field: The argument's name, for errors (`images`, `final_images`).
        images: Camera name -> uint8 array [N, H, W, C].
        single: One state: a 3-D [H, W, C] image is sent as [1, H, W, C], as a 1-D obs is
            sent as one row.

    Raises:
        TypeError: `images` is not a mapping, or a name is not a string.
        ValueError: An array is not uint8 (the message names `field[camera]`).
    """
    if images is None:
        return None
    if not isinstance(images, Mapping):
        raise TypeError(
            f"{field}: expected a mapping camera name -> uint8 [N, H, W, C] array, got "
            f"{type(images).__name__}"
        )
    out = tensor_pb2.TensorMap()
    for name, value in images.items():
        if not isinstance(name, str):
            raise TypeError(f"{field}: camera names must be strings, got {name!r}")
        a = np.asarray(value)
        if a.dtype != np.uint8:
            raise ValueError(
                f"{field}[{name}]: expected uint8 images [N, H, W, C], got dtype {a.dtype} "
                "(convert images in [0, 1] with (x * 255).round().astype(np.uint8))"
            )
        if single and a.ndim == 3:
            a = a[None]
        out.tensors[name].CopyFrom(to_tensor(a, np.uint8))
    return out if out.tensors else None


def _step_images(
    where: str, images: Images | None, cameras: Mapping[str, tuple[int, ...]]
) -> dict[str, npt.NDArray[np.uint8]]:
    """One step's images checked against the agent's cameras: uint8 [H, W, C] each."""
    if not cameras:
        if images:
            raise ValueError(
                f"{where}: expected none (the agent has no vision.cameras), got images of "
                f"{sorted(images)}"
            )
        return {}
    if images is None:
        raise ValueError(f"{where}: expected images of the agent's cameras {list(cameras)}")
    unknown = sorted(set(images) - set(cameras))
    if unknown:
        raise ValueError(f"{where}[{unknown[0]}]: not one of the agent's cameras {list(cameras)}")
    out = {}
    for cam, shape in cameras.items():
        if cam not in images:
            raise ValueError(f"{where}[{cam}]: missing (the agent's cameras are {list(cameras)})")
        a = np.asarray(images[cam])
        if a.dtype != np.uint8 or a.shape != shape:
            raise ValueError(f"{where}[{cam}]: expected uint8 {shape}, got {a.dtype} {a.shape}")
        out[cam] = a
    return out


def _step_field(where: str, value: npt.ArrayLike, dim: int, key: str) -> npt.NDArray[np.float32]:
    """`value` as float32 [dim]; ValueError naming `where` unless so shaped and finite."""
    row = np.asarray(value, dtype=np.float32)
    if row.shape != (dim,):
        raise ValueError(f"{where}: expected shape ({dim},) (the agent's {key}), got {row.shape}")
    if not np.isfinite(row).all():
        raise ValueError(f"{where}: expected finite values, got {row.tolist()}")
    return row


def act_request(
    agent_id: str,
    obs: npt.ArrayLike,
    *,
    mode: ActMode | None = None,
    k: int | None = None,
    seed: int | None = None,
    return_candidates: bool = False,
    base_chunks: npt.ArrayLike | None = None,
    noise: npt.ArrayLike | None = None,
    request_id: str | None = None,
    images: Images | None = None,
) -> agent_pb2.ActRequest:
    """Builds an `ActRequest`; a 1-D `obs` is sent as one row [1, obs_dim].

    Args:
        agent_id: Agent to ask.
        obs: Raw observations [S, obs_dim] or [obs_dim] (any float dtype; sent as float32).
        mode: "prior_only", "residual", "best_of_n", or None for the agent's default.
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        seed: Makes the reply a pure function of (weights, obs, seed).
        return_candidates: Also return every candidate and the per-head Q.
        base_chunks: External prior: raw base chunks [S, K, horizon, act_dim].
        noise: The latents [S, K, horizon, act_dim]: an external prior's (required,
            the ones that made `base_chunks`), or for a server-side prior the latents to
            integrate from instead of those drawn from `seed`.
        request_id: Echoed in the reply.
        images: Agents with cameras (`Agent.cameras`): camera name -> uint8 images of the
            S states, [S, H, W, C] (or [H, W, C] with a 1-D `obs`).

    Raises:
        ValueError: A bad `mode`, `k` or `seed`, or an image array that is not uint8.
    """
    if mode not in _MODES:
        raise ValueError(
            f"mode: expected one of {sorted(m for m in _MODES if m)} or None, got {mode!r}"
        )
    if k is not None and (isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1):
        raise ValueError(f"k: expected an integer >= 1, or None for the agent's act.k; got {k!r}")
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64
    ):
        raise ValueError(f"seed: expected an integer in [0, 2**64) or None, got {seed!r}")
    rows = np.asarray(obs, dtype=np.float32)
    single = rows.ndim == 1
    if single:
        rows = rows[None]
    image_tensors = _image_map("images", images, single=single)
    req = agent_pb2.ActRequest(
        agent_id=agent_id,
        request_id=request_id or "",
        obs=to_tensor(rows),
        mode=_MODES[mode],  # type: ignore[arg-type]
        k=int(k or 0),
        return_candidates=return_candidates,
    )
    if seed is not None:
        req.seed = int(seed)
    if base_chunks is not None:
        req.base_chunks.CopyFrom(to_tensor(base_chunks))
    if noise is not None:
        req.noise.CopyFrom(to_tensor(noise))
    if image_tensors is not None:
        req.images.CopyFrom(image_tensors)
    return req


class Agent:
    """A client of one agent on a dice server.

    Attaching checks that the agent exists (`NotFoundError` otherwise). Each client object
    is one push session: it numbers its pushes itself, so a retried push is never stored
    twice. The client is thread-safe; pushes from several threads are serialised.

    Args:
        address: `host:port` of the dice server.
        agent_id: Id of an existing agent (see `Agent.create` to make one).
        timeout: Deadline of each unary call in seconds (None: no deadline).
        credentials: Bearer token and/or TLS for servers that require them.
        session: Continue this push session (a client that restarts passes its saved
            `session` and `next_seq`, so a retried push is still stored at most once).
        next_seq: Sequence number of the next push in `session`.

    Example:
        >>> agent = Agent("127.0.0.1:50051", "my-agent")              # doctest: +SKIP
        >>> agent.describe().ready                                     # doctest: +SKIP
        True
        >>> agent.close()                                              # doctest: +SKIP
    """

    def __init__(
        self,
        address: str,
        agent_id: str,
        *,
        timeout: float | None = 60.0,
        credentials: Credentials | None = None,
        session: str | None = None,
        next_seq: int = 0,
        _info: agent_pb2.AgentInfo | None = None,
    ) -> None:
        self.address = address
        self.agent_id = agent_id
        self.timeout = timeout
        self.session = session or uuid.uuid4().hex
        self._next_seq = int(next_seq)
        self._push_lock = threading.Lock()
        self._closed = False
        self.credentials = credentials
        self.server_info = server_info(address, timeout=timeout, credentials=credentials)
        self._channel = open_channel(
            address, self.server_info.max_message_bytes or None, credentials=credentials
        )
        self._stub = agent_pb2_grpc.AgentStub(self._channel)
        self._info = _info if _info is not None else self.describe()

    @classmethod
    def create(
        cls,
        address: str,
        preset: str = "builtin",
        overrides: Mapping[str, Any] | Sequence[str] | None = None,
        *,
        agent_id: str | None = None,
        background_training: bool = False,
        checkpoint: str | None = None,
        timeout: float | None = 60.0,
        credentials: Credentials | None = None,
    ) -> Agent:
        """Creates an agent on the server and returns a client of it.

        Args:
            address: `host:port` of the dice server.
            preset: Config preset ("builtin", "cpu-small", "can", ...); ignored with
                `checkpoint`.
            overrides: `{"section.key": value}` (values written as TOML) or
                `["section.key=value", ...]`.
            agent_id: Id to use ([A-Za-z0-9_.-], 1-64 chars); None lets the server choose.
            background_training: Run the background learner at the configured UTD ratio.
            checkpoint: Name of a saved checkpoint to start from instead of a preset.
            timeout: Deadline of each unary call in seconds.
            credentials: Bearer token (role `admin`) and/or TLS.
        """
        req = agent_pb2.CreateAgentRequest(
            agent_id=agent_id or "",
            preset=preset or "",
            overrides=format_overrides(overrides),
            checkpoint=checkpoint or "",
            background_training=background_training,
        )
        with make_channel(address, credentials=credentials) as channel:
            info = _call(agent_pb2_grpc.AgentStub(channel).CreateAgent, req, timeout, address)
        return cls(address, info.agent_id, timeout=timeout, credentials=credentials, _info=info)

    # -- description ------------------------------------------------------------------

    @property
    def next_seq(self) -> int:
        """Sequence number the next push of this session gets."""
        return self._next_seq

    @property
    def info(self) -> agent_pb2.AgentInfo:
        """The `AgentInfo` last fetched (`describe()` refreshes it)."""
        return self._info

    def describe(self) -> agent_pb2.AgentInfo:
        """Fetches specs, config, counters and policy version of the agent."""
        self._info = self._unary(self._stub.DescribeAgent, self._ref())
        return self._info

    @property
    def obs_dim(self) -> int:
        """Observation length."""
        return int(self._info.obs_spec.shape[-1])

    @property
    def horizon(self) -> int:
        """Steps per action chunk."""
        return int(self._info.chunk_spec.shape[-2])

    @property
    def act_dim(self) -> int:
        """Action length."""
        return int(self._info.chunk_spec.shape[-1])

    @property
    def cameras(self) -> dict[str, tuple[int, ...]]:
        """Camera name -> image shape (H, W, C) of the images every observation carries.

        From `AgentInfo.image_specs` (config `vision.cameras`), in the agent's feature
        order; empty for an agent of state observations. `act`, `push` and the demos of
        an agent with cameras carry one uint8 image per camera and observation.
        """
        return {s.name: tuple(int(d) for d in s.shape[1:]) for s in self._info.image_specs}

    def stats(self) -> agent_pb2.AgentStats:
        """Replay sizes, counters, recent losses, Q statistics, batching and latencies."""
        return self._unary(self._stub.GetStats, self._ref())

    # -- demonstrations and pretraining -----------------------------------------------

    def upload_demos(self, episodes: Iterable[Episode | agent_pb2.Episode]) -> UploadResult:
        """Uploads demonstration episodes in one stream; one bad episode stores none.

        Args:
            episodes: `Episode` objects (see `dice_rl.demos`) or `dice.v1.Episode` messages.
        """

        def requests() -> Iterator[agent_pb2.UploadDemosRequest]:
            for ep in episodes:
                yield agent_pb2.UploadDemosRequest(agent_id=self.agent_id, episode=as_proto(ep))

        reply = self._unary(self._stub.UploadDemos, requests())
        return UploadResult(
            reply.episodes, reply.steps, reply.pending_demos, reply.demo_transitions
        )

    def pretrain_iter(self, steps: int | None = None) -> Iterator[PretrainProgress]:
        """Starts pretraining and yields its progress; the last message has `done` set.

        Args:
            steps: Gradient steps (None: the config's `pretrain.steps`).
        """
        req = agent_pb2.PretrainRequest(agent_id=self.agent_id, steps=int(steps or 0))
        try:
            for m in self._stub.Pretrain(req):
                yield PretrainProgress(
                    m.step,
                    m.total,
                    m.train_loss,
                    m.val_loss,
                    m.done,
                    m.chosen_step,
                    m.demo_transitions,
                    tuple(int(s) for s in m.checkpoint_steps),
                )
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None

    def pretrain(self, steps: int | None = None, progress: bool = True) -> PretrainProgress:
        """Pretrains the prior on the uploaded demos; returns the final (`done`) progress.

        Args:
            steps: Gradient steps (None: the config's `pretrain.steps`).
            progress: Show a tqdm bar.

        Raises:
            DiceError: The stream ended without a `done` message.
        """
        last: PretrainProgress | None = None
        bar = None
        try:
            for p in self.pretrain_iter(steps):
                if progress and bar is None:
                    bar = tqdm(total=p.total, desc=f"pretrain {self.agent_id}", unit="step")
                if bar is not None:
                    bar.update(p.step - bar.n)
                    bar.set_postfix(loss=f"{p.train_loss:.4f}")
                last = p
        finally:
            if bar is not None:
                bar.close()
        if last is None or not last.done:
            raise DiceError(grpc.StatusCode.UNKNOWN, "pretrain stream ended before `done`")
        return last

    def select_prior(self, step: int) -> agent_pb2.AgentInfo:
        """Makes pretraining checkpoint `step` the frozen prior (see `SelectPrior`).

        Only after `pretrain` and before any push or training step; the demo buffer is
        rebuilt with the new prior. Evaluate each of `pretrain().checkpoint_steps` with
        `ActMode` "prior_only" to choose one by measured success.

        Args:
            step: One of the final progress message's `checkpoint_steps`.
        """
        req = agent_pb2.SelectPriorRequest(agent_id=self.agent_id, step=int(step))
        self._info = self._unary(self._stub.SelectPrior, req)
        return self._info

    # -- acting -----------------------------------------------------------------------

    def act(
        self,
        obs: npt.ArrayLike,
        *,
        mode: ActMode | None = None,
        k: int | None = None,
        seed: int | None = None,
        return_candidates: bool = False,
        base_chunks: npt.ArrayLike | None = None,
        noise: npt.ArrayLike | None = None,
        request_id: str | None = None,
        images: Images | None = None,
    ) -> ActResult:
        """Chooses one action chunk per observation.

        A 1-D `obs` is one state: the result keeps the leading S = 1 dimension
        (`chunks` is [1, horizon, act_dim]); nothing is squeezed.

        Args:
            obs: Raw observations [S, obs_dim] or [obs_dim]; float64 is sent as float32.
            mode: "prior_only", "residual", "best_of_n", or None for the agent's default.
            k: Candidates per state for best-of-N (None: the config's `act.k`).
            seed: Makes the reply a pure function of (weights, obs, seed).
            return_candidates: Also return every candidate and the per-head Q.
            base_chunks: External prior: raw base chunks [S, K, horizon, act_dim].
            noise: The latents [S, K, horizon, act_dim]: an external prior's (required,
                the ones that made `base_chunks`), or for a server-side prior the latents
                to integrate from instead of those drawn from `seed`.
            request_id: Echoed in the reply.
            images: Required for an agent with cameras (`cameras`), refused otherwise:
                camera name -> uint8 images of the S states, [S, H, W, C] (or [H, W, C]
                with a 1-D `obs`). Checked here for dtype only (a non-uint8 array raises
                ValueError); the server checks cameras and shapes.
        """
        req = act_request(
            self.agent_id, obs, mode=mode, k=k, seed=seed, return_candidates=return_candidates,
            base_chunks=base_chunks, noise=noise, request_id=request_id, images=images,
        )  # fmt: skip
        return ActResult.from_proto(self._unary(self._stub.Act, req))

    def act_stream(
        self, requests: Iterable[Mapping[str, Any] | agent_pb2.ActRequest]
    ) -> Iterator[ActResult | DiceError]:
        """Acts on a stream of requests, replies in request order.

        A refused message does not end the stream: its reply is a `DiceError` (yielded,
        not raised) carrying the code, the server's message and the request id.

        Args:
            requests: Keyword dicts of `act` (`{"obs": ..., "seed": 3}`, with `"images"`
                for an agent with cameras), or prebuilt `ActRequest` messages (sent as
                they are, agent id filled in when empty).
        """

        def messages() -> Iterator[agent_pb2.ActRequest]:
            for r in requests:
                if isinstance(r, agent_pb2.ActRequest):
                    if not r.agent_id:
                        r = agent_pb2.ActRequest(agent_id=self.agent_id, **_fields(r))
                    yield r
                else:
                    yield act_request(self.agent_id, **r)

        try:
            for reply in self._stub.ActStream(messages()):
                if reply.WhichOneof("result") == "error":
                    yield from_code(reply.error.code, reply.error.message, reply.request_id)
                else:
                    yield ActResult.from_proto(reply.response)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None

    # -- experience and learning ------------------------------------------------------

    def push(
        self,
        env_ids: npt.ArrayLike,
        obs: npt.ArrayLike,
        actions: npt.ArrayLike,
        rewards: npt.ArrayLike,
        terminated: npt.ArrayLike,
        truncated: npt.ArrayLike,
        next_obs: npt.ArrayLike,
        *,
        proposal_noise: npt.ArrayLike | None = None,
        proposal_chunks: npt.ArrayLike | None = None,
        final_proposal_noise: npt.ArrayLike | None = None,
        final_proposal_chunks: npt.ArrayLike | None = None,
        images: Images | None = None,
        final_images: Images | None = None,
    ) -> PushResult:
        """Stores N environment steps (possibly of several envs, each in time order).

        Pass the arrays by keyword (`obs=...`, `next_obs=...`): positionally, `obs` and
        `next_obs` have the same shape and a swap is not detected. `push_transitions` takes
        `Transition` objects whose fields are named at construction.

        The push is numbered within this client's session; a push that fails with
        UNAVAILABLE is retried once with the same number, so it is stored at most once.
        A refused push consumes no number.

        Args:
            env_ids: Environment of each step, int [N].
            obs: Observation before each step, [N, obs_dim].
            actions: Action executed, [N, act_dim].
            rewards: Reward, [N].
            terminated: Terminal state reached, bool [N].
            truncated: Episode cut (time limit), bool [N].
            next_obs: Observation after the step, [N, obs_dim].
            proposal_noise: External prior only: latents of M proposals for `obs`,
                [N, M, horizon, act_dim] (kept in replay for TD targets and actor losses).
            proposal_chunks: External prior only: the raw base chunks they made, same shape.
            final_proposal_noise: External prior only: proposals for `next_obs` of the E
                steps that end an episode, in order, [E, M, horizon, act_dim].
            final_proposal_chunks: External prior only: their raw base chunks, same shape.
            images: Required for an agent with cameras (`cameras`), refused otherwise:
                camera name -> uint8 images of `obs`, [N, H, W, C] (the server encodes
                them and stores the features, never the images).
            final_images: Agents with cameras, when some step ends an episode: per
                camera the images of `next_obs` of the E steps that end an episode
                (terminated or truncated), in order, [E, H, W, C] (the next observation
                of any other step is its env's next `obs`), as `final_proposal_noise`.

        Raises:
            ValueError: An image array is not uint8 (nothing is sent).
        """
        image_tensors = _image_map("images", images)
        final_image_tensors = _image_map("final_images", final_images)
        req = agent_pb2.PushTransitionsRequest(
            agent_id=self.agent_id,
            session=self.session,
            env_ids=to_tensor(env_ids, np.int64),
            obs=to_tensor(obs),
            actions=to_tensor(actions),
            rewards=to_tensor(rewards),
            terminated=to_tensor(terminated, np.bool_),
            truncated=to_tensor(truncated, np.bool_),
            next_obs=to_tensor(next_obs),
        )
        for name, value in (
            ("proposal_noise", proposal_noise),
            ("proposal_chunks", proposal_chunks),
            ("final_proposal_noise", final_proposal_noise),
            ("final_proposal_chunks", final_proposal_chunks),
        ):
            if value is not None:
                getattr(req, name).CopyFrom(to_tensor(value))
        if image_tensors is not None:
            req.images.CopyFrom(image_tensors)
        if final_image_tensors is not None:
            req.final_images.CopyFrom(final_image_tensors)
        with self._push_lock:
            req.seq_no = self._next_seq
            reply = self._push_request(req)
            self._next_seq += 1
        return PushResult(
            reply.accepted, reply.duplicate, reply.committed, reply.env_steps, req.seq_no
        )

    def push_transitions(self, transitions: Sequence[Transition]) -> PushResult:
        """Stores the steps of `transitions` in one push (see `push`).

        Each env's steps must be in time order; steps of several envs may be mixed. Every
        step is checked here first (shapes against the agent's dims, finite values, and
        for an agent with cameras one uint8 [H, W, C] image per camera in `images`, and
        in `next_images` where the step ends its episode; no images otherwise), so a bad
        one raises before anything is sent. The `next_images` of the steps that end an
        episode are sent as `push`'s `final_images`. For an external prior's proposals
        use `push`.

        Args:
            transitions: `Transition` objects, at least one.

        Raises:
            TypeError: An item is not a `Transition`.
            ValueError: No transitions, or a field with the wrong shape or a non-finite
                value (the message names `transitions[i].field`).

        Example:
            >>> steps = [Transition(obs=o, action=a, reward=r, terminated=d,  # doctest: +SKIP
            ...                     truncated=False, next_obs=o2)
            ...          for o, a, r, d, o2 in zip(obs, actions, rewards, dones, obs[1:])]
            >>> agent.push_transitions(steps).accepted == len(steps)  # doctest: +SKIP
            True
        """
        items = list(transitions)
        if not items:
            raise ValueError("transitions: expected at least one Transition, got none")
        obs, actions, next_obs = [], [], []
        cameras = self.cameras
        images: dict[str, list[npt.NDArray[np.uint8]]] = {c: [] for c in cameras}
        final_images: dict[str, list[npt.NDArray[np.uint8]]] = {c: [] for c in cameras}
        for i, t in enumerate(items):
            where = f"transitions[{i}]"
            if not isinstance(t, Transition):
                raise TypeError(f"{where}: expected a Transition, got {type(t).__name__}")
            obs.append(_step_field(f"{where}.obs", t.obs, self.obs_dim, "task.obs_dim"))
            actions.append(_step_field(f"{where}.action", t.action, self.act_dim, "task.act_dim"))
            next_obs.append(
                _step_field(f"{where}.next_obs", t.next_obs, self.obs_dim, "task.obs_dim")
            )
            if not math.isfinite(float(t.reward)):
                raise ValueError(f"{where}.reward: expected a finite number, got {t.reward!r}")
            for cam, a in _step_images(f"{where}.images", t.images, cameras).items():
                images[cam].append(a)
            ends = bool(t.terminated) or bool(t.truncated)
            if ends or t.next_images is not None:  # checked wherever given
                nxt = _step_images(f"{where}.next_images", t.next_images, cameras)
                if ends:
                    for cam, a in nxt.items():
                        final_images[cam].append(a)
        stacked: dict[str, Any] = {"images": {c: np.stack(v) for c, v in images.items()}}
        if any(final_images.values()):
            stacked["final_images"] = {c: np.stack(v) for c, v in final_images.items()}
        return self.push(
            env_ids=np.array([int(t.env_id) for t in items], dtype=np.int64),
            obs=np.stack(obs),
            actions=np.stack(actions),
            rewards=np.array([float(t.reward) for t in items], dtype=np.float32),
            terminated=np.array([bool(t.terminated) for t in items], dtype=bool),
            truncated=np.array([bool(t.truncated) for t in items], dtype=bool),
            next_obs=np.stack(next_obs),
            **(stacked if cameras else {}),
        )

    def _push_request(
        self, req: agent_pb2.PushTransitionsRequest
    ) -> agent_pb2.PushTransitionsResponse:
        """Sends a prebuilt push (session and seq_no as set), retrying once on UNAVAILABLE."""
        try:
            return self._stub.PushTransitions(req, timeout=self.timeout)
        except grpc.RpcError as err:
            if isinstance(err, grpc.Call) and err.code() == grpc.StatusCode.UNAVAILABLE:
                return self._unary(self._stub.PushTransitions, req)
            raise from_rpc_error(err) from None

    def train(self, steps: int) -> dict[str, Any]:
        """Runs `steps` gradient steps now (1 ..= 10000).

        Returns:
            `{"steps", "grad_steps", "policy_version", "losses": {name: mean}}` with stable
            loss names such as `critic/loss` and `actor/bc_loss`.
        """
        reply = self._unary(
            self._stub.Train, agent_pb2.TrainRequest(agent_id=self.agent_id, steps=int(steps))
        )
        return {
            "steps": reply.steps,
            "grad_steps": reply.grad_steps,
            "policy_version": reply.policy_version,
            "losses": dict(reply.losses),
        }

    def set_background_training(self, enabled: bool) -> agent_pb2.AgentInfo:
        """Turns the background learner on or off; returns the updated `AgentInfo`."""
        req = agent_pb2.SetBackgroundTrainingRequest(agent_id=self.agent_id, enabled=enabled)
        self._info = self._unary(self._stub.SetBackgroundTraining, req)
        return self._info

    # -- checkpoints and lifetime -----------------------------------------------------

    def save(self, name: str) -> agent_pb2.CheckpointInfo:
        """Saves networks, optimisers, replay and counters as checkpoint `name`."""
        req = agent_pb2.SaveCheckpointRequest(agent_id=self.agent_id, name=name)
        return self._unary(self._stub.SaveCheckpoint, req)

    def load(self, name: str) -> agent_pb2.AgentInfo:
        """Replaces this agent's state with checkpoint `name`.

        What no checkpoint holds goes with the replaced state: the server's push sessions
        (this client's next push starts a new window there, and a push made after the
        checkpoint was saved is stored again if retried), `prior_checkpoints` and pending
        demos.
        """
        req = agent_pb2.LoadCheckpointRequest(agent_id=self.agent_id, name=name)
        self._info = self._unary(self._stub.LoadCheckpoint, req)
        return self._info

    def delete(self) -> None:
        """Removes the agent from the server (its checkpoints stay) and closes the client."""
        self._unary(self._stub.DeleteAgent, self._ref())
        self.close()

    def close(self) -> None:
        """Closes the channel; idempotent. The agent stays on the server."""
        if not self._closed:
            self._closed = True
            self._channel.close()

    def __enter__(self) -> Agent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Agent(address={self.address!r}, agent_id={self.agent_id!r})"

    # -- plumbing ---------------------------------------------------------------------

    def _ref(self) -> agent_pb2.AgentRef:
        return agent_pb2.AgentRef(agent_id=self.agent_id)

    def _unary(self, fn: Callable[..., _T], request: Any) -> _T:
        if self._closed:
            raise ValueError(f"{self!r} is closed")
        return _call(fn, request, self.timeout, self.address)


def _fields(msg: agent_pb2.ActRequest) -> dict[str, Any]:
    return {f.name: v for f, v in msg.ListFields() if f.name != "agent_id"}
