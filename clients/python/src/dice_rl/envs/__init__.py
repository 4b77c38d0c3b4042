"""Gymnasium adapters for real simulators (`dice_rl.envs.robosuite`).

The adapters import their simulator lazily: `import dice_rl.envs` needs only Gymnasium.
"""

from __future__ import annotations

__all__: list[str] = []
