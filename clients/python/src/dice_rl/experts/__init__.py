"""Scripted demonstrators for the real-simulator tasks.

`dice_rl.experts.robosuite` (waypoint experts) and `dice_rl.experts.metaworld` (Meta-World's
shipped policies), both with Gaussian noise on the arm dimensions only.
"""

from __future__ import annotations

__all__: list[str] = []
