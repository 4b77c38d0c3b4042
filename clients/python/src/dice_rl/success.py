"""The one definition of "this step is a success": `info["success"]` or `info["is_success"]`.

Gymnasium has no standard success flag; robosuite-style adapters (`dice_rl.envs`) set
`info["success"]`, Gymnasium-Robotics sets `info["is_success"]`. Everything in the package
that asks whether an episode succeeded (the runners in `dice_rl.gym`, the Env service in
`dice_rl.env_server`, the expert rollouts of `dice_rl.expert_rollout`) asks here.

Example:
    >>> import numpy as np
    >>> is_success({"success": np.bool_(True)}), is_success({"is_success": 0.0}), is_success({})
    (True, False, False)
    >>> vector_success({"is_success": np.array([1, 1]), "_is_success": np.array([True, False])}, 2)
    array([ True, False])
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["SUCCESS_KEYS", "is_success", "step_success", "vector_success"]

SUCCESS_KEYS = ("success", "is_success")
"""The info keys that flag a success step (either one, truthy)."""


def is_success(info: Mapping[str, Any]) -> bool:
    """`info["success"]` or `info["is_success"]` is truthy (any element of an array)."""
    return any(bool(np.any(info[k])) for k in SUCCESS_KEYS if k in info)


def vector_success(infos: Mapping[str, Any], n: int) -> npt.NDArray[np.bool_]:
    """`is_success` per env of a Gymnasium vector info dict (`key` values, `_key` masks).

    Args:
        infos: The vector env's info dict: `infos[key][i]` is env i's value, valid where
            the mask `infos["_" + key][i]` is set (all set when the mask is missing).
        n: Number of envs.

    Returns:
        A bool array [n].
    """
    out = np.zeros(n, dtype=bool)
    for key in SUCCESS_KEYS:
        if key in infos:
            values = np.asarray(infos[key]).astype(bool).reshape(n)
            values &= np.asarray(infos.get(f"_{key}", np.ones(n, dtype=bool)), dtype=bool)
            out |= values
    return out


def step_success(
    infos: Mapping[str, Any], env_done: npt.NDArray[np.bool_], n: int, same_step: bool
) -> npt.NDArray[np.bool_]:
    """Which envs of one vector step succeeded in that step.

    Args:
        infos: The vector step's info dict.
        env_done: Which envs terminated or truncated in that step.
        n: Number of envs.
        same_step: The vector env autoresets in the same step (`AutoresetMode.SAME_STEP`):
            the top-level info of an env that ended is its next episode's reset info, and
            the ended episode's last info is in `infos["final_info"]`.
    """
    success = vector_success(infos, n)
    if same_step and "final_info" in infos:
        final = vector_success(infos["final_info"], n)
        success = np.where(env_done, final, success)
    return success
