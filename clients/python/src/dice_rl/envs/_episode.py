"""The sparse-reward episode contract every real-simulator adapter shares.

The episode ends at the first step at which the task succeeds: that step has reward 1.0,
`terminated=True` and `info["success"]` True; every other step has reward 0.0 and
`info["success"]` False. `truncated` on step `horizon` unless the step is terminal; stepping
an ended episode is an error. So the return is the success indicator, and the success state
is the terminal observation.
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
            succeeded: The task's success check, called once per step.
        """
        self.t += 1
        terminated = bool(succeeded())
        if terminated:
            self.success_t = self.t
        truncated = not terminated and self.t >= self.horizon
        self.over = terminated or truncated
        return float(terminated), terminated, truncated, {"success": terminated}
