"""Recording one scripted-expert episode as a demo (`rollout`, `rollout_images`).

Used by `dice-rl demos generate` (`dice_rl.cli`) and by `dice-rl finetune`'s generated demos
(`dice_rl.finetune`); it lives here so that neither of those modules imports the other
(`dice_rl.cli.rollout` is this function).

Pixel envs (a `Dict` observation, e.g. `dice_rl.envs.robosuite` with `obs="pixels"`): the
scripted experts act on the state, so the expert reads the env's `state_obs()` (the same
step's state vector), the episode's `obs` are those state vectors (or, with `obs_key`, the
observation's flat key, e.g. `proprio`: what a pixel agent takes) and the image keys
(`*_image`) are collected apart (`rollout_images`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from dice_rl.demos import Episode
from dice_rl.success import is_success
from dice_rl.tasks import Expert

__all__ = ["rollout", "rollout_images"]


def rollout(env: Any, expert: Expert, seed: int) -> tuple[Episode, bool, np.ndarray | None]:
    """One expert episode: obs before each action plus the final one, rewards, terminated.

    Args:
        env: A Gymnasium env; when its `unwrapped` has a `sim_state()` method, the
            simulator state before each action is recorded too (robomimic's `states`).
            A pixel env's images are dropped (see `rollout_images`).
        expert: Its scripted expert.
        seed: Seeds both the env reset and the expert's noise.

    Returns:
        (episode, success, states or None): success is `terminated`, or
        `info["success"]` / `info["is_success"]` on the last step (`dice_rl.success`).
    """
    episode, success, states, _ = rollout_images(env, expert, seed)
    return episode, success, states


def rollout_images(
    env: Any, expert: Expert, seed: int, *, obs_key: str | None = None
) -> tuple[Episode, bool, np.ndarray | None, dict[str, npt.NDArray[np.uint8]]]:
    """`rollout`, and the images of a pixel env: key -> uint8 [T+1, H, W, C].

    With a `Dict` observation the expert and the episode's `obs` get `env.unwrapped.
    state_obs()` at every step and the observation's `*_image` keys are stacked (the first
    row seen before the first action, the last after the last one); with an array
    observation this is `rollout` with no images (`{}`).

    Args:
        env: A Gymnasium env (see `rollout`).
        expert: Its scripted expert.
        seed: Seeds both the env reset and the expert's noise.
        obs_key: With a `Dict` observation: the episode's `obs` are this key's values
            (e.g. `proprio`, a pixel agent's obs) instead of the state vectors; the expert
            still reads the state.

    Returns:
        (episode, success, states or None, images).
    """
    unwrapped = env.unwrapped
    sim_state = getattr(unwrapped, "sim_state", None)
    obs, _ = env.reset(seed=seed)
    pixels = isinstance(obs, Mapping)
    keys = sorted(k for k in obs if k.endswith("_image")) if pixels else []
    if obs_key is not None and not (pixels and obs_key in obs):
        raise ValueError(f"obs_key: {obs_key!r} is not a key of the observation")
    frames: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    rows: list[Any] = []

    def state(o: Any) -> Any:
        if not pixels:
            rows.append(o)
            return o
        for k in keys:
            frames[k].append(np.asarray(o[k], dtype=np.uint8))
        s = unwrapped.state_obs()
        rows.append(s if obs_key is None else np.array(o[obs_key]))
        return s

    s = state(obs)
    expert.reset(s, seed=seed)
    actions, rewards, states = [], [], []
    terminated = truncated = False
    info: Mapping[str, Any] = {}
    while not (terminated or truncated):
        if callable(sim_state):
            states.append(np.asarray(sim_state(), dtype=np.float64).ravel())
        action = np.asarray(expert.act(s), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        s = state(obs)
        actions.append(action)
        rewards.append(float(reward))
    success = bool(terminated) or is_success(info)
    episode = Episode(np.array(rows), np.array(actions), rewards, bool(terminated))
    images = {k: np.stack(v) for k, v in frames.items()}
    return episode, success, np.array(states) if states else None, images
