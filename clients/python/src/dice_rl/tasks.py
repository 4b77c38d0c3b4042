"""Task ids for real simulators: one name picks the env adapter and its scripted expert.

Ids are `family/name`:

- `robosuite/lift`, `robosuite/can`, `robosuite/square`: robosuite 1.5.2 with the Panda arm,
  OSC_POSE, state observations, sparse reward (`dice_rl.envs.robosuite`);
- `metaworld/pick-place-v3`, `metaworld/assembly-v3`, `metaworld/peg-insert-side-v3` (or any
  Meta-World v3 env name): Meta-World v3 with the goal observable, `info["success"]` as the
  sparse reward (`dice_rl.envs.metaworld`), experts from Meta-World's shipped policies;
- `dm_control/reacher-easy`, `dm_control/manipulation-lift_brick_features` (the names of
  `dice_rl.envs.dm_control.TASKS`): dm_control suite and manipulation (Jaco) state tasks
  with a documented sparse success (`dice_rl.envs.dm_control`), scripted experts for the
  reacher, point_mass and Jaco reach / lift tasks;
- `libero/<suite>/<task>`, e.g. `libero/libero_object/0`: a LIBERO task (`libero_spatial`,
  `libero_object`, `libero_goal`, `libero_10`; task index or name) with state observations
  and LIBERO's own success check (`dice_rl.envs.libero`). LIBERO pins robosuite 1.4.0, so
  it runs only in its own venv (`bash scripts/setup_libero.sh`: `.venv-libero`), served
  from there with `.venv-libero/bin/python -m dice_rl.serve_env --task libero/...`; a
  scripted pick-and-place expert for the libero_object and libero_spatial tasks
  (`dice_rl.experts.libero`);
- `gym/<id>`: any registered Gymnasium env that reports success in `info`.

`default_preset(task)` names the server's config preset of a task (`lift`, `can`, `square`,
`pick-place`; `default` for the others).

Camera observations: `pixel_obs(task)` says how a task's env gives them (`robosuite/*`
only, `obs="pixels"`: the images of `agentview` and `robot0_eye_in_hand` and a flat
`proprio`), for `dice-rl demos generate --obs pixels` and `dice-rl finetune --obs pixels`;
other tasks raise `ValueError` naming the families that have them (`PIXEL_FAMILIES`).

Example:
    >>> from dice_rl.tasks import parse_task
    >>> parse_task("robosuite/can")
    ('robosuite', 'can')
"""

from __future__ import annotations

import difflib
import importlib.util
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import numpy.typing as npt

__all__ = [
    "PIXEL_FAMILIES",
    "Expert",
    "PixelObs",
    "check_task",
    "default_preset",
    "make_env",
    "make_expert",
    "make_registered_env",
    "parse_task",
    "pixel_obs",
    "require_packages",
]

# Optional package -> the line that installs it (metaworld pins a mujoco that clashes with
# robosuite's, so it goes in without its dependencies).
INSTALL: dict[str, str] = {
    "robosuite": "pip install 'dice-rl[robosuite]'",
    "metaworld": "pip install 'dice-rl[mujoco]' && pip install --no-deps metaworld==3.1.1",
    "dm_control": "pip install 'dice-rl[dm_control]'",
    "mujoco": "pip install 'dice-rl[mujoco]'",
    "matplotlib": "pip install 'dice-rl[data]'",
    "h5py": "pip install 'dice-rl[data]'",
    "tensorboard": "pip install 'dice-rl[data]'",
    "imageio": "pip install 'dice-rl[data]'",
    "imageio_ffmpeg": "pip install 'dice-rl[data]'",
    "ray": "pip install 'dice-rl[ray]'",
    # robosuite 1.4.0 under LIBERO clashes with robosuite 1.5.2: a venv of its own.
    "libero": "bash scripts/setup_libero.sh (LIBERO runs in its own venv, .venv-libero; "
    "serve a task from there: .venv-libero/bin/python -m dice_rl.serve_env --task "
    "libero/libero_object/0, and connect with RemoteEnv or dice finetune --env-endpoint)",
}

FAMILIES = ("robosuite", "metaworld", "dm_control", "libero", "gym")
PRESETS: dict[str, str] = {
    "robosuite/lift": "lift",
    "robosuite/can": "can",
    "robosuite/square": "square",
    "metaworld/pick-place-v3": "pick-place",
}
"""Task id -> the server's config preset of that task (`default_preset`)."""
PIXEL_FAMILIES = ("robosuite",)
"""The families whose env adapter has camera observations (`pixel_obs`)."""


@dataclass(frozen=True)
class PixelObs:
    """How the env of a task gives camera observations (`pixel_obs`).

    Attributes:
        env_kwargs: The `make_env` arguments of the pixel env (its observation space is a
            `gymnasium.spaces.Dict` of uint8 [H, W, C] images and one flat key).
        cameras: The `Dict` keys of the images, in the order an agent takes them
            (`vision.cameras`); also their key names in a robomimic HDF5 demo file.
        obs_key: The flat `Dict` key: the agent's `obs` (`task.obs_dim` values).
        hdf5_obs_keys: The robomimic low-dim keys that make `obs_key` in a demo file, in
            order.
    """

    env_kwargs: dict[str, Any]
    cameras: tuple[str, ...]
    obs_key: str
    hdf5_obs_keys: tuple[str, ...]


class Expert(Protocol):
    """A scripted demonstrator: `reset` at the start of every episode, then `act` per step."""

    def reset(self, obs: npt.NDArray[np.float32], *, seed: int | None = None) -> None:
        """Starts an episode whose first observation is `obs` (`seed` seeds the noise)."""

    def act(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The action for `obs` (noise included)."""


def parse_task(task: str) -> tuple[str, str]:
    """Splits `family/name`; raises `ValueError` naming the known families."""
    family, sep, name = task.partition("/")
    if not sep or not name or family not in FAMILIES:
        raise ValueError(f"task: expected one of {[f + '/<name>' for f in FAMILIES]}, got {task!r}")
    return family, name


def task_names(family: str) -> list[str]:
    """The names a family accepts (Meta-World's and Gymnasium's from their registries)."""
    if family == "robosuite":
        from dice_rl.envs.robosuite import TASKS

        return sorted(TASKS)
    if family == "metaworld":
        from dice_rl.envs.metaworld import task_names as metaworld_names

        return metaworld_names()
    if family == "dm_control":
        from dice_rl.envs.dm_control import TASKS as DM_CONTROL_TASKS

        return sorted(DM_CONTROL_TASKS)
    if family == "libero":
        from dice_rl.envs.libero import task_names as libero_names

        return libero_names()
    return sorted(gym.envs.registry)


def check_task(task: str, field: str = "task") -> tuple[str, str]:
    """`parse_task`, and the name must exist in its family.

    Otherwise a `ValueError` names `field`, the known names and the closest one, before any
    env is built or folder made.

    Example:
        >>> check_task("robosuite/lfit", "--task")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: --task: unknown robosuite task 'lfit' (...); did you mean 'robosuite/lift'?
    """
    try:
        family, name = parse_task(task)
    except ValueError as err:
        raise ValueError(f"{field}: {str(err).removeprefix('task: ')}") from None
    require_packages(*task_packages(task))
    names = task_names(family)
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        known = ", ".join(names) if len(names) <= 20 else f"{len(names)} registered names"
        hint = f"; did you mean '{family}/{close[0]}'?" if close else ""
        raise ValueError(f"{field}: unknown {family} task {name!r} (known: {known}){hint}")
    return family, name


def require_packages(*names: str) -> None:
    """Fails fast when an optional package is missing.

    Raises `ModuleNotFoundError` with the install line of the first of `names` that is not
    installed, before any work starts (not at the first evaluation minutes later).
    """
    for name in names:
        if importlib.util.find_spec(name) is None:
            line = INSTALL.get(name, f"pip install {name}")
            raise ModuleNotFoundError(
                f"{name} is not installed; install it with: {line}", name=name
            )


def task_packages(task: str) -> tuple[str, ...]:
    """The optional packages the env adapter of `task` imports."""
    family, _ = parse_task(task)
    packages = {"robosuite": ("robosuite",), "metaworld": ("metaworld",), "libero": ("libero",)}
    return {**packages, "dm_control": ("dm_control",)}.get(family, ())


def default_preset(task: str) -> str:
    """The server's config preset of `task`: `PRESETS[task]`, else `"default"`.

    Example:
        >>> default_preset("metaworld/pick-place-v3"), default_preset("gym/Reach-v0")
        ('pick-place', 'default')
    """
    parse_task(task)
    return PRESETS.get(task, "default")


def pixel_obs(task: str, field: str = "--obs pixels") -> PixelObs:
    """How the env of `task` gives camera observations.

    Example:
        >>> spec = pixel_obs("robosuite/can")
        >>> spec.env_kwargs, spec.cameras, spec.obs_key
        ({'obs': 'pixels'}, ('agentview_image', 'robot0_eye_in_hand_image'), 'proprio')
        >>> pixel_obs("metaworld/pick-place-v3")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: --obs pixels: no camera observations for metaworld/pick-place-v3 (...)

    Raises:
        ValueError: The task's family has none (`PIXEL_FAMILIES`); the message starts with
            `field`.
    """
    family, _ = parse_task(task)
    if family not in PIXEL_FAMILIES:
        known = ", ".join(f"{f}/*" for f in PIXEL_FAMILIES)
        raise ValueError(f"{field}: no camera observations for {task} (tasks with them: {known})")
    # The robosuite adapter's (dice_rl.envs.robosuite: PIXEL_CAMERAS, PROPRIO_KEYS), written
    # out so that naming them imports no simulator.
    return PixelObs(
        env_kwargs={"obs": "pixels"},
        cameras=("agentview_image", "robot0_eye_in_hand_image"),
        obs_key="proprio",
        hdf5_obs_keys=("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"),
    )


def make_env(task: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """The Gymnasium env of `task` (keyword arguments go to the adapter).

    Raises:
        ModuleNotFoundError: The simulator package of `task` is missing; the message has
            its install line (`require_packages`).
    """
    family, name = parse_task(task)
    require_packages(*task_packages(task))
    if family == "robosuite":
        from dice_rl.envs.robosuite import make_robosuite_env

        return make_robosuite_env(name, **kwargs)
    if family == "metaworld":
        from dice_rl.envs.metaworld import make_metaworld_env

        return make_metaworld_env(name, **kwargs)
    if family == "dm_control":
        from dice_rl.envs.dm_control import make_dm_control_env

        return make_dm_control_env(name, **kwargs)
    if family == "libero":
        from dice_rl.envs.libero import make_libero_env

        return make_libero_env(name, **kwargs)
    return gym.make(name, **kwargs)


def make_registered_env(task: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """The entry point of the registered Gymnasium ids (`dice_rl.envs.GYM_IDS`).

    `make_env(task, **kwargs)` inside a `TimeLimit` at the adapter's own `horizon`, so that
    `env.spec.max_episode_steps` is the step the adapter truncates at.

    Example:
        >>> import gymnasium as gym
        >>> env = gym.make("dice_rl/robosuite-lift-v0", horizon=20)
        >>> env.spec.max_episode_steps, env.unwrapped.horizon
        (20, 20)
        >>> env.close()
    """
    env = make_env(task, **kwargs)
    horizon = getattr(env, "horizon", None)
    return gym.wrappers.TimeLimit(env, int(horizon)) if horizon is not None else env


# What `gym.make` reads off an entry point: with it, `render_mode="rgb_array_list"` gets
# Gymnasium's RenderCollection and `"human"` its HumanRendering around "rgb_array".
make_registered_env.metadata = {"render_modes": ["rgb_array"]}  # type: ignore[attr-defined]


def make_expert(task: str, noise_std: float = 0.0) -> Expert:
    """The scripted expert of `task`.

    Args:
        task: Task id, e.g. `robosuite/can`, `metaworld/assembly-v3` or
            `libero/libero_object/1`.
        noise_std: Std of the Gaussian noise on the arm dimensions (the gripper stays clean).

    Raises:
        ModuleNotFoundError: The simulator package of `task` is missing (with its install
            line).
    """
    family, name = parse_task(task)
    require_packages(*task_packages(task))
    if family == "robosuite":
        from dice_rl.experts.robosuite import make_robosuite_expert

        return make_robosuite_expert(name, noise_std)
    if family == "metaworld":
        from dice_rl.experts.metaworld import make_metaworld_expert

        return make_metaworld_expert(name, noise_std)
    if family == "dm_control":
        from dice_rl.experts.dm_control import make_dm_control_expert

        return make_dm_control_expert(name, noise_std)
    if family == "libero":
        from dice_rl.experts.libero import make_libero_expert

        return make_libero_expert(name, noise_std)
    raise ValueError(
        f"task: no scripted expert for {task!r} (experts exist for robosuite/*, "
        "metaworld/*, some dm_control/*, libero/libero_object/*, libero/libero_spatial/*)"
    )
