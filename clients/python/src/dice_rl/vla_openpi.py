"""An openpi policy server as the external prior: `OpenPiPolicy`, and a stand-in server.

openpi (Physical Intelligence's pi0 / pi0-FAST / pi0.5 code) serves a policy over a
websocket (`scripts/serve_policy.py`); `openpi-client` is its client: msgpack messages
with numpy arrays (`openpi_client.msgpack_numpy`), the server's metadata first, then one
observation dict per request, answered by a dict with `"actions"`. `OpenPiPolicy` is a
`dice_rl.vla.LatentPolicy` whose base chunks come from such a server:

- `sample(obs, noise)`: one `infer` request per (observation, proposal): `request(row)` (your
  function of a raw observation row: the openpi observation dict, images, state, prompt)
  plus the proposal's noise under `noise_key` (default `"noise"`), float32
  `noise_shape` (default [horizon, act_dim]; a larger shape gets the agent's noise in its
  top-left [horizon, act_dim] block and zeros elsewhere). The answer's `"actions"` must be
  [H', act_dim] with H' >= horizon; the first `horizon` rows are the chunk.
- `embed(obs)`: your function of the raw observations, [S, ...] -> [S, latent_dim]
  (default: the rows flattened, so `latent_dim` is the flat observation's length).

What the server must do with the noise. openpi's models integrate the flow from noise
they draw themselves unless given one: `Pi0.sample_actions(rng, observation, *, num_steps,
noise=None)` (JAX and PyTorch) starts from `noise` when it is given, and openpi's
`Policy.infer(obs, *, noise=None)` passes its `noise` argument (float32 [action_horizon,
action_dim], the model's padded action_dim, e.g. [50, 32] for `Pi0Config`'s defaults; a
batch axis is added) on to `sample_actions`. openpi's `WebsocketPolicyServer` calls
`policy.infer(obs)` without it, so the key must be taken out of the observation and passed
on, by serving a wrapper such as:

.. code-block:: python

    class NoiseFromObs(openpi_client.base_policy.BasePolicy):
        def __init__(self, policy):  # an openpi.policies.policy.Policy
            self._policy = policy

        def infer(self, obs):
            obs = dict(obs)
            noise = obs.pop("noise")  # before the input transforms see the dict
            return self._policy.infer(obs, noise=np.asarray(noise, np.float32))

    WebsocketPolicyServer(NoiseFromObs(policy), host="0.0.0.0", port=8000).serve_forever()

With that, the chunks are a deterministic function of the observation and the noise (the
DICE agent conditions its residual on the noise and keeps it in replay): a server that
ignores the key answers with chunks of noise the agent never saw. Set `noise_shape` to
the model's [action_horizon, action_dim]; the output transforms' `"actions"` (cut to the
robot's action dims) are what comes back.

`serve_standin(policy, host, port)` serves any `LatentPolicy` that way (the same framing
and handshake, `request` = `{"state": row}`), for tests and for trying the loop without
openpi.

Needs `openpi-client` (and its `websockets`, `msgpack`), in `.venv-vla`: `bash
scripts/setup_vla.sh`.

Example:
    >>> from dice_rl.vla import TorchFlowPolicy
    >>> from dice_rl.vla_openpi import OpenPiPolicy, serve_standin
    >>> flow = TorchFlowPolicy.mlp(latent_dim=6, horizon=4, act_dim=2, hidden=(16,), seed=0)
    >>> with serve_standin(flow) as server:                  # 127.0.0.1, a free port
    ...     with OpenPiPolicy("127.0.0.1", server.port, latent_dim=6, horizon=4,
    ...                       act_dim=2) as policy:
    ...         obs = np.zeros((2, 6), np.float32)
    ...         noise = np.random.default_rng(0).standard_normal((2, 3, 4, 2), np.float32)
    ...         chunks = policy.sample(obs, noise)
    >>> bool(np.allclose(chunks, flow.sample(obs, noise), atol=1e-6)), server.requests
    (True, 6)
"""

from __future__ import annotations

import http
import logging
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

_SETUP = "bash scripts/setup_vla.sh"
try:
    import websockets.exceptions
    import websockets.frames
    import websockets.http11
    import websockets.sync.server
    from openpi_client import msgpack_numpy
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
except ModuleNotFoundError as _err:
    raise ModuleNotFoundError(
        f"dice_rl.vla_openpi needs openpi-client ({_err.name} is not installed): run "
        f"`{_SETUP}` and use .venv-vla/bin/python, or `pip install --no-deps "
        "openpi-client==0.1.2 dm-tree msgpack pillow websockets` (openpi-client declares "
        "numpy<2 but runs on numpy 2)",
        name=_err.name,
    ) from _err

from dice_rl.vla import LatentPolicy, check_policy  # noqa: E402 - after the import error

__all__ = ["OpenPiPolicy", "StandinServer", "serve_standin"]

F32 = npt.NDArray[np.float32]
Request = Callable[[F32], dict[str, Any]]
Embed = Callable[[F32], npt.ArrayLike]
log = logging.getLogger(__name__)


def _state_request(row: F32) -> dict[str, Any]:
    """The default request: `{"state": row}` (what `serve_standin` reads)."""
    return {"state": row}


def _flat(obs: F32) -> F32:
    """The default embedding: each observation row flattened."""
    return obs.reshape(len(obs), -1)


def _positive(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


class OpenPiPolicy(LatentPolicy):
    """A `dice_rl.vla.LatentPolicy` whose base chunks come from an openpi policy server.

    See the module's docstring for the protocol and what the server does with the noise.

    Args:
        host: The server's host, or a `ws://` / `wss://` URI.
        port: Its port (None: the URI's).
        latent_dim: D, length of `embed`'s rows (the agent's `task.obs_dim`).
        horizon: h, steps per chunk.
        act_dim: A, action length (the answer's `"actions"` columns).
        embed: Raw observations [S, ...] -> latents [S, latent_dim] (None: flattened).
        request: One raw observation row -> the openpi observation dict (None:
            `{"state": row}`). The noise is added under `noise_key`.
        noise_key: The key the noise travels under.
        noise_shape: Shape of the noise sent, at least (horizon, act_dim) (None: that).
        api_key: Sent as `Authorization: Api-Key ...` when set.
        client: An object with openpi's `infer(dict) -> dict` to use instead of
            connecting (`host`, `port` and `api_key` are then ignored).
    """

    def __init__(
        self,
        host: str = "localhost",
        port: int | None = 8000,
        *,
        latent_dim: int,
        horizon: int,
        act_dim: int,
        embed: Embed | None = None,
        request: Request | None = None,
        noise_key: str = "noise",
        noise_shape: tuple[int, int] | None = None,
        api_key: str | None = None,
        client: Any = None,
    ) -> None:
        self._latent_dim = _positive("latent_dim", latent_dim)
        self._horizon = _positive("horizon", horizon)
        self._act_dim = _positive("act_dim", act_dim)
        shape = (self._horizon, self._act_dim) if noise_shape is None else tuple(noise_shape)
        if len(shape) != 2 or shape[0] < self._horizon or shape[1] < self._act_dim:
            raise ValueError(
                f"noise_shape: expected (rows >= horizon = {self._horizon}, columns >= "
                f"act_dim = {self._act_dim}), got {shape}"
            )
        self.noise_shape: tuple[int, int] = (int(shape[0]), int(shape[1]))
        self.noise_key = noise_key
        self._embed_fn: Embed = embed if embed is not None else _flat
        self.request: Request = request if request is not None else _state_request
        self.client = client if client is not None else WebsocketClientPolicy(host, port, api_key)
        self.requests = 0
        """`infer` requests sent so far."""

    # -- LatentPolicy -------------------------------------------------------------------

    @property
    def latent_dim(self) -> int:
        """D: length of the latents."""
        return self._latent_dim

    @property
    def horizon(self) -> int:
        """h: steps per chunk."""
        return self._horizon

    @property
    def act_dim(self) -> int:
        """A: action length."""
        return self._act_dim

    @property
    def metadata(self) -> dict[str, Any]:
        """The metadata the server sent when the connection opened ({} without one)."""
        get = getattr(self.client, "get_server_metadata", None)
        return dict(get()) if get is not None else {}

    def embed(self, obs: npt.ArrayLike) -> F32:
        """`embed(obs)`: raw observations [S, ...] -> float32 [S, latent_dim]."""
        rows = np.asarray(obs, dtype=np.float32)
        return np.asarray(self._embed_fn(rows), dtype=np.float32)

    def sample(self, obs: npt.ArrayLike, noise: npt.ArrayLike) -> F32:
        """Base chunks float32 [S, K, h, A]: one request per observation and proposal."""
        rows = np.asarray(obs, dtype=np.float32)
        z = np.asarray(noise, dtype=np.float32)
        want = (self.horizon, self.act_dim)
        if z.ndim != 4 or z.shape[0] != len(rows) or z.shape[2:] != want:
            raise ValueError(
                f"noise: expected shape ({len(rows)}, K, {want[0]}, {want[1]}) (S observations "
                f"x K x horizon x act_dim), got {z.shape}"
            )
        out = np.empty(z.shape, np.float32)
        for s, row in enumerate(rows):
            base = self.request(row)
            for k in range(z.shape[1]):
                sent = np.zeros(self.noise_shape, np.float32)
                sent[: want[0], : want[1]] = z[s, k]
                answer = self.client.infer({**base, self.noise_key: sent})
                self.requests += 1
                out[s, k] = self._chunk(answer, s, k)
        return out

    def _chunk(self, answer: Any, s: int, k: int) -> F32:
        """The first `horizon` rows of the answer's `"actions"`, checked."""
        where = f"the server's answer for observation {s}, proposal {k}"
        if not isinstance(answer, dict) or "actions" not in answer:
            keys = sorted(map(str, answer)) if isinstance(answer, dict) else type(answer).__name__
            raise ValueError(f"actions: missing from {where} (got {keys})")
        actions = np.asarray(answer["actions"], dtype=np.float32)
        h, a = self.horizon, self.act_dim
        if actions.ndim != 2 or actions.shape[0] < h or actions.shape[1] != a:
            raise ValueError(
                f"actions: {where} has shape {actions.shape}, expected ({h} or more, {a}) "
                "(action_horizon x act_dim; the first horizon rows are the chunk)"
            )
        if not np.isfinite(actions[:h]).all():
            raise ValueError(f"actions: {where} has non-finite values")
        return actions[:h]

    def close(self) -> None:
        """Closes the websocket (when this policy opened one)."""
        ws = getattr(self.client, "_ws", None)
        if ws is not None:
            ws.close()

    def __enter__(self) -> OpenPiPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- a stand-in server ----------------------------------------------------------------


class StandinServer:
    """A running `serve_standin` server (a daemon thread); `close()` stops it."""

    def __init__(self, server: websockets.sync.server.Server, counter: list[int]) -> None:
        self._server = server
        self._counter = counter
        self.host, self.port = server.socket.getsockname()[:2]
        """Where it listens (the port the OS picked for port 0)."""
        self._thread = threading.Thread(target=server.serve_forever, daemon=True)
        self._thread.start()

    @property
    def requests(self) -> int:
        """`infer` requests answered so far (errors included)."""
        return self._counter[0]

    def close(self) -> None:
        """Stops serving and waits for the thread."""
        self._server.shutdown()
        self._thread.join(timeout=10)

    def __enter__(self) -> StandinServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_standin(
    policy: LatentPolicy,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    noise_key: str = "noise",
    state_key: str = "state",
    metadata: dict[str, Any] | None = None,
) -> StandinServer:
    """Serves `policy` over openpi's websocket protocol, taking the noise from the request.

    As openpi's `WebsocketPolicyServer`: on connection the metadata is sent first (msgpack);
    then each binary message is an observation dict, answered by `{"actions": ...,
    "server_timing": {"infer_ms": ...}}`; a failed request is answered by its traceback as a
    text frame and the connection is closed (1011), which `openpi_client` raises as a
    RuntimeError. `GET /healthz` answers 200. Each request's chunk is
    `policy.sample(obs[state_key][None], noise[None, None])[0, 0]` with `noise =
    obs[noise_key][:horizon, :act_dim]`, as it comes from `policy` (shapes unchecked).

    Args:
        policy: The policy whose chunks are served.
        host: The address to listen on.
        port: The port (0: one the OS picks; see `StandinServer.port`).
        noise_key: The observation key the noise comes under.
        state_key: The observation key of the row `policy.sample` gets.
        metadata: Sent on connection (default: the policy's dims).
    """
    _, h, a = check_policy(policy)
    meta = metadata if metadata is not None else {"horizon": h, "act_dim": a, "standin": True}
    counter = [0]

    def answer(obs: dict[str, Any]) -> dict[str, Any]:
        if noise_key not in obs or state_key not in obs:
            raise KeyError(f"the observation needs {state_key!r} and {noise_key!r}: {list(obs)}")
        noise = np.asarray(obs[noise_key], dtype=np.float32)[:h, :a]
        state = np.asarray(obs[state_key], dtype=np.float32)
        start = time.monotonic()
        chunk = np.asarray(policy.sample(state[None], noise[None, None]))[0, 0]
        return {"actions": chunk, "server_timing": {"infer_ms": 1e3 * (time.monotonic() - start)}}

    def handler(conn: websockets.sync.server.ServerConnection) -> None:
        packer = msgpack_numpy.Packer()
        conn.send(packer.pack(meta))
        while True:
            try:
                message = conn.recv()
            except websockets.exceptions.ConnectionClosed:
                return
            counter[0] += 1
            try:
                conn.send(packer.pack(answer(msgpack_numpy.unpackb(message))))
            except Exception:
                log.exception("serve_standin: request failed")
                conn.send(traceback.format_exc())
                conn.close(
                    code=websockets.frames.CloseCode.INTERNAL_ERROR,
                    reason="Internal server error. Traceback included in previous frame.",
                )
                return

    def health(
        conn: websockets.sync.server.ServerConnection, request: Any
    ) -> websockets.http11.Response | None:
        if request.path == "/healthz":
            return conn.respond(http.HTTPStatus.OK, "OK\n")
        return None

    server = websockets.sync.server.serve(
        handler, host, port, compression=None, max_size=None, process_request=health
    )
    return StandinServer(server, counter)
