"""Evaluation on fixed seeds, each episode a function of the weights and its seed alone.

Episode i starts from `reset(seed=seed + i)`, and the latents of its c-th act call are
`episode_noise(seed + i, c, K)`, sent with the act request (`Agent.act(noise=...)`) in place
of a seed. So an episode's outcome does not depend on how many envs evaluate, which env
runs it, or which other episodes share its act calls: an evaluation of 300 episodes
contains the one of 100, and the prior and the finetuned policy meet the same starts and
the same latents. `paired` compares two such evaluations episode by episode (episodes
won and lost, an exact sign test).

Episodes are handed to envs as they free up: an env whose episode ended (termination,
truncation or the success step) gets the next unstarted episode at once, by a seeded reset
of that env alone (`reset_mask`), in any autoreset mode. A vector env steps every env, so
an env left without an episode near the end is reset unseeded and steps with a zero
action, and its steps count for nothing.

Acting needs a server-side prior (flow or diffusion): an external prior's latents come
from its client with their base chunks (`dice_rl.vla`).

Pixel envs (an agent with cameras, `Agent.cameras`): the envs' observation space is a
`gymnasium.spaces.Dict` of a uint8 image per camera and one flat key, the agent's `obs`
(`obs_key`, as `dice_rl.gym.VectorRunner` takes it; e.g. the robosuite adapter's `proprio`
with `obs="pixels"`). Every act call then carries the cameras' images of exactly its
states. Envs with a flat `Box` observation are evaluated as they always were: the same act
calls, with no images.

Example:
    >>> outcomes = evaluate_episodes(agent, envs, "best_of_n", 100)  # doctest: +SKIP
    >>> episode_noise(1_000_000, 0, 2, 4, 7).shape
    (2, 4, 7)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from dice_rl.client import ActMode, Agent
from dice_rl.gym import observation_layout
from dice_rl.success import step_success

__all__ = [
    "EVAL_SEED",
    "Paired",
    "episode_noise",
    "evaluate_episodes",
    "evaluate_recorded",
    "paired",
    "sign_test",
]

EVAL_SEED = 1_000_000
"""Evaluation episode i starts from seed EVAL_SEED + i."""


def sign_test(won: int, lost: int) -> float:
    """The exact two-sided sign test of `won` against `lost` discordant episodes.

    Returns the chance of a split at least this uneven if each discordant episode went
    either way with probability 1/2 (1.0 with none).
    """
    if won < 0 or lost < 0:
        raise ValueError(f"won and lost must be >= 0, got {won} and {lost}")
    n = won + lost
    tail = sum(math.comb(n, i) for i in range(min(won, lost) + 1))
    return min(1.0, 2.0 * tail / 2.0**n)


@dataclass(frozen=True)
class Paired:
    """Two policies' outcomes on the same episodes.

    Attributes:
        episodes: Episodes compared (the first `episodes` of each).
        a: Success rate of the first over those episodes.
        b: Success rate of the second.
        won: Episodes the second succeeded on and the first failed.
        lost: Episodes the first succeeded on and the second failed.
        p: `sign_test(won, lost)`.
    """

    episodes: int
    a: float
    b: float
    won: int
    lost: int
    p: float


def paired(a: npt.ArrayLike, b: npt.ArrayLike) -> Paired:
    """Compares `b` against `a`, per-episode outcomes (0/1) of the same seeded episodes.

    The longer one is cut to the shorter: episode i is the same start and latents in every
    evaluation (`evaluate_episodes`), so 300 episodes contain the 100.
    """
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.ndim != 1 or y.ndim != 1:
        raise ValueError(f"outcomes must be 1-D, got shapes {x.shape} and {y.shape}")
    n = min(len(x), len(y))
    if n == 0:
        raise ValueError("no episodes to compare")
    x, y = x[:n], y[:n]
    won, lost = int(np.sum(y & ~x)), int(np.sum(x & ~y))
    return Paired(n, float(x.mean()), float(y.mean()), won, lost, sign_test(won, lost))


def episode_noise(
    seed: int, chunk: int, k: int, horizon: int, act_dim: int
) -> npt.NDArray[np.float32]:
    """The latents of act call `chunk` of the episode reset with `seed`.

    Returns [k, horizon, act_dim] standard normals from numpy's PCG64 seeded with
    `(seed, chunk)`.
    """
    rng = np.random.default_rng([seed, chunk])
    return rng.standard_normal((k, horizon, act_dim), dtype=np.float32)


def evaluate_episodes(
    agent: Agent,
    envs: gym.vector.VectorEnv,
    mode: ActMode,
    episodes: int,
    seed: int = EVAL_SEED,
    k: int | None = None,
    *,
    obs_key: str | None = None,
) -> npt.NDArray[np.int64]:
    """Success (0 / 1) of episode i from seed `seed + i`, for i < `episodes`; nothing pushed.

    Args:
        agent: The agent to act with (a server-side prior).
        envs: Evaluation envs with `Box` spaces (a `Dict` observation space of images and
            one flat key for an agent with cameras: see the module docstring).
        mode: Act mode, e.g. "prior_only" or "best_of_n".
        episodes: Number of episodes.
        seed: Seed of episode 0.
        k: Candidates per best-of-N act (None: the agent's `act.k`); 1 in the other modes.
        obs_key: Pixel envs: the `Dict` key that is the agent's `obs` (None: the one key
            that is not a camera).
    """
    return evaluate_recorded(agent, envs, mode, episodes, 0, seed, k, obs_key=obs_key)[0]


def evaluate_recorded(
    agent: Agent,
    envs: gym.vector.VectorEnv,
    mode: ActMode,
    episodes: int,
    record: int,
    seed: int = EVAL_SEED,
    k: int | None = None,
    *,
    obs_key: str | None = None,
) -> tuple[npt.NDArray[np.int64], list[npt.NDArray[np.float32]]]:
    """`evaluate_episodes`, plus the actions the first `record` episodes executed.

    Recording reads the actions on their way to `envs.step`, so the outcomes are the same;
    episode i replays exactly from `reset(seed=seed + i)` and its actions in an env of the
    same task (for a pixel task, its state-observation env too: rendering only reads the
    simulation).

    Returns:
        `(outcomes, actions)`: `actions[i]` is episode i's [steps, act_dim] float32 array,
        for i < min(`record`, `episodes`).

    Raises:
        ValueError: The action space is not `Box(act_dim,)`, or the observation space does
            not fit the agent (a `Dict` of its cameras and one flat `obs_dim` key for an
            agent with cameras, a flat one otherwise); the message says which.
    """
    n, h, a_dim = envs.num_envs, agent.horizon, agent.act_dim
    kk = (k or int(agent.info.default_k)) if mode == "best_of_n" else 1
    space = envs.single_action_space
    if not isinstance(space, gym.spaces.Box) or space.shape != (a_dim,):
        raise ValueError(f"envs.single_action_space: expected Box({a_dim},), got {space}")
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    split = _splitter(envs.single_observation_space, agent, obs_key, n)
    same_step = envs.metadata.get("autoreset_mode") == gym.vector.AutoresetMode.SAME_STEP
    outcomes = np.full(episodes, -1, dtype=np.int64)
    logs: list[list[npt.NDArray[np.float32]]] = [[] for _ in range(min(record, episodes))]
    episode = np.full(n, -1, dtype=np.int64)  # the episode each env runs; -1: none
    calls = np.zeros(n, dtype=np.int64)  # act calls of that episode so far
    left = np.zeros(n, dtype=np.int64)  # actions left of its current chunk
    chunks = np.zeros((n, h, a_dim), dtype=np.float32)
    started = min(n, episodes)
    episode[:started] = np.arange(started)
    obs_raw, _ = envs.reset(seed=[seed + j if j < started else None for j in range(n)])
    obs, images = split(obs_raw)
    rows_of_env = np.arange(n)
    while (outcomes < 0).any():
        running = episode >= 0
        need = running & (left == 0)
        if need.any():
            rows = np.flatnonzero(need)
            noise = np.stack(
                [episode_noise(seed + int(episode[j]), int(calls[j]), kk, h, a_dim) for j in rows]
            )
            # Images only for an agent with cameras: a state agent's calls are unchanged.
            seen = {"images": {c: a[rows] for c, a in images.items()}} if images else {}
            reply = agent.act(
                obs[rows], mode=mode, k=kk if mode == "best_of_n" else None, noise=noise, **seen
            )
            chunks[rows] = np.asarray(reply.chunks, dtype=np.float32)
            left[rows], calls[rows] = h, calls[rows] + 1
        actions = np.where(
            running[:, None], chunks[rows_of_env, (h - left) % h], np.zeros(a_dim, np.float32)
        )
        actions = np.clip(actions, low, high).astype(np.float32)
        for j in np.flatnonzero(running & (episode < len(logs))):
            logs[episode[j]].append(actions[j].copy())
        left[running] -= 1
        obs_raw, _, term, trunc, infos = envs.step(actions)
        obs, images = split(obs_raw)
        env_done = np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool)
        success = step_success(infos, env_done, n, same_step)
        ended = running & (env_done | success)
        if not ended.any():
            continue
        reset = np.zeros(n, dtype=bool)
        next_seeds: list[int | None] = [None] * n
        for j in np.flatnonzero(ended):
            outcomes[episode[j]] = int(success[j])
            episode[j], left[j], calls[j], reset[j] = -1, 0, 0, True
            if started < episodes:  # the next unstarted episode, on this env
                episode[j], next_seeds[j] = started, seed + started
                started += 1
            # else idle: reset unseeded all the same, so that it never steps past an end
        if reset.any():
            new_raw, _ = envs.reset(seed=next_seeds, options={"reset_mask": reset})
            new_obs, new_images = split(new_raw)
            obs[reset] = new_obs[reset]
            for cam, frames in images.items():
                frames[reset] = new_images[cam][reset]
    return outcomes, [np.stack(a) if a else np.zeros((0, a_dim), np.float32) for a in logs]


def _splitter(
    space: gym.Space[Any], agent: Agent, obs_key: str | None, n: int
) -> Callable[[Any], tuple[npt.NDArray[np.float32], dict[str, npt.NDArray[np.uint8]]]]:
    """What turns a batch of `n` env observations into float32 `obs` rows and camera images.

    A flat space: the rows reshaped to [n, -1] and no images. A `Dict` space: its `obs_key`
    rows and the agent's cameras' uint8 images (`dice_rl.gym.observation_layout` checks
    the space against the agent).
    """
    key, cameras = observation_layout(space, agent, obs_key)
    if key is None:

        def flat(raw: Any) -> tuple[npt.NDArray[np.float32], dict[str, npt.NDArray[np.uint8]]]:
            return np.asarray(raw, dtype=np.float32).reshape(n, -1), {}

        return flat

    def pixels(raw: Any) -> tuple[npt.NDArray[np.float32], dict[str, npt.NDArray[np.uint8]]]:
        obs = np.asarray(raw[key], dtype=np.float32).reshape(n, -1)
        return obs, {cam: np.array(raw[cam], dtype=np.uint8) for cam in cameras}

    return pixels
