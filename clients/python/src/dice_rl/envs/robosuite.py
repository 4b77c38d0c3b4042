"""robosuite 1.5.2 Lift, Can and Square as Gymnasium envs (state or pixel obs, sparse reward).

Every task runs the Panda arm under OSC_POSE (7-D action: a delta position and a delta
axis-angle in the robot base frame, each in [-1, 1] and scaled by the controller to 5 cm and
0.5 rad per step, then the gripper: -1 opens, +1 closes), at 20 Hz, with `reward_shaping=False`,
`hard_reset=False` and robosuite's own renderers off.

Rendering (opt-in): `render_mode="rgb_array"` makes `render()` return the current frame,
a (height, width, 3) uint8 array (256 x 256 by default) from `camera` (default
`"agentview"`, robomimic's; also `"frontview"`, `"birdview"`, `"sideview"`,
`"robot0_eye_in_hand"`), drawn offscreen by `dice_rl.envs._render` (EGL on Linux unless
`MUJOCO_GL` says otherwise). The GL context is made at the first `render()` call; without
a render mode nothing is rendered or allocated. Rendering only reads the simulation, so it
does not change the episode.

Observation (`obs="state"`, the default): one flat float32 vector, in the robomimic low-dim
key order (`robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, object`):

===========  ===============  ======================================================
slice        key              meaning
===========  ===============  ======================================================
``0:3``      eef_pos          end-effector position, world frame (m)
``3:7``      eef_quat         end-effector orientation, world frame, quaternion xyzw
``7:9``      gripper_qpos     the two finger joints (m; about +-0.04 open, 0 shut)
``9:12``     obj_pos          object position, world frame (cube / Can / SquareNut)
``12:16``    obj_quat         object orientation, world frame, quaternion xyzw
``16:19``    (lift)           ``obj_pos - eef_pos`` (robosuite's ``gripper_to_cube_pos``)
``16:19``    (can, square)    object position in the end-effector frame
``19:23``    (can, square)    object orientation in the end-effector frame, xyzw
===========  ===============  ======================================================

So `obs_dim` is 19 for lift and 23 for can and square, the robomimic dimensions. Experts
read the object pose at the same offsets for every task (`OBJ_POS`, `OBJ_QUAT`). The
relative terms are computed here from the same step's poses, with robosuite's formula:
robosuite 1.5.2's own `*_to_robot0_eef_*` observables read zero right after a reset (they
run before the object's pose is in the observation cache).

Pixel observations (`obs="pixels"`): a `gymnasium.spaces.Dict` of

============================  ==========================  ==================================
key                           space                       meaning
============================  ==========================  ==================================
``agentview_image``           uint8 ``(S, S, 3)``, HWC    robomimic's front camera
``robot0_eye_in_hand_image``  uint8 ``(S, S, 3)``, HWC    the wrist camera
``proprio``                   float32 ``(9,)``            ``state[0:9]``: eef_pos, eef_quat,
                                                          gripper_qpos (`PROPRIO`)
============================  ==========================  ==================================

with `S = image_size` (96 by default). The images are robosuite's own camera observables
(`use_camera_obs=True`, `camera_names=PIXEL_CAMERAS`, no depth), drawn offscreen by
robosuite's renderer with its default settings (shadows, reflections, 4x multisampling;
`render_effects=False` switches shadows and reflections off, about twice the frame rate
with llvmpipe, for a run whose demos are rendered the same way) through its OpenGL context:
EGL unless `MUJOCO_GL` is `osmesa` or `glx` (robosuite sets `MUJOCO_GL=egl` on import
otherwise; without a GPU, Mesa's llvmpipe EGL works, at about 8 Lift steps per second on
one core against about 170 with `obs="state"`: `bench/pixels_env.py`). Images are the right
way up, row 0 at the top, whatever `robosuite.macros.IMAGE_CONVENTION` was when the env was
built (robosuite's default "opengl" convention gives them bottom row first; they are
flipped here as robomimic's `EnvRobosuite.get_observation` flips them), and HWC, the layout
of robomimic's HDF5 image datasets. `proprio` is robomimic's low-dim part of its image
configs (`PROPRIO_KEYS`); the object pose is left to the images. Rendering is
deterministic: the same seed gives the same images. The simulation, rewards, success steps
and seeding are those of `obs="state"` (rendering only reads the simulation): the same seed
and actions give the same episode, and `state_obs()` returns the state vector of the
current step, which the scripted experts read. Each pixel env makes its own context current
before robosuite draws and frees it (robosuite does neither), so several pixel envs in one
process do not draw into, or free, each other's; close a pixel env rather than drop it
(robosuite's finalizer frees its GL objects in whichever context is current then).

Episodes (`dice_rl.envs._episode`): the episode ends at the first step at which the task
succeeds, with reward 1.0 and `terminated=True`; every other step has reward 0.0, so the
return is the success indicator. `info["success"]` is True on that success step only.
`truncated` is True on step `horizon` (`HORIZONS`) unless the step is terminal.

Seeding: robosuite 1.5.2 draws object placements and the arm's initial-joint noise from one
`numpy.random.Generator` (`env.rng`) that its placement samplers share by reference.
`reset(seed=s)` re-seeds that generator in place, so the same seed gives the same initial
state whatever ran before; `reset()` without a seed continues the generator. The
constructor's `seed` seeds the first reset. The model itself is built once (`hard_reset`
is off) from the same generator, and Lift draws its cube's size there (edge 0.020-0.022
m): it is always built from `MODEL_SEED`, so every process, and so every subprocess env
of a vector env, has the same objects and the same seed gives the same episode anywhere.
The adapter leaves the global numpy RNG alone (robosuite 1.5.2 draws from it only for
observation noise and delays, which are off here).

Example:
    >>> from dice_rl.envs.robosuite import make_robosuite_env
    >>> env = make_robosuite_env("lift", horizon=5)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.action_space.shape
    ((19,), (7,))
    >>> env.close()
"""

from __future__ import annotations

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
    "CONTROL_FREQ",
    "DEFAULT_CAMERA",
    "EEF_POS",
    "EEF_QUAT",
    "GRIPPER_QPOS",
    "HORIZONS",
    "IMAGE_SIZE",
    "OBJ_POS",
    "OBJ_QUAT",
    "OBS_MODES",
    "PIXEL_CAMERAS",
    "PROPRIO",
    "PROPRIO_KEYS",
    "TASKS",
    "RobosuiteEnv",
    "make_robosuite_env",
]

# Observation slices shared by every task (see the module docstring).
EEF_POS = slice(0, 3)
EEF_QUAT = slice(3, 7)
GRIPPER_QPOS = slice(7, 9)
OBJ_POS = slice(9, 12)
OBJ_QUAT = slice(12, 16)
PROPRIO = slice(0, 9)
"""The `proprio` part of a pixel observation: eef_pos, eef_quat, gripper_qpos."""
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
"""robomimic's names of the `proprio` parts, in order (3 + 4 + 2 values)."""

OBS_MODES = ("state", "pixels")
"""The observation modes (`obs=`): the flat state vector, or camera images and `proprio`."""
PIXEL_CAMERAS = ("agentview", "robot0_eye_in_hand")
"""The cameras of `obs="pixels"`; the observation keys are `<camera>_image`."""
IMAGE_SIZE = 96
"""Default image height and width of `obs="pixels"`."""


@dataclass(frozen=True)
class TaskSpec:
    """How one task name maps onto robosuite.

    Args:
        env_name: The robosuite environment.
        obj: The prefix of the object's observables (`<obj>_pos`, `<obj>_quat`).
        horizon: Default time limit in env steps (20 Hz).
        rel_pose: The object part ends with the object's pose in the end-effector frame
            (7 values); otherwise with `obj_pos - eef_pos` (3 values).
    """

    env_name: str
    obj: str
    horizon: int
    rel_pose: bool


# Default horizons (steps at 20 Hz): 2-3x the clean scripted expert's mean episode length
# (lift 49, can 148, square 152; with noise 0.1: 55, 167, 245), below robomimic's 400-500
# for Can / Square to keep CPU cost down.
TASKS: dict[str, TaskSpec] = {
    "lift": TaskSpec("Lift", "cube", 150, rel_pose=False),
    "can": TaskSpec("PickPlaceCan", "Can", 300, rel_pose=True),
    "square": TaskSpec("NutAssemblySquare", "SquareNut", 400, rel_pose=True),
}
HORIZONS: dict[str, int] = {name: spec.horizon for name, spec in TASKS.items()}

CONTROL_FREQ = 20
"""Control steps per second (robosuite's default `control_freq`): the video frame rate."""
DEFAULT_CAMERA = "agentview"
"""The camera `render()` draws by default (robomimic's video camera)."""

MODEL_SEED = 0
"""Seed of robosuite's generator while the model is built (Lift's cube size): fixed, so
the objects do not depend on the process or on the episode seeds."""

# Settings that define the task contract; `make_robosuite_env` refuses to override them.
_FIXED = {
    "robots": "Panda",
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "use_camera_obs": False,
    "use_object_obs": True,
    "reward_shaping": False,
    "hard_reset": False,
    # The adapter owns the time limit; robosuite's own `done` would raise past its horizon.
    "ignore_done": True,
}
# `robosuite.make` settings that `obs="pixels"` fixes too (with `_pixel_kwargs`).
_PIXEL_FIXED = ("camera_names", "camera_heights", "camera_widths", "camera_depths",
                "camera_segmentations")  # fmt: skip


def _pixel_kwargs(size: int) -> dict[str, Any]:
    """The `robosuite.make` settings of `obs="pixels"` (they replace `_FIXED`'s renderer ones)."""
    return {
        "has_offscreen_renderer": True,
        "use_camera_obs": True,
        "camera_names": list(PIXEL_CAMERAS),
        "camera_heights": size,
        "camera_widths": size,
        "camera_depths": False,
    }


def _osc_pose_config() -> dict[str, Any]:
    """The BASIC composite controller config of robosuite with its arm part pinned to OSC_POSE."""
    import robosuite

    config = robosuite.load_composite_controller_config(controller="BASIC")
    arm = config["body_parts"]["right"]
    if arm["type"] != "OSC_POSE":  # BASIC's arm is OSC_POSE in 1.5.2; pin it regardless.
        arm["type"] = "OSC_POSE"
    return config


def _quat_mul(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Hamilton product of two xyzw quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _conj(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The conjugate of an xyzw quaternion."""
    return np.array([-q[0], -q[1], -q[2], q[3]])


def _quat_rotate_inv(q: npt.NDArray[np.float64], v: npt.NDArray[np.float64]) -> np.ndarray:
    """Rotates `v` by the inverse of the unit xyzw quaternion `q`."""
    return _quat_mul(_quat_mul(_conj(q), np.array([*v, 0.0])), q)[:3]


Obs = npt.NDArray[np.float32] | dict[str, npt.NDArray[Any]]
"""An observation: the flat state vector (`obs="state"`) or the pixel dict (`obs="pixels"`)."""


class RobosuiteEnv(gym.Env[Obs, npt.NDArray[np.float32]]):
    """One robosuite task (`lift`, `can` or `square`) behind the Gymnasium API.

    See the module docstring for the observation layouts, reward, termination and seeding.

    Args:
        name: The task: `lift`, `can` or `square`.
        horizon: Time limit in steps (`truncated` on that step); default `HORIZONS[name]`.
        seed: Seeds the first `reset` that is given no seed.
        obs: `"state"` (the flat vector) or `"pixels"` (camera images and `proprio`).
        image_size: Image height and width with `obs="pixels"`.
        render_effects: With `obs="pixels"`: robosuite's shadows and reflections in the
            camera images (True, its default) or neither (False, about 2x the frame rate
            with llvmpipe). Ignored with `obs="state"`.
        render_mode: None (no rendering) or `"rgb_array"` (`render()` returns a frame).
        width: Frame width in pixels.
        height: Frame height in pixels.
        camera: The camera `render()` draws (a robosuite camera name).
        **kwargs: More `robosuite.make` arguments (e.g. `control_freq`); the contract's
            settings (robot, controller, robosuite's renderers, reward, reset; the camera
            settings with `obs="pixels"`) cannot be overridden.

    Example:
        >>> env = RobosuiteEnv("can", horizon=3)
        >>> obs, _ = env.reset(seed=1)
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> obs.dtype, reward, info["success"]
        (dtype('float32'), 0.0, False)
        >>> env.close()
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (Gymnasium's attribute)
        "render_modes": list(RENDER_MODES),
        "render_fps": CONTROL_FREQ,
    }

    def __init__(
        self,
        name: str,
        *,
        horizon: int | None = None,
        seed: int | None = None,
        obs: str = "state",
        image_size: int = IMAGE_SIZE,
        render_effects: bool = True,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
        camera: str = DEFAULT_CAMERA,
        **kwargs: Any,
    ) -> None:
        if name not in TASKS:
            raise ValueError(f"name: expected one of {sorted(TASKS)}, got {name!r}")
        if obs not in OBS_MODES:
            raise ValueError(f"obs: expected one of {list(OBS_MODES)}, got {obs!r}")
        pixels = obs == "pixels"
        if pixels and image_size < 1:
            raise ValueError(f"image_size: expected >= 1, got {image_size}")
        owned = {*_FIXED, "controller_configs", "horizon", "seed"}
        owned |= set(_PIXEL_FIXED) if pixels else set()
        fixed = sorted(set(kwargs) & owned)
        if fixed:
            raise ValueError(f"kwargs: {fixed} are fixed by the robosuite/{name} task")
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon: expected >= 1, got {horizon}")
        check_render_mode(render_mode, width, height)
        load_triton_before_gl()
        import robosuite
        from robosuite import macros

        self.task = name
        self.obs_mode = obs
        self.image_size = int(image_size)
        self.render_effects = bool(render_effects)
        self.render_mode = render_mode
        self._frame_size, self._camera = (int(width), int(height)), camera
        # Videos play at the control rate.
        self.metadata = {**self.metadata, "render_fps": kwargs.get("control_freq", CONTROL_FREQ)}
        self._renderer: OffscreenRenderer | None = None
        self.task_spec = TASKS[name]
        self.horizon = self.task_spec.horizon if horizon is None else int(horizon)
        settings = {**_FIXED, **(_pixel_kwargs(self.image_size) if pixels else {})}
        # robosuite fixes its image row order when it builds the camera observables, from this
        # macro: "opengl" is bottom row first.
        self._flip = pixels and macros.IMAGE_CONVENTION == "opengl"
        self._sim: Any = robosuite.make(
            self.task_spec.env_name,
            controller_configs=_osc_pose_config(),
            horizon=self.horizon,
            seed=MODEL_SEED,
            **settings,
            **kwargs,
        )
        arm = self._sim.robots[0].composite_controller.part_controllers["right"]
        assert arm.name == "OSC_POSE", f"expected the OSC_POSE arm controller, got {arm.name}"
        low, high = self._sim.action_spec
        self.action_space = gym.spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        if render_mode is not None:
            camera_id(self._sim.sim.model._model, camera)  # a bad name fails here, not later
        if pixels and not self.render_effects:
            # robosuite.make made the camera observables' render context; the flags of its
            # scene last (no hard reset), so the first image of the first episode has them.
            import mujoco

            scene = self._sim.sim._render_context_offscreen.scn
            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        obs_dim = 23 if self.task_spec.rel_pose else 19
        self.state_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), dtype=np.float32)
        """The space of `state_obs()` (the observation space of `obs="state"`)."""
        self.observation_space: gym.spaces.Space[Any] = self.state_space
        if pixels:
            size = (self.image_size, self.image_size, 3)
            image = gym.spaces.Box(0, 255, size, dtype=np.uint8)
            parts: dict[str, gym.spaces.Space[Any]] = {f"{c}_image": image for c in PIXEL_CAMERAS}
            n = PROPRIO.stop - PROPRIO.start
            parts["proprio"] = gym.spaces.Box(-np.inf, np.inf, (n,), dtype=np.float32)
            self.observation_space = gym.spaces.Dict(parts)
        self._state = np.zeros(obs_dim, dtype=np.float32)
        self._first_seed = seed
        self._episode = SparseEpisode(self.horizon)

    @property
    def pixel_kwargs(self) -> dict[str, Any]:
        """The `robosuite.make` camera settings of this env (`{}` with `obs="state"`)."""
        return _pixel_kwargs(self.image_size) if self.obs_mode == "pixels" else {}

    def state_obs(self) -> npt.NDArray[np.float32]:
        """The state vector of the current step (the `obs="state"` observation), a copy.

        With `obs="pixels"` this is what the scripted experts read; it is the same step's
        simulation as the returned images.
        """
        return self._state.copy()

    def _observe(self, d: dict[str, npt.NDArray[Any]]) -> Obs:
        """The observation of this env's mode from robosuite's observation dict."""
        self._state = self._obs(d)
        if self.obs_mode == "state":
            return self._state.copy()
        out: dict[str, npt.NDArray[Any]] = {}
        for cam in PIXEL_CAMERAS:
            img = d[f"{cam}_image"]
            out[f"{cam}_image"] = np.ascontiguousarray(img[::-1] if self._flip else img)
        out["proprio"] = self._state[PROPRIO].copy()
        return out

    def _make_current(self) -> None:
        """Makes robosuite's GL context current (pixels): robosuite draws into whichever is."""
        context = getattr(self._sim.sim, "_render_context_offscreen", None)
        if context is not None:
            context.gl_ctx.make_current()

    def _obs(self, d: dict[str, npt.NDArray[np.float64]]) -> npt.NDArray[np.float32]:
        """The flat observation (module docstring) from robosuite's observation dict."""
        eef_pos, eef_quat = d["robot0_eef_pos"], d["robot0_eef_quat"]
        obj_pos, obj_quat = d[f"{self.task_spec.obj}_pos"], d[f"{self.task_spec.obj}_quat"]
        if self.task_spec.rel_pose:
            eef_q = eef_quat / np.linalg.norm(eef_quat)
            rel = [_quat_rotate_inv(eef_q, obj_pos - eef_pos), _quat_mul(_conj(eef_q), obj_quat)]
        else:
            rel = [obj_pos - eef_pos]
        parts = [eef_pos, eef_quat, d["robot0_gripper_qpos"], obj_pos, obj_quat, *rel]
        return np.concatenate(parts).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        """Starts an episode; the same `seed` gives the same initial state.

        Args:
            seed: Re-seeds robosuite's placement / initial-noise generator in place.
            options: Unused.

        Returns:
            The first observation and `{"success": False}`.
        """
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        if seed is not None:
            # In place: the placement samplers hold a reference to this very generator.
            fresh = np.random.default_rng(seed).bit_generator.state
            self._sim.rng.bit_generator.state = fresh
        if self.obs_mode == "pixels":
            self._make_current()
        obs = self._observe(self._sim.reset())
        self._episode.start()
        return obs, {"success": False}

    def step(self, action: npt.ArrayLike) -> tuple[Obs, float, bool, bool, dict[str, Any]]:
        """Applies one 7-D action for one control step (50 ms).

        Args:
            action: OSC_POSE delta pose and gripper, shape (7,), within `action_space`.

        Returns:
            `(obs, reward, terminated, truncated, info)`: reward 1.0 and `terminated` on
            the first success step, `truncated` on step `horizon` unless it succeeds.
        """
        self._episode.check_can_step()
        act = np.asarray(action, dtype=np.float64)
        if act.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape}, got {act.shape}")
        if self.obs_mode == "pixels":
            self._make_current()
        d, _, _, _ = self._sim.step(act)
        reward, terminated, truncated, info = self._episode.record(self._sim._check_success)
        return self._observe(d), reward, terminated, truncated, info

    def render(self) -> npt.NDArray[np.uint8] | None:  # type: ignore[override]
        """The current frame with `render_mode="rgb_array"`, else None (nothing is drawn).

        Returns:
            A new (height, width, 3) uint8 array from `camera`.
        """
        if self.render_mode is None:
            return None
        if self._sim is None:
            raise RuntimeError("render: the env is closed")
        sim = self._sim.sim
        if self._renderer is None:
            width, height = self._frame_size
            self._renderer = OffscreenRenderer(sim.model._model, width, height, self._camera)
        return self._renderer.render(sim.data._data)

    def close(self) -> None:
        """Frees the simulator (and the renderer); calling it again does nothing."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._sim is not None:
            if self.obs_mode == "pixels":
                # robosuite frees its MjrContext in whichever GL context is current: in
                # another env's, it would delete that env's framebuffers. Freed here, in its
                # own; robosuite's second free finds nothing left.
                self._make_current()
                context = getattr(self._sim.sim, "_render_context_offscreen", None)
                if context is not None:
                    context.con.free()
            self._sim.close()
            self._sim = None
            self._episode.over = True

    def __repr__(self) -> str:
        mode = ", obs='pixels'" if self.obs_mode == "pixels" else ""
        return f"RobosuiteEnv({self.task!r}, horizon={self.horizon}{mode})"


def make_robosuite_env(
    name: str, *, horizon: int | None = None, seed: int | None = None, **kwargs: Any
) -> RobosuiteEnv:
    """The robosuite task `name` (`lift`, `can` or `square`) as a Gymnasium env.

    Args:
        name: The task name.
        horizon: Time limit in steps; default `HORIZONS[name]`.
        seed: Seeds the first `reset` that is given no seed.
        **kwargs: `obs`, `image_size`, `render_effects`, `render_mode`, `width`, `height`,
            `camera` (see `RobosuiteEnv`), and more `robosuite.make` arguments (not the
            contract's fixed settings).

    Returns:
        A `RobosuiteEnv`.
    """
    return RobosuiteEnv(name, horizon=horizon, seed=seed, **kwargs)
