"""Scripted experts for Meta-World v3 tasks: Meta-World's shipped policies, plus arm noise.

Each expert wraps the task's policy from `metaworld.policies.ENV_POLICY_MAP` (e.g.
`SawyerPickPlaceV3Policy`): a stateless function of the goal-observable 39-D observation
that `dice_rl.envs.metaworld` returns, emitting a 4-D action (delta hand position, then the
gripper effort in [-1, 1]: -1 opens, +1 closes; the policies use levels such as 0, 0.6, 1).

- clean action: the policy's action, clipped to [-1, 1] (its proportional position gains,
  4 to 50, saturate away from a waypoint; the env clips there anyway);
- noise: `N(0, noise_std)` on the three arm (xyz) dimensions, then clipped to [-1, 1],
  drawn from a generator seeded by `reset(obs, seed=...)`; the gripper is never noisy.

The policies' "Constant(s) may be too high" warnings (raised on every saturated step) are
silenced.

Example:
    >>> from dice_rl.envs.metaworld import make_metaworld_env
    >>> from dice_rl.experts.metaworld import make_metaworld_expert
    >>> env = make_metaworld_env("pick-place-v3")
    >>> expert = make_metaworld_expert("pick-place-v3", 0.0)
    >>> obs, _ = env.reset(seed=0)
    >>> expert.reset(obs, seed=0)
    >>> done = False
    >>> while not done:
    ...     obs, reward, terminated, truncated, info = env.step(expert.act(obs))
    ...     done = terminated or truncated
    >>> info["success"]
    True
    >>> env.close()
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["ARM", "GRIPPER", "MetaworldExpert", "make_metaworld_expert"]

# Action dimensions: the noisy arm part (delta hand xyz) and the clean gripper effort.
ARM = slice(0, 3)
GRIPPER = 3


class MetaworldExpert:
    """Meta-World's shipped scripted policy for one v3 task, with Gaussian arm noise.

    Args:
        name: A Meta-World v3 env name with a shipped policy, e.g. `assembly-v3`.
        noise_std: Std of the Gaussian noise added to the three arm dimensions.
    """

    def __init__(self, name: str, noise_std: float = 0.0) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if name not in ENV_POLICY_MAP:
            raise ValueError(f"name: expected a Meta-World v3 env name, got {name!r}")
        if noise_std < 0:
            raise ValueError(f"noise_std: expected >= 0, got {noise_std}")
        self.task = name
        self.noise_std = float(noise_std)
        self.policy: Any = ENV_POLICY_MAP[name]()
        self._rng = np.random.default_rng()

    def reset(self, obs: npt.NDArray[np.float32], *, seed: int | None = None) -> None:
        """Starts an episode whose first observation is `obs`.

        Args:
            obs: The first observation (unused: the shipped policies keep no state).
            seed: Seeds the noise generator.
        """
        self._rng = np.random.default_rng(seed)

    def act(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The action for `obs`: the clipped policy action plus arm noise, in [-1, 1].

        Args:
            obs: The current 39-D observation.

        Returns:
            A float32 action of shape (4,).
        """
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant.*too high")
            raw = self.policy.get_action(np.asarray(obs, dtype=np.float64))
        action = np.clip(np.asarray(raw, dtype=np.float64), -1.0, 1.0)
        if self.noise_std > 0:
            action[ARM] += self._rng.normal(0.0, self.noise_std, 3)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def __repr__(self) -> str:
        return f"MetaworldExpert({self.task!r}, noise_std={self.noise_std})"


def make_metaworld_expert(name: str, noise_std: float = 0.0) -> MetaworldExpert:
    """The scripted expert of Meta-World v3 task `name`.

    Args:
        name: A Meta-World v3 env name, e.g. `pick-place-v3`.
        noise_std: Std of the Gaussian noise on the three arm dimensions (gripper clean).

    Returns:
        A `MetaworldExpert` around the task's shipped policy.
    """
    return MetaworldExpert(name, noise_std)
