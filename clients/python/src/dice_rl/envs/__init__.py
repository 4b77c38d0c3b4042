"""Gymnasium adapters for real simulators (robosuite, Meta-World, dm_control), registered.

`dice_rl.envs.robosuite`, `dice_rl.envs.metaworld` and `dice_rl.envs.dm_control` import
their simulator lazily: `import dice_rl.envs` needs only Gymnasium.

Importing this package (`import dice_rl` does) registers one Gymnasium id per task
(`GYM_IDS`), without importing robosuite, Meta-World or dm_control:

- `dice_rl/robosuite-lift-v0`, `dice_rl/robosuite-can-v0`, `dice_rl/robosuite-square-v0`;
- `dice_rl/metaworld-<name>` for every Meta-World v3 env name, e.g.
  `dice_rl/metaworld-pick-place-v3`;
- `dice_rl/dm_control-<domain>-<task>-v0` for every dm_control task of the adapter, e.g.
  `dice_rl/dm_control-reacher-easy-v0`,
  `dice_rl/dm_control-manipulation-lift_brick_features-v0`.

`gym.make(id, **kwargs)` builds `dice_rl.tasks.make_env(task, **kwargs)` (so `horizon`,
`seed`, `render_mode="rgb_array"`, `width`, `height`, `camera` are the adapter's) inside a
`TimeLimit` at the adapter's horizon, so `env.spec.max_episode_steps` is the horizon the
adapter truncates at (`horizon=` changes both); the registered spec itself has
`max_episode_steps=None` so that `gym.make` adds no second `TimeLimit`. `gym.make`'s own
`max_episode_steps=N` can only shorten episodes: the adapter still truncates at its
horizon. Without importing dice_rl first, name the module in the id:
`gym.make("dice_rl.envs:dice_rl/robosuite-lift-v0")`.

Example:
    >>> import gymnasium as gym
    >>> import dice_rl.envs
    >>> gym.spec("dice_rl/robosuite-lift-v0").kwargs
    {'task': 'robosuite/lift'}
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["DM_CONTROL_NAMES", "GYM_IDS", "METAWORLD_V3_NAMES", "register_envs"]

NAMESPACE = "dice_rl"
"""The Gymnasium namespace of the registered ids."""

METAWORLD_V3_NAMES = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3",
    "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-v3",
    "button-press-wall-v3", "coffee-button-v3", "coffee-pull-v3", "coffee-push-v3",
    "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3", "door-open-v3",
    "door-unlock-v3", "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3",
    "hammer-v3", "hand-insert-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "peg-insert-side-v3",
    "peg-unplug-side-v3", "pick-out-of-hole-v3", "pick-place-v3", "pick-place-wall-v3",
    "plate-slide-back-side-v3", "plate-slide-back-v3", "plate-slide-side-v3", "plate-slide-v3",
    "push-back-v3", "push-v3", "push-wall-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3",
    "soccer-v3", "stick-pull-v3", "stick-push-v3", "sweep-into-v3", "sweep-v3",
    "window-close-v3", "window-open-v3",
)  # fmt: skip
"""Meta-World 3.1.1's v3 env names (`metaworld.env_dict.ALL_V3_ENVIRONMENTS`), listed here
so that registering does not import Meta-World (a test keeps the two equal)."""

ROBOSUITE_NAMES = ("lift", "can", "square")
"""The robosuite tasks (`dice_rl.envs.robosuite.TASKS`)."""

DM_CONTROL_NAMES = (
    "reacher-easy", "reacher-hard", "point_mass-easy", "ball_in_cup-catch", "finger-turn_easy",
    "finger-turn_hard", "manipulation-reach_site_features", "manipulation-reach_duplo_features",
    "manipulation-lift_brick_features",
)  # fmt: skip
"""The dm_control tasks (`dice_rl.envs.dm_control.TASKS`, in its order; a test keeps the
two equal)."""

GYM_IDS: dict[str, str] = {
    **{f"robosuite/{n}": f"{NAMESPACE}/robosuite-{n}-v0" for n in ROBOSUITE_NAMES},
    **{f"metaworld/{n}": f"{NAMESPACE}/metaworld-{n}" for n in METAWORLD_V3_NAMES},
    **{f"dm_control/{n}": f"{NAMESPACE}/dm_control-{n}-v0" for n in DM_CONTROL_NAMES},
}
"""Task id (`dice_rl.tasks`) -> its registered Gymnasium id."""

ENTRY_POINT = "dice_rl.tasks:make_registered_env"
"""What `gym.make` calls with the spec's `task` and the caller's keyword arguments."""


def register_envs() -> None:
    """Registers every id of `GYM_IDS` that is not registered yet (imports no simulator)."""
    for task, env_id in GYM_IDS.items():
        if env_id not in gym.envs.registry:
            gym.register(env_id, entry_point=ENTRY_POINT, kwargs={"task": task})


register_envs()
