"""Serving a Gymnasium env in-process as the dice.v1 Env service, and `RemoteEnv`, its client.

The library half of the Env service: `serve_env(env)` serves one Gymnasium env from
background threads of this Python process, and `RemoteEnv` is the Gymnasium env a client
sees over such a service (or over the Rust `dice serve-env`). The training driver (`dice
finetune --env-endpoint ADDR`) steps many such services at once. Not to be confused with
`dice_rl.serve_env`, the command line around `serve_env` (`python -m dice_rl.serve_env`), nor
with `dice_rl.server`, which starts the Rust agent server (`dice serve`) as a subprocess.

Example:
    >>> import gymnasium as gym
    >>> import dice_rl
    >>> with dice_rl.serve_env(gym.make("Pendulum-v1")) as server:
    ...     env = dice_rl.RemoteEnv(server.address)
    ...     obs, info = env.reset(seed=0)
    ...     obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ...     env.close()
    ...     (env.observation_space.shape, env.action_space.shape, terminated)
    ((3,), (1,), False)
"""

from __future__ import annotations

import hmac
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass
from typing import Any, SupportsFloat

import grpc
import gymnasium as gym
import numpy as np
import numpy.typing as npt
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from gymnasium import spaces

from dice_rl._proto.dice.v1 import env_pb2, env_pb2_grpc, tensor_pb2
from dice_rl.credentials import Credentials, make_channel
from dice_rl.errors import from_rpc_error
from dice_rl.success import is_success  # also still importable from here (older code)
from dice_rl.tensor import box_from_spec, spec_from_box, to_numpy, to_tensor

__all__ = ["EnvServer", "RemoteEnv", "ServerTls", "env_text", "numeric_info", "serve_env"]

_MIN_TOKEN_BYTES = 16


def env_text(env: gym.Env[Any, Any]) -> dict[str, str]:
    """What `EnvSpec.text` carries for `env`: a string `instruction` on it or a wrapper."""
    try:
        value = env.get_wrapper_attr("instruction")
    except AttributeError:
        value = None
    return {"instruction": value} if isinstance(value, str) else {}


@dataclass(frozen=True)
class ServerTls:
    """TLS material of a served env (PEM bytes), as `[tls]` of `dice serve --config`.

    Attributes:
        certificate_chain: The server's certificate chain.
        private_key: Its key.
        client_ca: CA(s) whose client certificates are required; None: no client
            certificates asked for.
    """

    certificate_chain: bytes
    private_key: bytes
    client_ca: bytes | None = None

    def __repr__(self) -> str:  # never print the key
        return f"ServerTls(client_ca={self.client_ca is not None})"


class _RequireToken(grpc.ServerInterceptor):
    """Refuses calls without a valid bearer token (UNAUTHENTICATED); health stays open.

    A call must carry `authorization: Bearer <token>` with one of `tokens`, compared in
    constant time with every one.
    """

    def __init__(self, tokens: Sequence[str]) -> None:
        self._tokens = [t.encode() for t in tokens]

    def _valid(self, metadata: Sequence[tuple[str, str | bytes]] | None) -> bool:
        header = dict(metadata or ()).get("authorization")
        if isinstance(header, bytes):
            header = header.decode("latin-1")
        if not header or not header.startswith("Bearer "):
            return False
        sent = header[len("Bearer ") :].encode()
        # Compare with every token, so the time does not tell which one nearly matched.
        return any([hmac.compare_digest(sent, t) for t in self._tokens])

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        if details.method.startswith("/grpc.health.v1.Health/") or self._valid(
            details.invocation_metadata
        ):
            return continuation(details)

        def refuse(request: Any, context: grpc.ServicerContext) -> None:
            context.abort(
                grpc.StatusCode.UNAUTHENTICATED,
                "missing or unknown bearer token (send `authorization: Bearer <token>`)",
            )

        return grpc.unary_unary_rpc_method_handler(refuse)


def numeric_info(info: dict[str, Any]) -> dict[str, float]:
    """The scalar numeric entries of a Gymnasium info dict, as floats (others dropped).

    Example:
        >>> numeric_info({"success": True, "x": np.float32(0.5), "v": np.zeros(3), "s": "a"})
        {'success': 1.0, 'x': 0.5}
    """
    out: dict[str, float] = {}
    for key, value in info.items():
        if isinstance(value, bool | int | float | np.bool_ | np.number):
            out[str(key)] = float(value)
        elif isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "biuf":
            out[str(key)] = float(value.reshape(()))
    return out


def _max_episode_steps(env: gym.Env[Any, Any]) -> int | None:
    """The step `env` truncates at: `env.spec.max_episode_steps`, else an int `horizon`.

    The `horizon` attribute (on `env` or a wrapper) is the time limit of the simulator
    adapters of `dice_rl.envs`, which have no Gymnasium spec when made by
    `dice_rl.tasks.make_env`. None when neither is known.
    """
    spec = env.spec
    if spec is not None and spec.max_episode_steps:
        return int(spec.max_episode_steps)
    try:
        horizon = env.get_wrapper_attr("horizon")
    except AttributeError:
        return None
    ok = isinstance(horizon, int | np.integer) and not isinstance(horizon, bool) and horizon > 0
    return int(horizon) if ok else None


def _box(space: gym.Space[Any], what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"{what} space must be a gymnasium.spaces.Box, got {space}")
    return space


class _EnvServicer(env_pb2_grpc.EnvServicer):
    """Serves one env; calls are serialised (a simulator is not thread-safe).

    A Reset after Close builds a fresh env with `factory` when there is one (the closed env
    is dropped), else resets the closed env itself.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        env_id: str | None,
        factory: Callable[[], gym.Env[Any, Any]] | None = None,
    ) -> None:
        self.env = env
        self.factory = factory
        obs_box = _box(env.observation_space, "observation")
        act_box = _box(env.action_space, "action")
        self.act_shape = act_box.shape
        self.act_dim = int(np.prod(act_box.shape))
        flat_obs, flat_act = (
            spaces.Box(b.low.astype(np.float32).ravel(), b.high.astype(np.float32).ravel())
            for b in (obs_box, act_box)
        )
        spec = env.spec
        self.spec = env_pb2.EnvSpec(
            env_id=env_id or (spec.id if spec is not None else type(env.unwrapped).__name__),
            observation=spec_from_box("obs", flat_obs),
            action=spec_from_box("action", flat_act),
            max_episode_steps=_max_episode_steps(env) or 0,
            text=env_text(env),
        )
        self.lock = threading.Lock()
        self.in_episode = False
        self.closed = False

    def GetSpec(  # noqa: N802 (gRPC method name)
        self, request: env_pb2.GetSpecRequest, context: grpc.ServicerContext
    ) -> env_pb2.EnvSpec:
        return self.spec

    def Reset(  # noqa: N802
        self, request: env_pb2.ResetRequest, context: grpc.ServicerContext
    ) -> env_pb2.ResetResponse:
        seed = request.seed if request.HasField("seed") else None
        with self.lock:
            if self.closed and self.factory is not None:
                self.env = self.factory()
            obs, info = self.env.reset(seed=seed)
            self.in_episode, self.closed = True, False
        return env_pb2.ResetResponse(
            obs=to_tensor(np.asarray(obs).ravel()), info=numeric_info(info)
        )

    def Step(  # noqa: N802
        self, request: env_pb2.StepRequest, context: grpc.ServicerContext
    ) -> env_pb2.StepResponse:
        actions = self._actions(request.actions, context)
        observations, rewards = [], []
        terminated = truncated = success = False
        info: dict[str, Any] = {}
        with self.lock:
            if not self.in_episode:
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    "Step: no episode is running (call Reset first; the last one ended or the env "
                    "was closed)",
                )
            for action in actions:
                obs, reward, terminated, truncated, info = self.env.step(
                    action.reshape(self.act_shape)
                )
                observations.append(np.asarray(obs, dtype=np.float32).ravel())
                rewards.append(float(reward))
                success = success or is_success(info)
                if terminated or truncated:
                    self.in_episode = False
                    break
        return env_pb2.StepResponse(
            observations=to_tensor(np.stack(observations)),
            rewards=to_tensor(np.asarray(rewards)),
            terminated=bool(terminated),
            truncated=bool(truncated),
            info=numeric_info(info),
            success=success,
        )

    def Close(  # noqa: N802
        self, request: env_pb2.CloseRequest, context: grpc.ServicerContext
    ) -> env_pb2.CloseResponse:
        with self.lock:
            if not self.closed:
                self.env.close()
                self.closed, self.in_episode = True, False
        return env_pb2.CloseResponse()

    def _actions(
        self, t: tensor_pb2.Tensor, context: grpc.ServicerContext
    ) -> npt.NDArray[np.float32]:
        def refuse(msg: str) -> None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, msg)

        if t.dtype != tensor_pb2.DTYPE_FLOAT32:
            refuse(
                f"actions.dtype: expected DTYPE_FLOAT32, got {tensor_pb2.DType.Name(t.dtype)}"
                if t.dtype in tensor_pb2.DType.values()
                else f"actions.dtype: expected DTYPE_FLOAT32, got {t.dtype}"
            )
        shape = list(t.shape)
        if len(shape) == 1:
            shape = [1, *shape]
        if len(shape) != 2 or shape[0] < 1 or shape[1] != self.act_dim:
            refuse(f"actions.shape: expected [n >= 1, {self.act_dim}], got {list(t.shape)}")
        if len(t.data) != shape[0] * shape[1] * 4:
            refuse(
                f"actions.data: expected {shape[0] * shape[1] * 4} bytes for shape "
                f"{list(t.shape)}, got {len(t.data)}"
            )
        actions = to_numpy(t).reshape(shape)
        if not np.all(np.isfinite(actions)):
            refuse("actions: expected finite values, got NaN or Inf")
        return actions


class EnvServer:
    """A running Env service over one Gymnasium env (made by `serve_env`).

    Args:
        server: The gRPC server.
        port: The bound port.
        host: The bound host.
        servicer: What serves the env.
    """

    def __init__(self, server: grpc.Server, host: str, port: int, servicer: _EnvServicer) -> None:
        self._server = server
        self._servicer = servicer
        self.host = host
        self.port = port
        self._stopped = False

    @property
    def env(self) -> gym.Env[Any, Any]:
        """The env served now: `serve_env`'s, or the last one its `factory` built."""
        return self._servicer.env

    @property
    def address(self) -> str:
        """`host:port` to connect to."""
        return f"{self.host}:{self.port}"

    def wait(self, timeout: float | None = None) -> bool:
        """Blocks until the server stops (or `timeout`); True when it has stopped."""
        return self._server.wait_for_termination(timeout)

    def stop(self, grace: float | None = None) -> None:
        """Stops serving; idempotent. The env (`.env`) is not closed (the caller owns it)."""
        if not self._stopped:
            self._stopped = True
            self._server.stop(grace).wait()

    def __enter__(self) -> EnvServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"EnvServer(address={self.address!r}, env={self.env})"


def serve_env(
    env: gym.Env[Any, Any],
    address: str = "127.0.0.1:0",
    *,
    env_id: str | None = None,
    max_workers: int = 4,
    max_message_bytes: int = 64 * 1024 * 1024,
    tokens: Sequence[str] = (),
    tls: ServerTls | None = None,
    factory: Callable[[], gym.Env[Any, Any]] | None = None,
) -> EnvServer:
    """Serves `env` as the dice.v1 Env service (plus grpc.health.v1) in background threads.

    Spaces must be `Box`es (sent flattened as float32 specs); `Step` executes 1..n actions,
    stopping when the episode ends; infos carry the numeric scalar entries; `success` is
    `info["success"]` or `info["is_success"]` at any executed step. `GetSpec`'s
    `max_episode_steps` is `env.spec.max_episode_steps`, else the env's int `horizon`
    attribute (the time limit of the adapters of `dice_rl.envs`), else 0 (none known).
    `Close` closes the env; a `Reset` afterwards starts a new episode on a fresh env from
    `factory`, or without one on the closed `env` itself (which Gymnasium's own envs
    allow, the simulator adapters of `dice_rl.envs` do not: serve those with a `factory`).

    Args:
        env: The Gymnasium env (owned by the caller: `stop()` does not close it, the
            service's `Close` call does).
        address: `host:port` to bind; port 0 picks a free one (see `.address`).
        env_id: Name in `GetSpec` (default: the env's spec id or class name).
        max_workers: gRPC worker threads (calls on the env are serialised anyway).
        max_message_bytes: Largest message sent and received.
        tokens: Bearer tokens that may call the env (each at least 16 bytes); empty: no
            authentication. Clients: `RemoteEnv(..., credentials=Credentials(token=...))`,
            `dice finetune --env-token`.
        tls: Serve TLS only (and require client certificates with `client_ca`).
        factory: Builds the env anew for a `Reset` after `Close` (the same env as `env`,
            e.g. `lambda: dice_rl.tasks.make_env(task)`); `.env` is then the new one.

    Raises:
        OSError: `address` cannot be bound (in use, or not an address of this host).
        ValueError: A token is shorter than 16 bytes.

    Example:
        >>> import gymnasium as gym
        >>> server = serve_env(gym.make("Pendulum-v1"))
        >>> server.address.startswith("127.0.0.1:")
        True
        >>> server.stop()
    """
    short = [i for i, t in enumerate(tokens) if len(t.encode()) < _MIN_TOKEN_BYTES]
    if short:
        raise ValueError(
            f"tokens[{short[0]}]: expected at least {_MIN_TOKEN_BYTES} bytes, "
            f"got {len(tokens[short[0]].encode())}"
        )
    servicer = _EnvServicer(env, env_id, factory)
    options = [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
    ]
    interceptors = [_RequireToken(tokens)] if tokens else []
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers),
        options=options,
        interceptors=interceptors,
    )
    env_pb2_grpc.add_EnvServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    host = address.rpartition(":")[0]
    try:
        if tls is None:
            bound = server.add_insecure_port(address)
        else:
            creds = grpc.ssl_server_credentials(
                [(tls.private_key, tls.certificate_chain)],
                root_certificates=tls.client_ca,
                require_client_auth=tls.client_ca is not None,
            )
            bound = server.add_secure_port(address, creds)
    except RuntimeError:  # newer grpcio raises where older returned 0
        bound = 0
    if bound == 0:
        raise OSError(
            f"serve_env: could not bind {address} (in use, or not an address of this host)"
        )
    server.start()
    for name in ("", "dice.v1.Env"):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return EnvServer(server, host or "127.0.0.1", bound, servicer)


class RemoteEnv(gym.Env[npt.NDArray[np.float32], npt.NDArray[np.float32]]):
    """A Gymnasium env backed by a dice.v1 Env service (spaces from `GetSpec`).

    `step` is one round trip; `step_chunk` executes several actions in one. Infos are the
    served env's numeric scalar entries (floats) plus `info["success"]`, always a bool:
    False after `reset` unless the served reset info flags a success (as the adapters of
    `dice_rl.envs` give `{"success": False}` locally), the service's success flag after
    `step`. So the infos are the same over `dice serve-env` and `dice_rl.serve_env`.

    Args:
        address: `host:port` of the Env service (`dice serve-env`, `dice_rl.serve_env`).
        timeout: Deadline of each call in seconds.
        credentials: Token and/or TLS for a served env that asks for them.

    Example:
        >>> import gymnasium as gym
        >>> server = serve_env(gym.make("Pendulum-v1"))
        >>> env = RemoteEnv(server.address)
        >>> obs, info = env.reset(seed=1)
        >>> bool(np.allclose(obs, env.reset(seed=1)[0]))
        True
        >>> env.close(); env.close(); server.stop()
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (Gymnasium's attribute)

    def __init__(
        self,
        address: str,
        *,
        timeout: float | None = 60.0,
        credentials: Credentials | None = None,
    ) -> None:
        self.address = address
        self.timeout = timeout
        self._channel = make_channel(address, credentials=credentials)
        self._stub = env_pb2_grpc.EnvStub(self._channel)
        self._closed = False
        self.env_spec: env_pb2.EnvSpec = self._call(self._stub.GetSpec, env_pb2.GetSpecRequest())
        self.observation_space = box_from_spec(self.env_spec.observation)  # type: ignore[assignment]
        self.action_space = box_from_spec(self.env_spec.action)  # type: ignore[assignment]
        self.max_episode_steps = int(self.env_spec.max_episode_steps) or None
        self.text: dict[str, str] = dict(self.env_spec.text)
        """What the served env states once (`EnvSpec.text`), e.g. `instruction`."""
        self.instruction: str | None = self.text.get("instruction")
        """The served env's language instruction, if it has one."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Starts an episode; `seed` seeds the remote env (and this object's np_random).

        Returns:
            The first observation and the reset info, with `info["success"]` a bool
            (`is_success` of the served info: False unless it flags a success).
        """
        super().reset(seed=seed)
        req = env_pb2.ResetRequest()
        if seed is not None:
            req.seed = int(seed)
        reply = self._call(self._stub.Reset, req)
        info: dict[str, Any] = dict(reply.info)
        info["success"] = is_success(info)
        return np.array(to_numpy(reply.obs)), info

    def step(
        self, action: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Gymnasium `step`; `info["success"]` is the service's success flag (a bool)."""
        obs, rewards, terminated, truncated, info = self.step_chunk(
            np.asarray(action, dtype=np.float32).reshape(1, -1)
        )
        return obs[-1], float(rewards[-1]), terminated, truncated, info

    def step_chunk(
        self, actions: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], bool, bool, dict[str, Any]]:
        """Executes actions [n, act_dim] in order in one round trip, stopping at episode end.

        Returns:
            Observations [n_executed, obs_dim], rewards [n_executed], terminated and
            truncated at the last executed step, the info of that step (with "success").
        """
        acts = np.asarray(actions, dtype=np.float32)
        reply = self._call(self._stub.Step, env_pb2.StepRequest(actions=to_tensor(acts)))
        info: dict[str, Any] = dict(reply.info)
        info["success"] = bool(reply.success)
        return (
            np.array(to_numpy(reply.observations)),
            np.array(to_numpy(reply.rewards)),
            bool(reply.terminated),
            bool(reply.truncated),
            info,
        )

    def close(self) -> None:
        """Closes the remote simulator and the channel; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stub.Close(env_pb2.CloseRequest(), timeout=self.timeout)
        except grpc.RpcError:
            pass  # The service may already be gone; closing must not fail.
        finally:
            self._channel.close()

    def _call(self, fn: Any, request: Any) -> Any:
        try:
            return fn(request, timeout=self.timeout)
        except grpc.RpcError as err:
            raise from_rpc_error(err, self.address, "dice serve-env` or `serve_env") from None

    def __repr__(self) -> str:
        return f"<RemoteEnv {self.env_spec.env_id} at {self.address}>"
