"""The client side of the external-prior (VLA) path: your own generative policy as the prior.

An agent created with `prior.kind = "external"` never samples a prior itself. The client
owns the policy (a VLA such as pi0, or any flow / diffusion model) and, for every state,
sends what the server's residual and critics see as the observation (a *latent* of the
raw observation) together with base chunks and the noise that made them:

- `LatentPolicy`: the interface. `embed(obs)` -> latent float32 [S, D]; `sample(obs,
  noise)` -> base chunks [S, K, h, A] from noise [S, K, h, A], deterministic given the
  noise (the flow is integrated from the latents the client drew).
- `TorchFlowPolicy`: any PyTorch flow-matching velocity network `velocity(t, cond, x)`
  (plus an optional encoder for `embed`), integrated with forward Euler; `FlowMLP` is a
  small reference velocity net and `pretrain_flow` trains one with the rectified-flow loss
  on demo chunks (`demo_chunks`), so a prior can be pretrained client-side.
- `VlaRunner`: `dice_rl.VectorRunner` for an external-prior agent. Each act call sends the
  latents, K base chunks and their noise (drawn from the runner's seeded numpy
  Generator); each push sends latents for `obs` / `next_obs` with M =
  `replay.proposal_cache` proposals per state and the final state's proposals of every
  episode that ends, which the server keeps in replay (training never calls the prior).
- `upload_demos` / `demo_episodes`: demos with latents and M proposals per observation;
  `act_kwargs` / `push`: the same two wire steps for a loop of your own;
  `external_overrides`: the `Agent.create` overrides that match a policy.

Example:
    >>> import numpy as np
    >>> from dice_rl.vla import TorchFlowPolicy
    >>> policy = TorchFlowPolicy.mlp(latent_dim=6, horizon=4, act_dim=2, seed=0)
    >>> obs = np.zeros((3, 6), np.float32)
    >>> noise = np.random.default_rng(0).standard_normal((3, 5, 4, 2), np.float32)
    >>> chunks = policy.sample(obs, noise)  # K = 5 base chunks for each of 3 states
    >>> chunks.shape, policy.embed(obs).shape
    ((3, 5, 4, 2), (3, 6))
    >>> bool((policy.sample(obs, noise) == chunks).all())  # a function of the noise
    True
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Protocol, cast, runtime_checkable

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium.vector import VectorEnv
from torch import nn

from dice_rl import evaluation
from dice_rl.client import ActMode, ActResult, Agent, PushResult, UploadResult
from dice_rl.demos import Episode
from dice_rl.evaluation import EVAL_SEED
from dice_rl.gym import VectorRunner, _check_space, _Rows

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "FlowMLP",
    "LatentPolicy",
    "TorchFlowPolicy",
    "VlaRunner",
    "act_kwargs",
    "check_policy",
    "check_training",
    "demo_chunks",
    "demo_episodes",
    "evaluate_episodes",
    "external_overrides",
    "fit",
    "pretrain_flow",
    "proposal_cache",
    "propose",
    "push",
    "train_mode",
    "upload_demos",
]

F32 = npt.NDArray[np.float32]


@runtime_checkable
class LatentPolicy(Protocol):
    """A generative chunk policy the client runs itself (a VLA, a flow or diffusion model).

    The agent never sees raw observations: it sees `embed(obs)`, and scores and corrects
    the chunks `sample(obs, noise)` makes. `sample` must be a deterministic function of
    `(obs, noise)`: the server keeps the noise with each chunk (the residual actor is
    conditioned on it).

    Any object with these members is a `LatentPolicy` (no need to inherit from it).
    """

    @property
    def latent_dim(self) -> int:
        """D: length of `embed`'s rows (the agent's `task.obs_dim`)."""
        ...

    @property
    def horizon(self) -> int:
        """h: steps per chunk (the agent's `task.horizon`)."""
        ...

    @property
    def act_dim(self) -> int:
        """A: action length (the agent's `task.act_dim`)."""
        ...

    def embed(self, obs: npt.NDArray[np.float32]) -> npt.ArrayLike:
        """The latent of each raw observation: [S, ...] -> float32 [S, latent_dim]."""
        ...

    def sample(self, obs: npt.NDArray[np.float32], noise: npt.NDArray[np.float32]) -> npt.ArrayLike:
        """Base chunks [S, K, horizon, act_dim] from noise [S, K, horizon, act_dim]."""
        ...


def check_policy(policy: LatentPolicy) -> tuple[int, int, int]:
    """`(latent_dim, horizon, act_dim)` of `policy`; TypeError / ValueError when malformed."""
    if not isinstance(policy, LatentPolicy):
        raise TypeError(
            f"policy: expected a LatentPolicy (latent_dim, horizon, act_dim, embed, sample), "
            f"got {type(policy).__name__}"
        )
    dims = []
    for name in ("latent_dim", "horizon", "act_dim"):
        value = getattr(policy, name)
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"policy.{name}: expected an integer >= 1, got {value!r}")
        dims.append(int(value))
    return dims[0], dims[1], dims[2]


def _embed(policy: LatentPolicy, obs: npt.NDArray[np.float32], field: str) -> F32:
    """`policy.embed(obs)` checked: float32 [S, latent_dim], finite."""
    out = np.asarray(policy.embed(obs), dtype=np.float32)
    want = (len(obs), int(policy.latent_dim))
    if out.shape != want:
        raise ValueError(
            f"{field}: policy.embed returned shape {out.shape}, expected {want} "
            "(S observations x latent_dim)"
        )
    if not np.isfinite(out).all():
        raise ValueError(f"{field}: policy.embed returned non-finite values")
    return out


def _sample(policy: LatentPolicy, obs: npt.NDArray[np.float32], noise: F32, field: str) -> F32:
    """`policy.sample(obs, noise)` checked: float32 of `noise`'s shape, finite."""
    out = np.asarray(policy.sample(obs, noise), dtype=np.float32)
    if out.shape != noise.shape:
        raise ValueError(
            f"{field}: policy.sample returned shape {out.shape}, expected {noise.shape} "
            "(the noise's shape: S x K x horizon x act_dim)"
        )
    if not np.isfinite(out).all():
        raise ValueError(f"{field}: policy.sample returned non-finite values")
    return out


def propose(
    policy: LatentPolicy,
    obs: npt.ArrayLike,
    k: int,
    rng: np.random.Generator,
    *,
    field: str = "base_chunks",
) -> tuple[F32, F32]:
    """K proposals per observation: noise from `rng` and the base chunks it makes.

    Args:
        policy: The policy.
        obs: Raw observations [S, ...].
        k: Proposals per observation.
        rng: Where the standard-normal noise comes from.
        field: The request field named in errors.

    Returns:
        `(noise, chunks)`, both float32 [S, k, horizon, act_dim].
    """
    rows = np.asarray(obs, dtype=np.float32)
    _, h, a = check_policy(policy)
    noise = rng.standard_normal((len(rows), int(k), h, a), dtype=np.float32)
    return noise, _sample(policy, rows, noise, field)


def _config(agent: Agent) -> dict[str, Any]:
    return tomllib.loads(agent.info.config_toml)


def proposal_cache(agent: Agent) -> int:
    """M: the proposals per state an external-prior agent keeps (`replay.proposal_cache`).

    Raises:
        ValueError: The agent's prior is not external.
    """
    if agent.info.prior_kind != "external":
        raise ValueError(
            f"agent {agent.agent_id!r}: prior_kind is {agent.info.prior_kind!r}; dice_rl.vla "
            'needs an agent created with prior.kind = "external" (see external_overrides)'
        )
    return int(_config(agent)["replay"]["proposal_cache"])


def _check_agent(agent: Agent, policy: LatentPolicy) -> int:
    """Checks `policy`'s dims against the agent's; returns M."""
    m = proposal_cache(agent)
    d, h, a = check_policy(policy)
    for name, mine, theirs, key in (
        ("latent_dim", d, agent.obs_dim, "task.obs_dim"),
        ("horizon", h, agent.horizon, "task.horizon"),
        ("act_dim", a, agent.act_dim, "task.act_dim"),
    ):
        if mine != theirs:
            raise ValueError(
                f"policy.{name} = {mine} but agent {agent.agent_id!r} has {key} = {theirs}: "
                f"create the agent with -s {key}={mine} (external_overrides)"
            )
    return m


def external_overrides(policy: LatentPolicy, proposals: int = 8) -> dict[str, Any]:
    """`Agent.create` overrides for an external prior with `policy`'s dims.

    Args:
        policy: The policy whose latents and chunks the agent will see.
        proposals: M, proposals kept per state in replay (`replay.proposal_cache`).

    Example:
        >>> policy = TorchFlowPolicy.mlp(latent_dim=6, horizon=4, act_dim=2, seed=0)
        >>> external_overrides(policy, proposals=4)  # doctest: +NORMALIZE_WHITESPACE
        {'prior.kind': 'external', 'replay.proposal_cache': 4, 'task.obs_dim': 6,
         'task.horizon': 4, 'task.act_dim': 2}
    """
    d, h, a = check_policy(policy)
    return {
        "prior.kind": "external",
        "replay.proposal_cache": int(proposals),
        "task.obs_dim": d,
        "task.horizon": h,
        "task.act_dim": a,
    }


# -- acting and pushing ----------------------------------------------------------------


def act_kwargs(
    agent: Agent,
    policy: LatentPolicy,
    obs: npt.ArrayLike,
    rng: np.random.Generator,
    *,
    mode: ActMode,
    k: int | None = None,
) -> dict[str, Any]:
    """`Agent.act`'s arguments for raw observations `obs` [S, ...] (all but `seed`).

    The latents, and K base chunks with their noise: K = `k` (or the agent's `act.k`) for
    best-of-N, 1 for the one-latent modes. `mode` must be explicit: what the agent's rollout
    default means (`VlaRunner` resolves it) decides K.

    Example:
        >>> kwargs = act_kwargs(agent, policy, obs, rng, mode="best_of_n")  # doctest: +SKIP
        >>> agent.act(**kwargs, seed=0).chunks.shape                      # doctest: +SKIP
        (1, 4, 2)
    """
    rows = np.asarray(obs, dtype=np.float32)
    kk = (k or int(agent.info.default_k)) if mode == "best_of_n" else 1
    noise, base = propose(policy, rows, kk, rng, field="base_chunks")
    return {
        "obs": _embed(policy, rows, "obs"),
        "mode": mode,
        "k": kk if mode == "best_of_n" else None,
        "base_chunks": base,
        "noise": noise,
    }


def push(
    agent: Agent,
    policy: LatentPolicy,
    rng: np.random.Generator,
    *,
    env_ids: npt.ArrayLike,
    obs: npt.ArrayLike,
    actions: npt.ArrayLike,
    rewards: npt.ArrayLike,
    terminated: npt.ArrayLike,
    truncated: npt.ArrayLike,
    next_obs: npt.ArrayLike,
    proposals: int | None = None,
) -> PushResult:
    """`Agent.push` of N raw steps: latents, and M proposals per state from `policy`.

    `obs` and `next_obs` (raw, [N, ...]) are sent as their latents; `proposal_noise` /
    `proposal_chunks` are M proposals for every `obs`, and `final_proposal_*` M for the
    `next_obs` of each step that ends an episode (terminated or truncated), in order.

    Args:
        agent: An external-prior agent.
        policy: The policy (its dims must match the agent's).
        rng: Where the proposals' noise comes from.
        env_ids: Environment of each step, [N].
        obs: Raw observation before each step, [N, ...].
        actions: Action executed, [N, act_dim].
        rewards: Reward, [N].
        terminated: Terminal state reached, [N].
        truncated: Episode cut, [N].
        next_obs: Raw observation after each step, [N, ...].
        proposals: M (None: the agent's `replay.proposal_cache`).
    """
    m = _check_agent(agent, policy) if proposals is None else int(proposals)
    raw, raw_next = np.asarray(obs, dtype=np.float32), np.asarray(next_obs, dtype=np.float32)
    ends = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
    noise, chunks = propose(policy, raw, m, rng, field="proposal_chunks")
    finals: dict[str, F32] = {}
    if ends.any():
        f_noise, f_chunks = propose(policy, raw_next[ends], m, rng, field="final_proposal_chunks")
        finals = {"final_proposal_noise": f_noise, "final_proposal_chunks": f_chunks}
    latents = _embed(policy, np.concatenate([raw, raw_next]), "obs")
    return agent.push(
        env_ids=env_ids,
        obs=latents[: len(raw)],
        actions=actions,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        next_obs=latents[len(raw) :],
        proposal_noise=noise,
        proposal_chunks=chunks,
        **finals,
    )


class VlaRunner(VectorRunner):
    """`dice_rl.VectorRunner` for an agent whose prior is external: your policy proposes.

    Everything `VectorRunner` does holds (chunks from index 0 of every episode, one act
    call per round for the envs whose queue ran out, actions clipped to the action space,
    episodes ending at the success step, every executed step pushed, the same counters
    and `episodes` records); what changes is what goes over the wire:

    - each act call sends `policy.embed` of the envs' raw observations, K base chunks from
      `policy.sample` and their noise (drawn from `np.random.default_rng(noise_seed)`);
      K = `k` (or `act.k`) for best-of-N, 1 in the one-latent modes. With `mode=None` the
      runner resolves the agent's rollout default itself, as the server would (residual
      until `act.warmup_vector_steps` and `act.warmup_env_steps` have passed, then
      best-of-N), from the agent's counters before each act call, and sends it explicitly;
    - each push (one per `step()`) sends latents for `obs` and `next_obs`, M =
      `replay.proposal_cache` proposals for every `obs` and M for the final observation of
      every episode that ended (see `push`).

    The observations may have any shape the policy takes ([obs...] per env, a `Box`);
    the agent's `task.obs_dim` is `policy.latent_dim`.

    Args:
        envs: A `gymnasium.vector.VectorEnv`, or one `gymnasium.Env` (run as a vector of
            one).
        agent: An agent created with `prior.kind = "external"` and the policy's dims
            (`external_overrides`).
        policy: The `LatentPolicy` whose chunks the agent scores and corrects.
        noise_seed: Seed of the numpy Generator every noise draw comes from.
        mode: Act mode (None: the agent's rollout default, resolved here).
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        act_seed: When set, act call j uses seed `act_seed + j`.
        push: Push the transitions (False for evaluation).
        end_on_success: End an env's episode at its success step.
        env_id_offset: Env ids pushed are `env_id_offset + i`.
        clip_actions: Clip every executed (and pushed) action to the action space.

    Example:
        >>> policy = TorchFlowPolicy.mlp(6, 4, 2, seed=0)              # doctest: +SKIP
        >>> overrides = external_overrides(policy, proposals=8)       # doctest: +SKIP
        >>> agent = dice_rl.Agent.create(addr, "builtin", overrides)   # doctest: +SKIP
        >>> upload_demos(agent, policy, demos)                         # doctest: +SKIP
        >>> agent.pretrain().done          # fits the normaliser, trains nothing  # doctest: +SKIP
        True
        >>> runner = VlaRunner(envs, agent, policy, noise_seed=0)      # doctest: +SKIP
        >>> runner.run(10, seed=0)["env_steps"]  # 2 envs x 10 chunks x h = 4  # doctest: +SKIP
        80
    """

    def __init__(
        self,
        envs: VectorEnv[Any, Any, Any] | gym.Env[Any, Any],
        agent: Agent,
        policy: LatentPolicy,
        *,
        noise_seed: int | None = 0,
        mode: ActMode | None = None,
        k: int | None = None,
        act_seed: int | None = None,
        push: bool = True,
        end_on_success: bool = True,
        env_id_offset: int = 0,
        clip_actions: bool = True,
    ) -> None:
        if not isinstance(envs, VectorEnv):
            if not isinstance(envs, gym.Env):
                raise TypeError(
                    f"envs: expected a gymnasium VectorEnv or Env, got {type(envs).__name__}"
                )
            one = envs
            envs = gym.vector.SyncVectorEnv([lambda: one])
        self.policy = policy
        self.proposals = _check_agent(agent, policy)
        """M: proposals pushed per state (the agent's `replay.proposal_cache`)."""
        config = _config(agent)["act"]
        self._warmup = (int(config["warmup_vector_steps"]), int(config["warmup_env_steps"]))
        self._warmed_up = False
        self.rng = np.random.default_rng(noise_seed)
        """The Generator every noise draw (act candidates, pushed proposals) comes from."""
        super().__init__(
            envs, agent, mode=mode, k=k, act_seed=act_seed, push=push,
            end_on_success=end_on_success, env_id_offset=env_id_offset,
            clip_actions=clip_actions,
        )  # fmt: skip

    def __repr__(self) -> str:
        return f"VlaRunner({self.envs}, {self.agent}, {type(self.policy).__name__})"

    def rollout_mode(self) -> ActMode:
        """The mode of the next act call: `mode`, or the agent's rollout default now."""
        if self.mode is not None:
            return self.mode
        if not self._warmed_up:  # counters only grow: once warmed up, always
            c = self.agent.describe().counters
            vector, env = self._warmup
            self._warmed_up = c.vector_steps + 1e-6 >= vector and c.env_steps >= env
        return "best_of_n" if self._warmed_up else "residual"

    def _check_env_spaces(self) -> None:
        _check_space("action", self.single_action_space, self.agent.act_dim, "task.act_dim")

    def _act_kwargs(self, obs: npt.NDArray[Any]) -> dict[str, Any]:
        return act_kwargs(
            self.agent, self.policy, obs, self.rng, mode=self.rollout_mode(), k=self.k
        )

    def _push_rows(self, rows: _Rows) -> int:
        n = len(rows)
        if n:
            push(self.agent, self.policy, self.rng, **rows.columns(), proposals=self.proposals)
        return n


# -- demonstrations --------------------------------------------------------------------


def demo_episodes(
    policy: LatentPolicy,
    episodes: Iterable[Episode],
    proposals: int,
    rng: np.random.Generator,
) -> list[Episode]:
    """The episodes as an external-prior agent takes them: latents and M proposals.

    Each episode's raw observations [T+1, ...] become `policy.embed`'s latents, with
    `proposal_noise` / `proposal_chunks` [T+1, M, horizon, act_dim] from `policy.sample`.

    Args:
        policy: The policy.
        episodes: Demo episodes with raw observations.
        proposals: M per observation.
        rng: Where the proposals' noise comes from.
    """
    out = []
    for i, ep in enumerate(episodes):
        where = f"episodes[{i}]"
        noise, chunks = propose(policy, ep.obs, proposals, rng, field=f"{where}.proposal_chunks")
        out.append(
            Episode(
                obs=_embed(policy, ep.obs, f"{where}.obs"),
                actions=ep.actions,
                rewards=ep.rewards,
                terminated=ep.terminated,
                proposal_noise=noise,
                proposal_chunks=chunks,
            )
        )
    return out


def upload_demos(
    agent: Agent, policy: LatentPolicy, episodes: Iterable[Episode], *, seed: int | None = 0
) -> UploadResult:
    """Uploads demos with raw observations to an external-prior agent (`demo_episodes`).

    M is the agent's `replay.proposal_cache`; the noise comes from
    `np.random.default_rng(seed)`. Every episode is checked before anything is sent, and
    the upload is all-or-nothing. `agent.pretrain()` then fits the normaliser and fills
    the demo buffer (an external prior is not trained by the server).
    """
    m = _check_agent(agent, policy)
    return agent.upload_demos(demo_episodes(policy, episodes, m, np.random.default_rng(seed)))


def demo_chunks(episodes: Iterable[Episode], horizon: int) -> tuple[F32, F32]:
    """Every `(s_t, a_{t:t+h})` of the episodes, for `pretrain_flow`.

    Chunks are padded past an episode's end with its last action, as the server's replay
    does.

    Returns:
        Raw observations [N, ...] and action chunks [N, horizon, act_dim], N = sum of T.
    """
    obs, chunks = [], []
    for ep in episodes:
        t = len(ep)
        idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None], t - 1)
        obs.append(ep.obs[:t])
        chunks.append(ep.actions[idx])
    return np.concatenate(obs).astype(np.float32), np.concatenate(chunks).astype(np.float32)


# -- evaluation --------------------------------------------------------------------------


class _PolicyActs:
    """An external-prior agent as `dice_rl.evaluation` drives an agent.

    `act(obs, mode=, k=, noise=)` sends `policy.embed(obs)` as the observations and
    `policy.sample(obs, noise)` as the base chunks of the latents `noise` [S, K, h, A]
    the evaluation drew.
    """

    def __init__(self, agent: Agent, policy: LatentPolicy) -> None:
        self.agent, self.policy = agent, policy
        self.info = agent.info
        self.horizon, self.act_dim = agent.horizon, agent.act_dim

    def act(
        self, obs: npt.ArrayLike, *, mode: ActMode, k: int | None, noise: npt.ArrayLike
    ) -> ActResult:
        """`Agent.act` with the policy's latents and base chunks for `noise`."""
        rows, z = np.asarray(obs, np.float32), np.asarray(noise, np.float32)
        latents = _embed(self.policy, rows, "obs")
        base = _sample(self.policy, rows, z, "base_chunks")
        return self.agent.act(latents, mode=mode, k=k, base_chunks=base, noise=z)


def evaluate_episodes(
    agent: Agent,
    policy: LatentPolicy,
    envs: VectorEnv[Any, Any, Any],
    mode: ActMode,
    episodes: int,
    seed: int = EVAL_SEED,
    k: int | None = None,
) -> npt.NDArray[np.int64]:
    """Success (0 / 1) of episode i from `reset(seed=seed + i)` with an external prior.

    `dice_rl.evaluation.evaluate_episodes` with the client's latents and base chunks: act
    call c of episode i sends the K base chunks (`k` or `act.k` in best-of-N, else 1) that
    `policy` made from `episode_noise(seed + i, c, K)`, so an episode's outcome does not
    depend on the number of envs or on the other episodes. Nothing is pushed.
    """
    acts = cast(Agent, _PolicyActs(agent, policy))  # duck-typed: act, info, dims
    return evaluation.evaluate_episodes(acts, envs, mode, episodes, seed=seed, k=k)


# -- a PyTorch flow-matching policy ----------------------------------------------------


class FlowMLP(nn.Module):
    """A reference flow-matching velocity network: `forward(t, cond, x) -> x_dot`.

    An MLP on `[cond, x flattened, sin/cos features of t]`, SiLU activations.

    Args:
        cond_dim: Length of the conditioning rows (the latent).
        horizon: Steps per chunk.
        act_dim: Action length.
        hidden: Hidden layer widths.
        time_features: Sinusoidal features of t (an even number).
        seed: When set, the initial weights are drawn under `torch.manual_seed(seed)`
            (the caller's torch random state is left as it was).
    """

    def __init__(
        self,
        cond_dim: int,
        horizon: int,
        act_dim: int,
        hidden: Sequence[int] = (256, 256),
        *,
        time_features: int = 16,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if time_features < 2 or time_features % 2:
            raise ValueError(f"time_features: expected an even number >= 2, got {time_features}")
        self.cond_dim, self.horizon, self.act_dim = int(cond_dim), int(horizon), int(act_dim)
        self.register_buffer(
            "freqs", torch.exp(torch.linspace(0.0, math.log(1000.0), time_features // 2))
        )
        widths = [self.cond_dim + self.horizon * self.act_dim + time_features, *hidden]
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(seed)
            layers: list[nn.Module] = []
            for w_in, w_out in itertools.pairwise(widths):
                layers += [nn.Linear(w_in, w_out), nn.SiLU()]
            layers.append(nn.Linear(widths[-1], self.horizon * self.act_dim))
            self.net = nn.Sequential(*layers)

    def forward(self, t: torch.Tensor, cond: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Velocity at time t [B] of chunks x [B, horizon, act_dim] given cond [B, cond_dim]."""
        angles = t.reshape(-1, 1) * self.freqs
        feats = torch.cat([cond, x.flatten(1), torch.sin(angles), torch.cos(angles)], dim=1)
        return self.net(feats).reshape(x.shape)


class TorchFlowPolicy(LatentPolicy):
    """A `LatentPolicy` from a PyTorch flow-matching velocity network (float32, no grad).

    `embed(obs)` is `encoder(obs)` (identity by default: the observation is the latent);
    `sample(obs, noise)` integrates `dx/dt = velocity(t, embed(obs), x)` from `x_0 =
    noise` at t = 0 to t = 1 with `steps` forward-Euler steps (t_i = i / steps), the
    rectified-flow convention `pretrain_flow` trains (`x_t = t a + (1 - t) eps`).

    Args:
        velocity: `velocity(t [B], cond [B, latent_dim], x [B, horizon, act_dim])` ->
            float [B, horizon, act_dim].
        latent_dim: D, the encoder's output length (default: `velocity.cond_dim`).
        horizon: h (default: `velocity.horizon`).
        act_dim: A (default: `velocity.act_dim`).
        encoder: Raw observations [S, ...] -> latents [S, D] (None: identity).
        steps: Euler steps from noise to chunk.
        device: Where the networks run.
    """

    def __init__(
        self,
        velocity: nn.Module,
        *,
        latent_dim: int | None = None,
        horizon: int | None = None,
        act_dim: int | None = None,
        encoder: nn.Module | None = None,
        steps: int = 10,
        device: str | torch.device = "cpu",
    ) -> None:
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps: expected an integer >= 1, got {steps!r}")

        def dim(value: int | None, attr: str) -> int:
            value = getattr(velocity, attr, None) if value is None else value
            if value is None:
                raise ValueError(
                    f"{'latent_dim' if attr == 'cond_dim' else attr}: not given and the "
                    f"velocity network has no `{attr}` attribute"
                )
            return int(value)

        self._latent_dim = dim(latent_dim, "cond_dim")
        self._horizon, self._act_dim = dim(horizon, "horizon"), dim(act_dim, "act_dim")
        self.device = torch.device(device)
        self.velocity = velocity.to(self.device)
        self.encoder = (encoder if encoder is not None else nn.Identity()).to(self.device)
        self.steps = steps

    @classmethod
    def mlp(
        cls,
        latent_dim: int,
        horizon: int,
        act_dim: int,
        hidden: Sequence[int] = (256, 256),
        *,
        encoder: nn.Module | None = None,
        steps: int = 10,
        seed: int | None = 0,
    ) -> TorchFlowPolicy:
        """A policy with a fresh `FlowMLP` (initialised from `seed`)."""
        net = FlowMLP(latent_dim, horizon, act_dim, hidden, seed=seed)
        return cls(net, encoder=encoder, steps=steps)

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

    def parameters(self) -> list[nn.Parameter]:
        """The trainable parameters of the velocity network and the encoder."""
        return [*self.velocity.parameters(), *self.encoder.parameters()]

    def _tensor(self, x: npt.ArrayLike) -> torch.Tensor:
        # A copy: replies and demo arrays are read-only views, which torch warns about.
        return torch.from_numpy(np.array(x, dtype=np.float32)).to(self.device)

    def _encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs).reshape(len(obs), -1).float()

    def embed(self, obs: npt.ArrayLike) -> F32:
        """`encoder(obs)`: raw observations [S, ...] -> float32 [S, latent_dim]."""
        with torch.no_grad(), train_mode(self.velocity, self.encoder, training=False):
            return self._encode(self._tensor(obs)).cpu().numpy()

    def sample(self, obs: npt.ArrayLike, noise: npt.ArrayLike) -> F32:
        """Base chunks float32 [S, K, horizon, act_dim] integrated from noise of that shape."""
        z = np.asarray(noise, dtype=np.float32)
        rows = np.asarray(obs, dtype=np.float32)
        want = (self.horizon, self.act_dim)
        if z.ndim != 4 or z.shape[0] != len(rows) or z.shape[2:] != want:
            raise ValueError(
                f"noise: expected shape ({len(rows)}, K, {want[0]}, {want[1]}) (S observations "
                f"x K x horizon x act_dim), got {z.shape}"
            )
        s, k = z.shape[:2]
        with torch.no_grad(), train_mode(self.velocity, self.encoder, training=False):
            cond = self._encode(self._tensor(rows)).repeat_interleave(k, dim=0)
            x = self._tensor(z).reshape(s * k, *want)
            dt = 1.0 / self.steps
            for i in range(self.steps):
                t = torch.full((s * k,), i * dt, device=self.device)
                x = x + dt * self.velocity(t, cond, x).float()
        return x.reshape(z.shape).cpu().numpy()


@contextmanager
def train_mode(*modules: nn.Module, training: bool) -> Iterator[None]:
    """`modules` in train / eval mode for a block, every submodule's own flag restored after.

    Restoring only the top modules' flags would reset a submodule the caller had set apart.
    """
    every = [sub for m in modules for sub in m.modules()]
    flags = [sub.training for sub in every]
    for m in modules:
        m.train(training)
    try:
        yield
    finally:
        for sub, flag in zip(every, flags, strict=True):
            sub.training = flag


def check_training(
    steps: int, batch_size: int, obs: torch.Tensor, chunks: torch.Tensor, want: tuple[int, int]
) -> None:
    """The checks of a flow pretraining call (`pretrain_flow`, `vla_pi0.pretrain_pi0`).

    Raises:
        ValueError: `steps` < 0 or `batch_size` < 1 (or not integers), no `obs` rows,
            `chunks` not [N, horizon, act_dim] = `(N, *want)` for the N rows, or non-finite
            values; the message names the argument.
    """
    for name, value, low in (("steps", steps, 0), ("batch_size", batch_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    n = len(obs)
    if n == 0:
        raise ValueError("obs: expected at least one row, got none")
    if chunks.ndim != 3 or tuple(chunks.shape[1:]) != want or len(chunks) != n:
        raise ValueError(
            f"action_chunks: expected shape ({n}, {want[0]}, {want[1]}) (one chunk per "
            f"observation), got {tuple(chunks.shape)}"
        )
    if not (torch.isfinite(chunks).all() and torch.isfinite(obs).all()):
        raise ValueError("obs / action_chunks: expected finite values")


def pretrain_flow(
    policy: TorchFlowPolicy,
    obs: npt.ArrayLike,
    action_chunks: npt.ArrayLike,
    *,
    steps: int = 1000,
    lr: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
    callback: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Trains `policy` (velocity net and encoder) with the rectified-flow loss, in place.

    Each step draws a batch `(s, a)`, `eps ~ N(0, I)`, `t ~ U[0, 1)`, and regresses
    `velocity(t, encoder(s), t a + (1 - t) eps)` onto `a - eps` (mean squared error, Adam).
    Every random draw happens under `torch.manual_seed(seed)` (the caller's torch random
    state is restored after), so the same seed, data and initial weights give the same
    weights on CPU.

    Args:
        policy: The policy to train.
        obs: Raw observations [N, ...].
        action_chunks: Their chunks [N, horizon, act_dim] (`demo_chunks`).
        steps: Gradient steps.
        lr: Adam learning rate.
        batch_size: Rows per step (at most N).
        seed: Seed of the batch, noise and time draws.
        callback: Called as `callback(step, loss)` after every step.

    Returns:
        The loss of every step.
    """
    s = policy._tensor(obs)
    a = policy._tensor(action_chunks)
    check_training(steps, batch_size, s, a, (policy.horizon, policy.act_dim))

    def loss(idx: torch.Tensor) -> torch.Tensor:
        idx = idx.to(policy.device)
        target_a = a[idx]
        eps = torch.randn(target_a.shape).to(policy.device)
        t = torch.rand(len(idx)).to(policy.device)
        x_t = t[:, None, None] * target_a + (1.0 - t[:, None, None]) * eps
        pred = policy.velocity(t, policy._encode(s[idx]), x_t)
        return torch.mean((pred - (target_a - eps)) ** 2)

    with train_mode(policy.velocity, policy.encoder, training=True):
        return fit(policy.parameters(), loss, len(a), steps=steps, lr=lr,
                   batch_size=batch_size, seed=seed, callback=callback)  # fmt: skip


def fit(
    params: Iterable[nn.Parameter],
    loss: Callable[[torch.Tensor], torch.Tensor],
    rows: int,
    *,
    steps: int,
    lr: float,
    batch_size: int,
    seed: int,
    callback: Callable[[int, float], None] | None = None,
    devices: Sequence[int] = (),
) -> list[float]:
    """Adam on `params` for `steps` steps, each on `loss(idx)` of a batch of row indices.

    Each step draws `min(batch_size, rows)` indices in `[0, rows)` (CPU, uniform with
    replacement), then calls `loss` (which may draw more). Every draw happens under
    `torch.manual_seed(seed)` with the caller's CPU random state, and that of the CUDA
    `devices`, restored after: the loop of `pretrain_flow` and `vla_pi0.pretrain_pi0`.

    Returns:
        The loss of every step (`callback(step, loss)` is called after each).
    """
    opt = torch.optim.Adam(list(params), lr=lr)
    b = min(batch_size, rows)
    losses: list[float] = []
    with torch.random.fork_rng(devices=list(devices)):
        torch.manual_seed(seed)
        for step in range(steps):
            value = loss(torch.randint(0, rows, (b,)))
            opt.zero_grad()
            value.backward()
            opt.step()
            losses.append(float(value.detach()))
            if callback is not None:
                callback(step, losses[-1])
    return losses
