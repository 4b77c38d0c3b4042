"""Scripted waypoint experts for robosuite Lift, Can and Square (`dice_rl.envs.robosuite`).

Each expert is a small state machine over the flat observation: it reads the end-effector
pose (`EEF_POS`, `EEF_QUAT`) and the object pose (`OBJ_POS`, `OBJ_QUAT`) at the offsets the
env adapter documents, and emits OSC_POSE actions:

- position: `clip(10 * (target - eef_pos), -1, 1)` (full speed, 5 cm per step, beyond 10 cm);
- orientation: the gripper points straight down at a commanded yaw; the action is the
  axis-angle error to that orientation over the controller's 0.5 rad scale, clipped;
- gripper: -1 (open) or +1 (close), never noisy.

Noise: `N(0, noise_std)` on the six arm dimensions, then clipped to [-1, 1], drawn from a
generator seeded by `reset(obs, seed=...)`.

Example:
    >>> from dice_rl.envs.robosuite import make_robosuite_env
    >>> from dice_rl.experts.robosuite import make_robosuite_expert
    >>> env, expert = make_robosuite_env("lift"), make_robosuite_expert("lift", 0.0)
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

import numpy as np
import numpy.typing as npt

from dice_rl.envs.robosuite import EEF_POS, EEF_QUAT, OBJ_POS, OBJ_QUAT

__all__ = ["CanExpert", "LiftExpert", "SquareExpert", "WaypointExpert", "make_robosuite_expert"]

OPEN, CLOSE = -1.0, 1.0
# OSC_POSE scales a unit rotation action to 0.5 rad (robosuite 1.5.2 BASIC config).
ROT_SCALE = 0.5
# Gripper pointing down: 180 degrees about world x (fingers close along the eef y axis).
R_DOWN = np.diag([1.0, -1.0, -1.0])


def quat_to_mat(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation matrix of an xyzw quaternion (normalized first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of(q: npt.ArrayLike) -> float:
    """Heading of the frame's x axis in the world xy plane (rad)."""
    r = quat_to_mat(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """`angle` wrapped into [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def rot_error(target: npt.NDArray[np.float64], current: npt.NDArray[np.float64]) -> np.ndarray:
    """Axis-angle vector (world frame) that rotates `current` onto `target`."""
    r = target @ current.T
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # no rotation, or exactly 180 degrees (never commanded here)
        return np.zeros(3)
    return axis / norm * angle


def above(point: npt.ArrayLike, dz: float) -> npt.NDArray[np.float64]:
    """`point` raised by `dz` metres."""
    return np.asarray(point, dtype=np.float64) + np.array([0.0, 0.0, dz])


def down_at_yaw(yaw: float) -> npt.NDArray[np.float64]:
    """The gripper-down orientation turned by `yaw` about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_DOWN


class WaypointExpert:
    """Base of the scripted experts: phases, the pose servo and the arm noise.

    Subclasses implement `_plan` (called by `reset`) and `_clean` (the noise-free action).

    Args:
        noise_std: Std of the Gaussian noise added to the six arm dimensions.
    """

    def __init__(self, noise_std: float = 0.0) -> None:
        if noise_std < 0:
            raise ValueError(f"noise_std: expected >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng()
        self.phase = 0
        self._phase_steps = 0

    def reset(self, obs: npt.NDArray[np.float32], *, seed: int | None = None) -> None:
        """Starts an episode whose first observation is `obs`.

        Args:
            obs: The first observation.
            seed: Seeds the noise generator.
        """
        self._rng = np.random.default_rng(seed)
        self.phase, self._phase_steps = 0, 0
        self._plan(np.asarray(obs, dtype=np.float64))

    def act(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The action for `obs`: the clean waypoint action plus arm noise, in [-1, 1].

        Args:
            obs: The current observation.

        Returns:
            A float32 action of shape (7,).
        """
        action = self._clean(np.asarray(obs, dtype=np.float64))
        self._phase_steps += 1
        if self.noise_std > 0:
            action[:6] += self._rng.normal(0.0, self.noise_std, 6)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _next(self) -> None:
        """Moves on to the next phase."""
        self.phase, self._phase_steps = self.phase + 1, 0

    @staticmethod
    def servo(
        obs: npt.NDArray[np.float64], target: npt.ArrayLike, yaw: float, gripper: float
    ) -> npt.NDArray[np.float64]:
        """The clean action driving the eef to `target` at gripper-down `yaw`.

        Args:
            obs: The current observation.
            target: Target eef position (world, m).
            yaw: Target gripper yaw about world z (rad).
            gripper: `OPEN` or `CLOSE`.

        Returns:
            The 7-D action (unclipped rotation part clipped to [-1, 1]).
        """
        pos = np.clip(10.0 * (np.asarray(target) - obs[EEF_POS]), -1.0, 1.0)
        err = rot_error(down_at_yaw(yaw), quat_to_mat(obs[EEF_QUAT]))
        rot = np.clip(err / ROT_SCALE, -1.0, 1.0)
        return np.array([*pos, *rot, gripper])

    @staticmethod
    def reached(obs: npt.NDArray[np.float64], target: npt.ArrayLike, tol: float) -> bool:
        """The eef is within `tol` metres of `target`."""
        return bool(np.linalg.norm(np.asarray(target) - obs[EEF_POS]) < tol)

    def _plan(self, obs: npt.NDArray[np.float64]) -> None:
        """Episode setup from the first observation (subclasses)."""

    def _clean(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The noise-free action (subclasses)."""
        raise NotImplementedError


class LiftExpert(WaypointExpert):
    """Lift: above the cube, down, close, up.

    The gripper yaw matches the cube's yaw modulo 90 degrees, so the fingers close on two
    faces.

    Args:
        noise_std: Std of the Gaussian noise added to the six arm dimensions.
    """

    def _plan(self, obs: npt.NDArray[np.float64]) -> None:
        self.yaw = wrap(yaw_of(obs[OBJ_QUAT]), np.pi / 2)

    def _clean(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        cube = obs[OBJ_POS]
        if self.phase == 0:  # hover 6 cm above the cube
            target = above(cube, 0.06)
            if self.reached(obs, target, 0.01) or self._phase_steps > 60:
                self._next()
            return self.servo(obs, target, self.yaw, OPEN)
        if self.phase == 1:  # descend to the cube's centre
            target = above(cube, -0.005)
            if self.reached(obs, target, 0.008) or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, self.yaw, OPEN)
        if self.phase == 2:  # close in place
            if self._phase_steps >= 8:
                self._next()
            return self.servo(obs, obs[EEF_POS], self.yaw, CLOSE)
        return self.servo(obs, above(cube, 0.15), self.yaw, CLOSE)


class CanExpert(WaypointExpert):
    """Can: grasp the can, carry it high over the target bin, lower, release, leave.

    The last phase lifts the gripper away: robosuite counts the can as placed only once the
    gripper is more than about 4.2 cm from it.

    Args:
        noise_std: Std of the Gaussian noise added to the six arm dimensions.
    """

    # Release point inside the Can's bin (x 0.10..0.295, y 0.28..0.525: robosuite PickPlace
    # bin2 quarter 3). Its centre (0.1975, 0.4025) is at the Panda's reach limit: the arm
    # stalls 4 cm short, so aim 4 cm in from it.
    BIN = np.array([0.16, 0.37])
    CARRY_Z = 1.02  # clears the bin walls with the can hanging below the fingers
    DROP_Z = 0.95  # can centre about 5 cm above the bin floor when released

    def _plan(self, obs: npt.NDArray[np.float64]) -> None:
        self.yaw = 0.0  # the can is round

    def _clean(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        can, eef = obs[OBJ_POS], obs[EEF_POS]
        phase, yaw = self.phase, self.yaw
        if phase == 0:  # hover above the can
            target = above(can, 0.08)
            if self.reached(obs, target, 0.01) or self._phase_steps > 60:
                self._next()
            return self.servo(obs, target, yaw, OPEN)
        if phase == 1:  # descend around it
            target = above(can, 0.0)
            if self.reached(obs, target, 0.008) or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, yaw, OPEN)
        if phase == 2:  # close
            if self._phase_steps >= 8:
                self._next()
            return self.servo(obs, eef, yaw, CLOSE)
        if phase == 3:  # straight up
            target = np.array([eef[0], eef[1], self.CARRY_Z])
            if self.reached(obs, target, 0.02) or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, yaw, CLOSE)
        if phase == 4:  # over the bin
            target = np.array([*self.BIN, self.CARRY_Z])
            if self.reached(obs, target, 0.02) or self._phase_steps > 80:
                self._next()
            return self.servo(obs, target, yaw, CLOSE)
        if phase == 5:  # lower
            target = np.array([*self.BIN, self.DROP_Z])
            if self.reached(obs, target, 0.015) or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, yaw, CLOSE)
        if phase == 6:  # release
            if self._phase_steps >= 6:
                self._next()
            return self.servo(obs, eef, yaw, OPEN)
        return self.servo(obs, [*self.BIN, self.CARRY_Z], yaw, OPEN)


class SquareExpert(WaypointExpert):
    """Square: grasp the nut's handle, carry it over the square peg, align, drop.

    Pushing the nut down the peg jams it (it tilts in the grasp), so the nut is aligned over
    the peg (centre within `ALIGN_TOL`, yaw a multiple of 90 degrees) and released to fall.

    Args:
        noise_std: Std of the Gaussian noise added to the six arm dimensions.
    """

    PEG = np.array([0.23, 0.1])  # peg1 (square), pegs_arena.xml
    GRASP_X = 0.06  # grasp point on the handle, nut frame (ring outer edge at 0.044)
    CARRY_Z = 1.0  # nut height when carried: its bottom 4 cm over the peg top (0.95)
    ALIGN_TOL = 0.0025  # nut centre to peg axis (m) before release
    YAW_TOL = np.deg2rad(3.0)
    # Aligned this many steps in a row before release: the arm still drifts when alignment
    # is first reached, and a nut dropped moving lands off-centre and jams.
    SETTLE_STEPS = 3
    STILL_TOL = 0.0005  # nut motion per step (m) that counts as still

    def _plan(self, obs: npt.NDArray[np.float64]) -> None:
        nut_yaw = yaw_of(obs[OBJ_QUAT])
        # Fingers close along the nut's y axis: eef yaw = nut yaw (mod 180 degrees).
        self.yaw = wrap(nut_yaw, np.pi)
        self.yaw_place = self.yaw
        self._settled = 0
        self._last_nut = obs[OBJ_POS][:2].copy()

    def _place_yaw(self, nut_yaw: float) -> float:
        """The eef yaw that squares the grasped nut with the peg, within the wrist's reach.

        Turning the eef by d turns the nut by d. Of the four square nut yaws, the one with
        the handle pointing away from the robot (+x) is left out: the eef would then sit
        5 cm beyond the peg, past the Panda's reach at carry height. The eef yaw stays
        within +-95 degrees (joint 7 runs out near -127); the smallest turn wins.
        """
        base = self.yaw - wrap(nut_yaw, np.pi / 2)
        cands = [base + k * np.pi / 2 for k in range(-4, 5)]
        ok = [
            c
            for c in cands
            if abs(c) <= np.deg2rad(95.0) and abs(wrap(nut_yaw + c - self.yaw)) > np.pi / 4
        ]
        return float(min(ok, key=lambda c: abs(c - self.yaw))) if ok else self.yaw

    def _grasp_point(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        r = quat_to_mat(obs[OBJ_QUAT])
        return obs[OBJ_POS] + r[:, 0] * self.GRASP_X

    def _clean(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        nut, eef, phase = obs[OBJ_POS], obs[EEF_POS], self.phase
        self._last_nut, last_nut = nut[:2].copy(), self._last_nut
        if phase == 0:  # hover above the handle
            target = above(self._grasp_point(obs), 0.06)
            if self.reached(obs, target, 0.008) or self._phase_steps > 60:
                self._next()
            return self.servo(obs, target, self.yaw, OPEN)
        if phase == 1:  # descend onto it
            target = above(self._grasp_point(obs), 0.005)
            if self.reached(obs, target, 0.005) or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, self.yaw, OPEN)
        if phase == 2:  # close, then pick the yaw that squares the nut with the peg
            if self._phase_steps >= 8:
                self.yaw_place = self._place_yaw(yaw_of(obs[OBJ_QUAT]))
                self._next()
            return self.servo(obs, eef, self.yaw, CLOSE)
        if phase == 3:  # up
            target = above(eef, self.CARRY_Z - nut[2])
            if abs(self.CARRY_Z - nut[2]) < 0.02 or self._phase_steps > 40:
                self._next()
            return self.servo(obs, target, self.yaw_place, CLOSE)
        # Move so that the nut (not the eef) sits on the peg axis.
        offset = np.array([*(self.PEG - nut[:2]), self.CARRY_Z - nut[2]])
        if phase == 4:  # over the peg, aligned and still
            aligned = np.linalg.norm(offset[:2]) < self.ALIGN_TOL
            squared = abs(wrap(yaw_of(obs[OBJ_QUAT]), np.pi / 2)) < self.YAW_TOL
            still = np.linalg.norm(nut[:2] - last_nut) < self.STILL_TOL
            self._settled = self._settled + 1 if aligned and squared and still else 0
            if self._settled >= self.SETTLE_STEPS or self._phase_steps > 120:
                self._next()
            return self.servo(obs, eef + offset, self.yaw_place, CLOSE)
        if phase == 5:  # let go, still holding the nut over the peg while the fingers open
            if self._phase_steps >= 10:
                self._next()
            return self.servo(obs, eef + offset * [1.0, 1.0, 0.0], self.yaw_place, OPEN)
        return self.servo(obs, above(eef, 0.05), self.yaw_place, OPEN)


EXPERTS: dict[str, type[WaypointExpert]] = {
    "lift": LiftExpert,
    "can": CanExpert,
    "square": SquareExpert,
}


def make_robosuite_expert(name: str, noise_std: float = 0.0) -> WaypointExpert:
    """The scripted expert of robosuite task `name`.

    Args:
        name: `lift`, `can` or `square`.
        noise_std: Std of the Gaussian noise on the six arm dimensions (gripper clean).

    Returns:
        A `LiftExpert`, `CanExpert` or `SquareExpert`.
    """
    if name not in EXPERTS:
        raise ValueError(f"name: expected one of {sorted(EXPERTS)}, got {name!r}")
    return EXPERTS[name](noise_std)
