"""dm_control suite and manipulation tasks as Gymnasium envs (state observations, sparse reward).

Task names are `<domain>-<task>`: a dm_control suite domain and task (`reacher-easy`), or
`manipulation-<name>` for a dm_control.manipulation state ("features") task
(`manipulation-reach_site_features`, the Kinova Jaco arm and three-finger hand). Only the
tasks of `TASKS` are accepted: each has a documented sparse success.

======================================  ===  ===  ====================================  =======
name                                    obs  act  success (the step's state)            horizon
======================================  ===  ===  ====================================  =======
``reacher-easy``                        6    2    finger sphere touches the target       60
                                                  (centre distance <= target radius
                                                  0.05 + finger radius 0.01)
``reacher-hard``                        6    2    the same with target radius 0.015      60
``point_mass-easy``                     4    2    mass centre within 0.015 m (the        300
                                                  target's radius) of the target
``ball_in_cup-catch``                   8    2    the ball inside the cup                250
``finger-turn_easy``                    12   2    the spinner's tip inside the target    250
                                                  (radius 0.07)
``finger-turn_hard``                    12   2    the same, target radius 0.03           250
``manipulation-reach_site_features``    45   9    pinch site within 0.05 m of the        75
                                                  target site
``manipulation-reach_duplo_features``   55   9    pinch site within 0.05 m of the        75
                                                  brick's origin
``manipulation-lift_brick_features``    55   9    brick's lowest corner 0.3 m above      300
                                                  its settled start height
======================================  ===  ===  ====================================  =======

Every success but point_mass's is dm_control's own reward reaching 1.0 (the inside of its
tolerance bound); point_mass's dense reward also pays for small controls, so its success is
the distance alone. Experts (`dice_rl.experts.dm_control`) exist for `reacher-*`,
`point_mass-easy`, `manipulation-reach_*` and `manipulation-lift_brick_features`.

Actions: each dimension in [-1, 1], mapped linearly onto dm_control's actuator range (the
suite tasks' torques are already [-1, 1]; the Jaco arm's are joint velocities, +-0.63 rad/s
for joints 1-3, +-0.84 for 4-6, then the three fingers' velocities, +-5 rad/s, positive
closes). Out-of-range actions are clipped. Control rates: 50 Hz for the suite, 25 Hz for
manipulation (dm_control's).

Observation: one flat float32 vector, dm_control's observation entries each flattened in C
order and concatenated in the fixed key order of `TASKS[name].obs_keys` (`obs_slices(name)`
maps keys to slices). The suite's orders are dm_control's; for example reacher is
``position`` (2 joint angles, rad, unwrapped), ``to_target`` (target minus finger, xy, m),
``velocity`` (2). Manipulation tasks (prefix ``jaco_arm/`` on the arm's keys):

===========  ===============================  ============================================
slice        key                              meaning
===========  ===============================  ============================================
``0:12``     ``joints_pos``                   (sin, cos) of each of the 6 arm joints
``12:18``    ``joints_torque``                arm joint torques (N m)
``18:24``    ``joints_vel``                   arm joint velocities (rad/s)
``24:27``    ``jaco_hand/joints_pos``         finger joint angles (rad)
``27:30``    ``jaco_hand/joints_vel``         finger joint velocities
``30:33``    ``jaco_hand/pinch_site_pos``     pinch site (the tool centre), world (m)
``33:42``    ``jaco_hand/pinch_site_rmat``    pinch site rotation matrix, row major
``42:45``    ``target_position``              reach_site: the target site, world (m)
``42:45``    ``duplo2x4/angular_velocity``    reach_duplo, lift_brick: brick's, then
``45:48``    ``duplo2x4/linear_velocity``     its linear velocity, orientation (wxyz) and
``48:52``    ``duplo2x4/orientation``         position (world, m)
``52:55``    ``duplo2x4/position``
===========  ===============================  ============================================

Episodes (`dice_rl.envs._episode`): the episode ends at the first step at which the task
succeeds, with reward 1.0 and `terminated=True`; every other step has reward 0.0 (dm_control's
dense reward is dropped), so the return is the success indicator. `info["success"]` is True
on that success step only. `truncated` is True on step `horizon` (`HORIZONS`) unless the step
is terminal. dm_control's own time limit is off (the adapter owns the horizon).

Seeding: dm_control draws every initial state (joint angles, target and prop placement, the
Jaco's initial tool pose and finger closure) from one `numpy.random.RandomState` (the suite
task's `random`, the composer environment's `random_state`). `reset(seed=s)` re-seeds that
generator in place from `MT19937(s)`, so the same seed gives the same initial state whatever
ran before; `reset()` without a seed continues the generator. The constructor's `seed`
seeds the first reset. An initial state that already succeeds is redrawn from the same
generator (dm_control's own draws do so in about 6% of reacher-easy and 20% of
finger-turn_easy episodes), so every episode needs at least one step. The model is built
from the fixed `MODEL_SEED`, so every process (every subprocess env of a vector env) has
the same model and the same seed gives the same episode anywhere. The global numpy RNG is
left alone.

Rendering (opt-in): `render_mode="rgb_array"` makes `render()` return the current frame,
a (height, width, 3) uint8 array (256 x 256 by default) from `camera`, by default the
task's first camera, dm_control's `camera_id=0` (`DEFAULT_CAMERAS`: ``fixed`` for reacher
and point_mass, a top-down view; ``cam0`` for ball_in_cup and finger; ``front_close`` for
the manipulation tasks). It is drawn offscreen by `dice_rl.envs._render` from the
`Physics`' MuJoCo model and data (EGL on Linux unless `MUJOCO_GL` says otherwise; Mesa's
llvmpipe without a GPU), with the same camera and model visuals as dm_control's
`physics.render(height, width, camera_id)` but shadows and reflections off. Not through
`physics.render`: dm_control fixes its OpenGL backend when it is first imported (GLFW,
which needs a display, unless `MUJOCO_GL` was set by then), and draws 3-7x slower under
software rendering. The renderer (a GL context, the model's meshes and textures) is made at
the first `render()` call, and again at the first one after each reset of a manipulation
task (composer compiles a new model at every reset; about 0.2 s); without a render mode
nothing is rendered or allocated.
Rendering only reads the simulation, so the same seed and actions give the same episode
with or without it; videos play at the control rate (`metadata["render_fps"]`: 50 or 25).

dm_control is imported on the first env built, with its GLFW "no display" warning silenced
(it probes for an OpenGL backend at import; `MUJOCO_GL` is left as it is).

Example:
    >>> from dice_rl.envs.dm_control import make_dm_control_env
    >>> env = make_dm_control_env("reacher-easy", horizon=5)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.action_space.shape
    ((6,), (2,))
    >>> env.close()
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from dice_rl.envs._episode import SparseEpisode
from dice_rl.envs._render import (
    DEFAULT_SIZE,
    RENDER_MODES,
    OffscreenRenderer,
    camera_id,
    check_render_mode,
    load_triton_before_gl,
)

__all__ = [
    "DEFAULT_CAMERAS",
    "HORIZONS",
    "MODEL_SEED",
    "TASKS",
    "DmControlEnv",
    "TaskSpec",
    "build_dm_env",
    "make_dm_control_env",
    "obs_slices",
]

MANIPULATION = "manipulation"
"""The domain prefix of dm_control.manipulation tasks."""

MODEL_SEED = 0
"""Seed of the dm_control generator at construction: fixed, so the model and the first
unseeded episode do not depend on the process."""

MAX_REDRAWS = 100
"""Initial states drawn at most per reset while they already succeed."""


def _reward_is_one(physics: Any, reward: float) -> bool:
    """dm_control's reward is 1.0: inside its tolerance bound (its own success)."""
    return reward >= 1.0


def _point_mass_in_target(physics: Any, reward: float) -> bool:
    """The point mass's centre is within the target's radius of the target's."""
    return bool(physics.mass_to_target_dist() <= physics.named.model.geom_size["target", 0])


_JACO = (
    ("jaco_arm/joints_pos", 12),
    ("jaco_arm/joints_torque", 6),
    ("jaco_arm/joints_vel", 6),
    ("jaco_arm/jaco_hand/joints_pos", 3),
    ("jaco_arm/jaco_hand/joints_vel", 3),
    ("jaco_arm/jaco_hand/pinch_site_pos", 3),
    ("jaco_arm/jaco_hand/pinch_site_rmat", 9),
)
_DUPLO = (
    ("duplo2x4/angular_velocity", 3),
    ("duplo2x4/linear_velocity", 3),
    ("duplo2x4/orientation", 4),
    ("duplo2x4/position", 3),
)


@dataclass(frozen=True)
class TaskSpec:
    """How one task name maps onto dm_control.

    Args:
        domain: The suite domain, or `"manipulation"`.
        task: The suite task, or the manipulation environment name.
        obs_keys: `(key, size)` of each observation entry, in the flat vector's order.
        horizon: Default time limit in env steps.
        success: `(physics, dm_control reward) -> bool` after a step.
    """

    domain: str
    task: str
    obs_keys: tuple[tuple[str, int], ...]
    horizon: int
    success: Callable[[Any, float], bool] = _reward_is_one

    @property
    def obs_dim(self) -> int:
        """Length of the flat observation."""
        return sum(size for _, size in self.obs_keys)


_REACHER = (("position", 2), ("to_target", 2), ("velocity", 2))
_FINGER = (
    ("position", 4),
    ("velocity", 3),
    ("touch", 2),
    ("target_position", 2),
    ("dist_to_target", 1),
)

# Default horizons: about 3x the clean expert's mean episode length on seeds 0-99 where there
# is an expert (dice_rl.experts.dm_control: reacher-easy 16, reacher-hard 19, point_mass-easy
# 102, reach_site 20, reach_duplo 26, lift_brick 109 steps; at noise 0.3: 17, 21, 114, 23,
# 28, 121), else 5 s (dm_control's episodes are 20 s) to keep CPU cost down.
TASKS: dict[str, TaskSpec] = {
    "reacher-easy": TaskSpec("reacher", "easy", _REACHER, 60),
    "reacher-hard": TaskSpec("reacher", "hard", _REACHER, 60),
    "point_mass-easy": TaskSpec(
        "point_mass", "easy", (("position", 2), ("velocity", 2)), 300, _point_mass_in_target
    ),
    "ball_in_cup-catch": TaskSpec("ball_in_cup", "catch", (("position", 4), ("velocity", 4)), 250),
    "finger-turn_easy": TaskSpec("finger", "turn_easy", _FINGER, 250),
    "finger-turn_hard": TaskSpec("finger", "turn_hard", _FINGER, 250),
    "manipulation-reach_site_features": TaskSpec(
        MANIPULATION, "reach_site_features", (*_JACO, ("target_position", 3)), 75
    ),
    "manipulation-reach_duplo_features": TaskSpec(
        MANIPULATION, "reach_duplo_features", (*_JACO, *_DUPLO), 75
    ),
    "manipulation-lift_brick_features": TaskSpec(
        MANIPULATION, "lift_brick_features", (*_JACO, *_DUPLO), 300
    ),
}
HORIZONS: dict[str, int] = {name: spec.horizon for name, spec in TASKS.items()}
DEFAULT_CAMERAS: dict[str, str] = {
    "reacher": "fixed",
    "point_mass": "fixed",
    "ball_in_cup": "cam0",
    "finger": "cam0",
    MANIPULATION: "front_close",
}
"""Domain -> the camera `render()` draws by default: the model's first (dm_control's
`camera_id=0`, its pixel wrapper's default)."""


def obs_slices(name: str) -> dict[str, slice]:
    """Each observation key of task `name` -> its slice of the flat vector."""
    out, start = {}, 0
    for key, size in TASKS[name].obs_keys:
        out[key] = slice(start, start + size)
        start += size
    return out


def build_dm_env(name: str) -> Any:
    """The dm_control environment of task `name`, time limit off, built from `MODEL_SEED`.

    Args:
        name: A `TASKS` name.

    Returns:
        A `dm_control.rl.control.Environment` (suite) or `dm_control.composer.Environment`
        (manipulation).
    """
    spec = TASKS[name]
    load_triton_before_gl()  # dm_control loads a GL library when imported
    with warnings.catch_warnings():
        # dm_control probes GLFW at import; without a display that only warns.
        warnings.filterwarnings("ignore", module="glfw")
        import dm_control.manipulation  # registers the manipulation tasks
        from dm_control import composer, suite

    if spec.domain == MANIPULATION:
        task = dm_control.manipulation.shared.registry.get_constructor(spec.task)()
        return composer.Environment(task, time_limit=float("inf"), random_state=MODEL_SEED)
    return suite.load(
        spec.domain, spec.task, task_kwargs={"random": MODEL_SEED, "time_limit": float("inf")}
    )


class DmControlEnv(gym.Env[npt.NDArray[np.float32], npt.NDArray[np.float32]]):
    """One dm_control task (`TASKS`) behind the Gymnasium API, sparse reward.

    See the module docstring for the observation layout, actions, reward, termination and
    seeding.

    Args:
        name: A `TASKS` name, e.g. `reacher-easy` or `manipulation-reach_site_features`.
        horizon: Time limit in steps (`truncated` on that step); default `HORIZONS[name]`.
        seed: Seeds the first `reset` that is given no seed.
        render_mode: None (no rendering) or `"rgb_array"` (`render()` returns a frame).
        width: Frame width in pixels.
        height: Frame height in pixels.
        camera: The camera `render()` draws (a camera name of the task's model); default
            `DEFAULT_CAMERAS[domain]`.

    Example:
        >>> env = DmControlEnv("manipulation-reach_site_features", horizon=3)
        >>> obs, _ = env.reset(seed=1)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> obs.shape, obs.dtype, reward, info["success"]
        ((45,), dtype('float32'), 0.0, False)
        >>> env.close()
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (Gymnasium's attribute)
        "render_modes": list(RENDER_MODES),
        "render_fps": 50,  # the suite's control rate; per env: 1 / control_timestep
    }

    def __init__(
        self,
        name: str,
        *,
        horizon: int | None = None,
        seed: int | None = None,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
        camera: str | None = None,
    ) -> None:
        if name not in TASKS:
            raise ValueError(f"name: expected one of {sorted(TASKS)}, got {name!r}")
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon: expected >= 1, got {horizon}")
        check_render_mode(render_mode, width, height)
        self.task = name
        self.task_spec = TASKS[name]
        self.horizon = self.task_spec.horizon if horizon is None else int(horizon)
        self.render_mode = render_mode
        self._frame_size = (int(width), int(height))
        self._camera = DEFAULT_CAMERAS[self.task_spec.domain] if camera is None else camera
        self._renderer: OffscreenRenderer | None = None
        self._rendered_model: Any = None  # the `mujoco.MjModel` the renderer draws
        self._dm: Any = build_dm_env(name)
        # Videos play at the control rate.
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self._dm.control_timestep())}
        if render_mode is not None:
            camera_id(self._dm.physics.model.ptr, self._camera)  # a bad name fails here
        keys = {k for k, _ in self.task_spec.obs_keys}
        if keys != set(self._dm.observation_spec()):
            raise RuntimeError(
                f"dm_control {name}: observation keys {sorted(self._dm.observation_spec())}, "
                f"expected {sorted(keys)} (another dm_control version?)"
            )
        spec = self._dm.action_spec()
        self._act_low = np.asarray(spec.minimum, dtype=np.float64)
        self._act_high = np.asarray(spec.maximum, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, spec.shape, dtype=np.float32)
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, (self.task_spec.obs_dim,), dtype=np.float32
        )
        # The generator every dm_control initial state is drawn from (shared by reference).
        self._rng: np.random.RandomState = (
            self._dm.random_state if self.task_spec.domain == MANIPULATION else self._dm.task.random
        )
        self._first_seed = seed
        self._episode = SparseEpisode(self.horizon)

    @property
    def physics(self) -> Any:
        """The dm_control `Physics` (read it; stepping it bypasses the episode bookkeeping)."""
        return self._dm.physics

    def _obs(self, observation: dict[str, Any]) -> npt.NDArray[np.float32]:
        """The flat observation (module docstring) from dm_control's observation dict."""
        parts = [np.asarray(observation[k], np.float64).ravel() for k, _ in self.task_spec.obs_keys]
        return np.concatenate(parts).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Starts an episode; the same `seed` gives the same initial state.

        Args:
            seed: Re-seeds dm_control's initial-state generator in place.
            options: Unused.

        Returns:
            The first observation and `{"success": False}`.
        """
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        if seed is not None:
            # In place: the task (and its initializers) hold this very generator.
            fresh = np.random.RandomState(np.random.MT19937(seed))
            self._rng.set_state(fresh.get_state())
        ts = self._dm.reset()
        for _ in range(MAX_REDRAWS):
            if not self._succeeded(self._dm.task.get_reward(self._dm.physics)):
                break
            ts = self._dm.reset()  # already a success: the next draw of the same generator
        else:
            raise RuntimeError(f"{self.task}: {MAX_REDRAWS} initial states in a row succeed")
        self._episode.start()
        return self._obs(ts.observation), {"success": False}

    def _succeeded(self, dm_reward: float) -> bool:
        """The task's success check on the current state (`dm_reward`: dm_control's reward)."""
        return bool(self.task_spec.success(self._dm.physics, dm_reward))

    def step(
        self, action: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Applies one action for one control step.

        Args:
            action: Normalized actuator commands in [-1, 1] (clipped), shape `action_space`.

        Returns:
            `(obs, reward, terminated, truncated, info)`: reward 1.0 and `terminated` on
            the first success step, `truncated` on step `horizon` unless it succeeds.
        """
        self._episode.check_can_step()
        act = np.asarray(action, dtype=np.float64)
        if act.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape}, got {act.shape}")
        scaled = self._act_low + (np.clip(act, -1.0, 1.0) + 1.0) / 2 * (
            self._act_high - self._act_low
        )
        ts = self._dm.step(scaled)
        dm_reward = float(ts.reward or 0.0)
        reward, terminated, truncated, info = self._episode.record(
            lambda: self._succeeded(dm_reward)
        )
        if ts.last() and not (terminated or truncated):
            # dm_control ended the episode itself (none of TASKS does without a time limit).
            truncated = self._episode.over = True
        return self._obs(ts.observation), reward, terminated, truncated, info

    def render(self) -> npt.NDArray[np.uint8] | None:  # type: ignore[override]
        """The current frame with `render_mode="rgb_array"`, else None (nothing is drawn).

        Returns:
            A new (height, width, 3) uint8 array from `camera`.
        """
        if self.render_mode is None:
            return None
        if self._dm is None:
            raise RuntimeError("render: the env is closed")
        physics = self._dm.physics
        model = physics.model.ptr
        if self._renderer is not None and self._rendered_model is not model:
            # composer compiles a new model at every reset (the manipulation tasks).
            self._renderer.close()
            self._renderer = None
        if self._renderer is None:
            width, height = self._frame_size
            self._renderer = OffscreenRenderer(model, width, height, self._camera)
            self._rendered_model = model
        return self._renderer.render(physics.data.ptr)

    def close(self) -> None:
        """Frees the simulator (and the renderer); calling it again does nothing."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = self._rendered_model = None
        if self._dm is not None:
            self._dm.close()
            self._dm = None
            self._episode.over = True

    def __repr__(self) -> str:
        return f"DmControlEnv({self.task!r}, horizon={self.horizon})"


def make_dm_control_env(
    name: str,
    *,
    horizon: int | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    width: int = DEFAULT_SIZE,
    height: int = DEFAULT_SIZE,
    camera: str | None = None,
) -> DmControlEnv:
    """The dm_control task `name` (e.g. `reacher-easy`) as a Gymnasium env.

    Args:
        name: A `TASKS` name.
        horizon: Time limit in steps; default `HORIZONS[name]`.
        seed: Seeds the first `reset` that is given no seed.
        render_mode: None (no rendering) or `"rgb_array"` (`render()` returns a frame).
        width: Frame width in pixels.
        height: Frame height in pixels.
        camera: The camera `render()` draws; default the task's first
            (`DEFAULT_CAMERAS`).

    Returns:
        A `DmControlEnv`.
    """
    return DmControlEnv(
        name, horizon=horizon, seed=seed, render_mode=render_mode, width=width, height=height,
        camera=camera,
    )  # fmt: skip
