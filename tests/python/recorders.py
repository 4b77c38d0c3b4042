"""Test helpers that count and record what a client did, with no pytest import: the main
venv's tests and the scripts they run in other venvs (`vla_pi0_child.py` in `.venv-vla`)
share them."""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class StepCounter(gym.Wrapper):
    """Counts `step` calls (real env steps; resets are not steps)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.steps = 0

    def step(self, action: Any) -> Any:
        self.steps += 1
        return super().step(action)


class Recorder:
    """Forwards to a real `Agent`, recording the keyword arguments of each act and push."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent
        self.acts: list[dict[str, Any]] = []
        self.pushes: list[dict[str, Any]] = []

    def act(self, **kwargs: Any) -> Any:
        self.acts.append(kwargs)
        return self.agent.act(**kwargs)

    def push(self, **kwargs: Any) -> Any:
        self.pushes.append(kwargs)
        return self.agent.push(**kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.agent, name)
