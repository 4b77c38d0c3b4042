"""Gymnasium adapters for real simulators: robosuite and Meta-World.

`dice_rl.envs.robosuite` and `dice_rl.envs.metaworld` import their simulator lazily:
`import dice_rl.envs` needs only Gymnasium.
"""

from __future__ import annotations

__all__: list[str] = []
