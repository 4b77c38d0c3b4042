"""Evaluation on fixed seeds, each episode a function of the weights and its seed alone.

Episode i starts from `reset(seed=seed + i)`, and the latents of its c-th act call are
`episode_noise(seed + i, c, K)`, sent with the act request (`Agent.act(noise=...)`) in place
of a seed. So an episode's outcome does not depend on how many envs evaluate, which env
runs it, or which other episodes share its act calls: an evaluation of 300 episodes
contains the one of 100, and the prior and the finetuned policy meet the same starts and
the same latents.

Episodes are handed to envs as they free up: an env whose episode ended (termination,
truncation or the success step) gets the next unstarted episode at once, by a seeded reset
of that env alone (`reset_mask`), in any autoreset mode. A vector env steps every env, so
an env left without an episode near the end is reset unseeded and steps with a zero
action, and its steps count for nothing.

Acting needs a server-side prior (flow or diffusion): an external prior's latents come
from its client with their base chunks (`dice_rl.vla`).

Example:
    >>> outcomes = evaluate_episodes(agent, envs, "best_of_n", 100)  # doctest: +SKIP
    >>> episode_noise(1_000_000, 0, 2, 4, 7).shape
    (2, 4, 7)
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from dice_rl.client import ActMode, Agent
from dice_rl.success import step_success

__all__ = ["EVAL_SEED", "episode_noise", "evaluate_episodes", "evaluate_recorded"]

EVAL_SEED = 1_000_000
"""Evaluation episode i starts from seed EVAL_SEED + i."""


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
) -> npt.NDArray[np.int64]:
    """Success (0 / 1) of episode i from seed `seed + i`, for i < `episodes`; nothing pushed.

    Args:
        agent: The agent to act with (a server-side prior).
        envs: Evaluation envs with `Box` spaces.
        mode: Act mode, e.g. "prior_only" or "best_of_n".
        episodes: Number of episodes.
        seed: Seed of episode 0.
        k: Candidates per best-of-N act (None: the agent's `act.k`); 1 in the other modes.
    """
    return evaluate_recorded(agent, envs, mode, episodes, 0, seed, k)[0]


def evaluate_recorded(
    agent: Agent,
    envs: gym.vector.VectorEnv,
    mode: ActMode,
    episodes: int,
    record: int,
    seed: int = EVAL_SEED,
    k: int | None = None,
) -> tuple[npt.NDArray[np.int64], list[npt.NDArray[np.float32]]]:
    """`evaluate_episodes`, plus the actions the first `record` episodes executed.

    Recording reads the actions on their way to `envs.step`, so the outcomes are the same;
    episode i replays exactly from `reset(seed=seed + i)` and its actions in an env of the
    same task.

    Returns:
        `(outcomes, actions)`: `actions[i]` is episode i's [steps, act_dim] float32 array,
        for i < min(`record`, `episodes`).
    """
    n, h, a_dim = envs.num_envs, agent.horizon, agent.act_dim
    kk = (k or int(agent.info.default_k)) if mode == "best_of_n" else 1
    space = envs.single_action_space
    if not isinstance(space, gym.spaces.Box) or space.shape != (a_dim,):
        raise ValueError(f"envs.single_action_space: expected Box({a_dim},), got {space}")
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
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
    obs = np.asarray(obs_raw, dtype=np.float32).reshape(n, -1)
    rows_of_env = np.arange(n)
    while (outcomes < 0).any():
        running = episode >= 0
        need = running & (left == 0)
        if need.any():
            rows = np.flatnonzero(need)
            noise = np.stack(
                [episode_noise(seed + int(episode[j]), int(calls[j]), kk, h, a_dim) for j in rows]
            )
            reply = agent.act(
                obs[rows], mode=mode, k=kk if mode == "best_of_n" else None, noise=noise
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
        obs = np.asarray(obs_raw, dtype=np.float32).reshape(n, -1)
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
            obs[reset] = np.asarray(new_raw, dtype=np.float32).reshape(n, -1)[reset]
    return outcomes, [np.stack(a) if a else np.zeros((0, a_dim), np.float32) for a in logs]
