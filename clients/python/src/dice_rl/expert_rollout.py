"""Recording one scripted-expert episode as a demo (`rollout`).

Used by `dice-rl demos generate` (`dice_rl.cli`) and by `dice-rl finetune`'s generated demos
(`dice_rl.finetune`); it lives here so that neither of those modules imports the other
(`dice_rl.cli.rollout` is this function).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dice_rl.demos import Episode
from dice_rl.success import is_success
from dice_rl.tasks import Expert

__all__ = ["rollout"]


def rollout(env: Any, expert: Expert, seed: int) -> tuple[Episode, bool, np.ndarray | None]:
    """One expert episode: obs before each action plus the final one, rewards, terminated.

    Args:
        env: A Gymnasium env; when its `unwrapped` has a `sim_state()` method, the
            simulator state before each action is recorded too (robomimic's `states`).
        expert: Its scripted expert.
        seed: Seeds both the env reset and the expert's noise.

    Returns:
        (episode, success, states or None): success is `terminated`, or
        `info["success"]` / `info["is_success"]` on the last step (`dice_rl.success`).
    """
    sim_state = getattr(env.unwrapped, "sim_state", None)
    obs, _ = env.reset(seed=seed)
    expert.reset(obs, seed=seed)
    rows, actions, rewards, states = [obs], [], [], []
    terminated = truncated = False
    info: Mapping[str, Any] = {}
    while not (terminated or truncated):
        if callable(sim_state):
            states.append(np.asarray(sim_state(), dtype=np.float64).ravel())
        action = np.asarray(expert.act(obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(float(reward))
        rows.append(obs)
    success = bool(terminated) or is_success(info)
    episode = Episode(np.array(rows), np.array(actions), rewards, bool(terminated))
    return episode, success, np.array(states) if states else None
