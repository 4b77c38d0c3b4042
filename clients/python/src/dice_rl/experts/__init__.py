"""Scripted demonstrators for the real-simulator tasks.

`dice_rl.experts.robosuite` (waypoint experts), `dice_rl.experts.metaworld` (Meta-World's
shipped policies), `dice_rl.experts.dm_control` (inverse kinematics, PD and Jacobian
resolved-rate control) and `dice_rl.experts.libero` (a pick-and-place waypoint expert for
libero_object and libero_spatial), all with Gaussian noise on the arm dimensions only.
"""

from __future__ import annotations

__all__: list[str] = []
