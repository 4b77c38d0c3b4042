"""The sparse-reward episode contract every real-simulator adapter shares.

Reward 1.0 on the first step at which the task succeeds and 0.0 otherwise; that success step
is not terminal, the next one is (`terminated`), so the success state is seen as a
non-terminal observation; `truncated` on step `horizon` unless the step is terminal;
`info["success"]` is True from the success step on; stepping an ended episode is an error.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class SparseEpisode:
    """Step counter and success bookkeeping of one adapter (see the module docstring).

    Args:
        horizon: Time limit in steps.
    """

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.t = 0
        self.success_t: int | None = None
        self.over = True

    def start(self) -> None:
        """A new episode begins (called by the adapter's `reset`)."""
        self.t, self.success_t, self.over = 0, None, False

    def check_can_step(self) -> None:
        """Raises `RuntimeError` when the episode is over or never started."""
        if self.over:
            raise RuntimeError("step: the episode is over (or never started); call reset()")

    def record(self, succeeded: Callable[[], bool]) -> tuple[float, bool, bool, dict[str, Any]]:
        """Counts one simulator step: `(reward, terminated, truncated, info)`.

        Args:
            succeeded: The task's success check; called only until the first success.
        """
        self.t += 1
        terminated = self.success_t is not None
        reward = 0.0
        if not terminated and succeeded():
            self.success_t, reward = self.t, 1.0
        truncated = not terminated and self.t >= self.horizon
        self.over = terminated or truncated
        return reward, terminated, truncated, {"success": self.success_t is not None}
