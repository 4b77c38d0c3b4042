"""Scripted pick-and-place expert for LIBERO tasks (`dice_rl.envs.libero`).

One waypoint state machine, `PickPlaceExpert`, serves the pick-and-place tasks of two
suites (`make_libero_expert`, and `dice_rl.tasks.make_expert` for `libero/...` ids):

- `libero_object/0..9`: "pick up the <object> and place it in the basket" (object 0 of the
  observation is the object, object 1 the basket);
- `libero_spatial/0..9`: "pick up the black bowl <where> and place it on the plate"
  (object 0 is that bowl, object 1 the plate); the bowl is wider than the open gripper,
  so the fingers close on its wall (a rim grasp).

libero_goal and libero_10 (drawers, doors, knobs, two-object tasks) have no expert.

The expert reads the flat observation only (the offsets `dice_rl.envs.libero` documents):
the end-effector pose and every object's position and quaternion. What the observation
does not hold comes from tables measured in LIBERO's models: `SHAPES` (per object
category, the box that bounds its collision geoms in its own frame), `PLACES` (how high
the place object is, where to let go) and `FIXTURES` (the obstacles a suite's scene has
besides its objects: libero_spatial's cabinet and stove). Importing this module needs no
LIBERO (only numpy): it can drive a served env (`dice_rl.RemoteEnv`) from any venv.

Waypoints (`PickPlaceExpert.phase`):

0. above the grasp point (`HOVER_DZ` over it), open, turning to the grasp yaw; at least
   as high as the eef started until within `TRANSIT_XY` of it (the hand clears the
   cabinet and the neighbours on the way); on when within `HOVER_TOL` and `YAW_TOL`, so
   the gripper is turned *before* it descends;
1. straight down to the grasp point: the box centre, raised so that the fingertips stay
   `MIN_GRASP_HEIGHT` over the object's bottom and the hand's underside stays `TOP_GAP`
   over its top (the fingers reach 4 cm below the hand: a milk carton is held by its
   upper part); a bowl: on its wall, `RIM_DEPTH` below its top;
2. close (`CLOSE_STEPS`), the eef held where phase 1 ended;
3. up until the object's bottom is `CARRY_CLEARANCE` over the place object's top;
4. over the place object: the *object* (not the eef) centred over it;
5. down until the object's bottom is at the place's release height (`Place.release`; the
   hand's underside `HAND_CLEARANCE` over the place object's top: over the basket's rim)
   and the object within `PLACE_TOL` of the place's centre;
6. open (`RELEASE_STEPS`): a box grasped across its centre is kept midway between the
   opening fingers (neither drags it up), a bowl centred over the plate;
7. `RETREAT_DZ` straight up, and stay.

An object that leaves the fingers in phase 3 or 4 (it moves more than `SLIP_TOL` from
where the closed gripper held it) sends the expert back to phase 0 with a new grasp
plan, at most `MAX_ATTEMPTS` grasps per episode; in phase 5 (it tipped on touching down)
the expert lets go there. After the last attempt it stays where it is, open.

Grasp yaw (`PickPlaceExpert.yaw`, planned at each grasp from the object's pose): the
fingers close along the gripper's y axis. Of the gripper yaws in `YAW_STEP` steps over
[-90, 90) degrees, those where the object's width across the fingers (the shadow of its
rotated box on the closing axis) fits `MAX_GRASP_WIDTH` are kept (a bowl: every yaw, with
a grasp point on either side of it); each is scored by the clearance between the hand's
footprint (`HAND_HALF_LENGTH` along the closing axis, `HAND_HALF_WIDTH` across it, centred
on the grasp point) and every neighbour or fixture tall enough to reach the hand's
underside at the grasp height. The smallest turn with at least `CLEARANCE` wins (then the
grasp point nearer the robot), else the largest clearance. The Panda hand is 20 cm long
along the closing axis: at yaw 0 the flat cream cheese box (libero_object/1) cannot be
reached with a can beside it (the hand lands on the can 3 cm above the box), so the hand
turns 20 degrees away from the can first, the box still fitting between the fingers.
Neighbours are discs of `NEIGHBOR_RADIUS` (the place object: its own footprint), as tall
as twice their centre's height over the picked object's bottom, and at least
`NEIGHBOR_MIN_HEIGHT`.

Actions: OSC_POSE deltas (`dice_rl.envs.libero`): `clip(POS_GAIN * (target - eef_pos), -1,
1)` for the position, the axis-angle error to the gripper-down orientation at the grasp
yaw over the controller's 0.5 rad scale for the rotation (clipped), -1 / +1 for the
gripper. Noise: `N(0, noise_std)` on the six arm dimensions, then clipped to [-1, 1], from
a generator seeded by `reset(obs, seed=...)`; the gripper is never noisy (as
`dice_rl.experts.robosuite`, whose `WaypointExpert` this subclasses).

Measured (`reset(seed=i)` and the expert's `reset(obs, seed=i)` for init states i = 0, 1,
2 of every task, as the tests' `EXPERT_RUN` does; successes):

==============  ==================================  ======================================
suite           clean                               noise 0.3
==============  ==================================  ======================================
libero_object   30/30 (3/3 every task)              30/30 (3/3 every task)
libero_spatial  27/30 (3/3 every task but 4: 0/3)   23/30 (tasks 0, 5, 7, 8, 9: 3/3; 1, 2,
                                                    3, 6: 2/3; 4: 0/3)
==============  ==================================  ======================================

libero_spatial/4 fails: its bowl lies in the cabinet's open top drawer, half under the
cabinet's top, which `FIXTURES` does not model.

Example (needs LIBERO: run it in `.venv-libero`):

.. code-block:: python

    from dice_rl.envs.libero import make_libero_env
    from dice_rl.experts.libero import make_libero_expert

    env, expert = make_libero_env("libero_object/1"), make_libero_expert("libero_object/1")
    obs, _ = env.reset(seed=0)
    expert.reset(obs, seed=0)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        done = terminated or truncated
    assert info["success"]
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dice_rl.envs.libero import EEF_POS, EEF_QUAT, OBJECT_DIM, PROPRIO_DIM, TASKS
from dice_rl.envs.libero import parse_libero_task as _parse
from dice_rl.experts.robosuite import (
    CLOSE,
    OPEN,
    ROT_SCALE,
    WaypointExpert,
    above,
    down_at_yaw,
    quat_to_mat,
    rot_error,
    wrap,
)

__all__ = [
    "EXPERT_SUITES",
    "FIXTURES",
    "PLACES",
    "SHAPES",
    "Fixture",
    "PickPlaceExpert",
    "Place",
    "Shape",
    "grasp_yaw_candidates",
    "make_libero_expert",
    "task_objects",
]

EXPERT_SUITES = ("libero_object", "libero_spatial")
"""The suites with an expert (every task of each)."""


@dataclass(frozen=True)
class Shape:
    """An object's collision geoms bounded by a box in the object's frame (m).

    Attributes:
        lo: The box's lower corner, object frame.
        hi: Its upper corner.
        rim: Grasp a wall at this distance from the vertical axis through the box centre
            (bowls, wider than the open gripper); None: grasp the box across its centre.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    rim: float | None = None

    @property
    def centre(self) -> npt.NDArray[np.float64]:
        """The box centre, object frame."""
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2

    @property
    def half(self) -> npt.NDArray[np.float64]:
        """The box's half extents."""
        return (np.asarray(self.hi) - np.asarray(self.lo)) / 2


@dataclass(frozen=True)
class Place:
    """Where a place object takes the carried one.

    Attributes:
        top: Height of its top over its origin (m): the carried object's bottom clears it
            by `CARRY_CLEARANCE` while carried.
        release: Height of the carried object's bottom over the place object's origin
            when the gripper opens.
    """

    top: float
    release: float


@dataclass(frozen=True)
class Fixture:
    """A fixed obstacle the observation does not show (a cabinet, a stove): a box.

    Attributes:
        lo: Its footprint's lower xy corner, world frame (m).
        hi: The upper corner.
        top: Its height.
    """

    lo: tuple[float, float]
    hi: tuple[float, float]
    top: float


SHAPES: dict[str, Shape] = {
    # libero_object: the objects to pick (and their neighbours).
    "alphabet_soup": Shape((-0.031, -0.039, -0.035), (0.031, 0.038, 0.028)),
    "cream_cheese": Shape((-0.041, -0.021, -0.009), (0.041, 0.021, 0.009)),
    "salad_dressing": Shape((-0.027, -0.073, -0.018), (0.025, 0.073, 0.018)),
    "bbq_sauce": Shape((-0.023, -0.015, -0.055), (0.023, 0.015, 0.052)),
    "ketchup": Shape((-0.028, -0.072, -0.018), (0.029, 0.073, 0.019)),
    "tomato_sauce": Shape((-0.031, -0.039, -0.034), (0.031, 0.038, 0.028)),
    "butter": Shape((-0.038, -0.020, -0.009), (0.038, 0.020, 0.009)),
    "milk": Shape((-0.026, -0.070, -0.026), (0.027, 0.061, 0.026)),
    "chocolate_pudding": Shape((-0.041, -0.023, -0.013), (0.040, 0.023, 0.014)),
    "orange_juice": Shape((-0.027, -0.070, -0.026), (0.026, 0.061, 0.026)),
    "basket": Shape((-0.084, -0.079, 0.004), (0.085, 0.079, 0.146)),
    # libero_spatial.
    "akita_black_bowl": Shape((-0.054, -0.054, 0.002), (0.053, 0.053, 0.052), rim=0.047),
    "plate": Shape((-0.068, -0.068, -0.003), (0.070, 0.069, 0.016)),
}
"""LIBERO object category (the object name without its `_<n>`) -> its bounding box."""

PLACES: dict[str, Place] = {
    # Dropped from inside the rim (the basket's floor is 0.3 cm over its origin).
    "basket": Place(top=0.146, release=0.02),
    # Set down just over the plate's top.
    "plate": Place(top=0.016, release=0.02),
}
"""Place object category -> how objects are put there."""

FIXTURES: dict[str, tuple[Fixture, ...]] = {
    "libero_object": (),
    # The wooden cabinet and the flat stove, the same in every init state; their bounds
    # over the suite's ten scenes (task 4's open top drawer, out to y = -0.02, is left out:
    # its bowl lies inside it).
    "libero_spatial": (
        Fixture((-0.15, -0.435), (0.175, -0.13), 1.13),
        Fixture((-0.475, -0.245), (-0.165, -0.035), 0.955),
    ),
}
"""Suite -> its fixed obstacles (world frame)."""

POS_GAIN = 20.0
"""Position action per metre of error (saturating 5 cm away; the robosuite experts use 10:
twice that keeps the eef within about 1 cm of its waypoint at noise 0.3)."""
HOVER_DZ = 0.10
"""Height of the hover point over the grasp point (m)."""
MIN_GRASP_HEIGHT = 0.01
"""The grasp point is at least this far over the object's bottom (fingertips 1 cm below)."""
TOP_GAP = 0.003
"""A tall object is grasped with the hand's underside this far over its top (m): the
fingers reach 4 cm below the hand."""
RIM_DEPTH = 0.025
"""A rim grasp closes this far below the object's top."""
CLOSE_STEPS = 10
"""Steps with the gripper closing, the arm still (it closes a fifth of its range a step)."""
RELEASE_STEPS = 10
"""Steps with the gripper opening before the retreat."""
CARRY_CLEARANCE = 0.08
"""The carried object's bottom clears the place object's top by this much (m)."""
HAND_CLEARANCE = 0.01
"""At the release the hand's underside is at least this far over the place object's top."""
RETREAT_DZ = 0.10
"""The gripper rises this far after the release."""
SLIP_TOL = 0.04
"""A held object further than this from where it was grasped (relative to the eef) is lost."""
MAX_ATTEMPTS = 3
"""Grasps per episode."""

TRANSIT_XY = 0.03
"""Further than this (m) from above the grasp point, phase 0 keeps the eef at least as high
as it started (the 20 cm hand clears the cabinets and the neighbours)."""
PLACE_TOL = 0.01
"""xy error (m) of the object over the place object at which phases 4 and 5 may end."""
HOVER_TOL = 0.015
"""Position error (m) at which phase 0 may end, and xy error at which phase 1 may."""
YAW_TOL = np.deg2rad(8.0)
"""Yaw error at which phase 0 may end."""
GRASP_TOL = 0.005
"""Phase 1 ends with the eef this close over the grasp height (or below it)."""
YAW_STEP = float(np.deg2rad(5.0))
"""Spacing of the candidate grasp yaws."""
MAX_GRASP_WIDTH = 0.07
"""Widest object shadow across the fingers (the open Panda's pads are 7.6 cm apart)."""
HAND_HALF_LENGTH = 0.105
"""The Panda hand's half length along the closing axis (m)."""
HAND_HALF_WIDTH = 0.035
"""Its half width across it."""
HAND_BOTTOM = 0.03
"""Height of the hand's underside over the eef (grip site) (m)."""
CLEARANCE = 0.02
"""Clearance from the hand's footprint that counts as enough (m)."""
NEIGHBOR_RADIUS = 0.04
"""Footprint radius of a neighbour of unknown size (m)."""
NEIGHBOR_MIN_HEIGHT = 0.05
"""Least height assumed for a neighbour (bowls and ramekins have their origin at their
bottom; a flat box next to a flat box counts as 5 cm tall: a needless turn at worst)."""

_PICK_OBJECT = re.compile(r"^pick_up_the_(.+)_and_place_it_in_the_basket$")


def _obj(
    obs: npt.NDArray[np.float64], k: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Object k's position and rotation matrix."""
    start = PROPRIO_DIM + OBJECT_DIM * k
    return obs[start : start + 3], quat_to_mat(obs[start + 3 : start + 7])


def task_objects(name: str) -> tuple[str, str]:
    """The categories (`SHAPES` keys) of the object to pick and of the place object.

    Args:
        name: `<suite>/<task>` of a suite in `EXPERT_SUITES`.

    Raises:
        ValueError: Unknown task, or a suite without an expert.

    Example:
        >>> task_objects("libero_object/1"), task_objects("libero_spatial/3")
        (('cream_cheese', 'basket'), ('akita_black_bowl', 'plate'))
    """
    suite, index = _parse(name)
    if suite == "libero_object":
        match = _PICK_OBJECT.match(TASKS[suite][index])
        assert match is not None  # every libero_object task has that form
        return match.group(1), "basket"
    if suite == "libero_spatial":
        return "akita_black_bowl", "plate"
    raise ValueError(f"name: no scripted expert for {suite} (experts: {list(EXPERT_SUITES)})")


def _closing_axis(yaw: float) -> npt.NDArray[np.float64]:
    """The world xy direction the fingers close along at gripper yaw `yaw`."""
    return np.array([np.sin(yaw), -np.cos(yaw)])  # the y column of `down_at_yaw(yaw)`


def grasp_yaw_candidates(
    shape: Shape, rot: npt.NDArray[np.float64], centre: npt.NDArray[np.float64]
) -> list[tuple[float, npt.NDArray[np.float64]]]:
    """The feasible `(gripper yaw, grasp point)` pairs of an object.

    Args:
        shape: The object's shape.
        rot: Its rotation matrix (world from object).
        centre: Its box centre, world frame.

    Returns:
        Yaws in `YAW_STEP` steps over [-90, 90) degrees whose width across the fingers
        fits `MAX_GRASP_WIDTH`, each with its grasp point (the centre at the grasp
        height); a rim grasp gives two points per yaw, one on each side of the object.
    """
    half, out = shape.half, []
    # Its height, and its extents along the world axes (the shadow of the rotated box).
    extent = np.abs(rot) @ half
    bottom, top = centre[2] - extent[2], centre[2] + extent[2]
    steps = round(np.pi / 2 / YAW_STEP)
    for yaw in (k * YAW_STEP for k in range(-steps, steps)):  # 0 exactly among them
        c = _closing_axis(yaw)
        if shape.rim is not None:
            z = top - RIM_DEPTH
            for side in (1.0, -1.0):
                point = np.array([*(centre[:2] + side * shape.rim * c), z])
                out.append((yaw, point))
            continue
        width = 2 * float(np.abs(np.array([*c, 0.0]) @ rot) @ half)
        if width <= MAX_GRASP_WIDTH:
            # The centre; over the fingertips' reach of the bottom; the hand over the top.
            z = max(float(centre[2]), bottom + MIN_GRASP_HEIGHT, top - HAND_BOTTOM + TOP_GAP)
            out.append((yaw, np.array([centre[0], centre[1], z])))
    return out


def _footprint_box_distance(
    point: npt.NDArray[np.float64], axis: npt.NDArray[np.float64], fixture: Fixture
) -> float:
    """Distance from the hand's footprint at `point` along `axis` to a fixture's footprint.

    Sampled: the footprint's points on a grid of 2.1 x 1.75 cm (fine for boxes of 10 cm
    and more).
    """
    across = np.array([-axis[1], axis[0]])
    a = np.linspace(-HAND_HALF_LENGTH, HAND_HALF_LENGTH, 11)
    b = np.linspace(-HAND_HALF_WIDTH, HAND_HALF_WIDTH, 5)
    pts = point[:2] + a[:, None, None] * axis + b[None, :, None] * across
    lo, hi = np.asarray(fixture.lo), np.asarray(fixture.hi)
    gap = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return float(np.sqrt((gap**2).sum(-1)).min())


def _footprint_distance(
    point: npt.NDArray[np.float64], axis: npt.NDArray[np.float64], q: npt.NDArray[np.float64]
) -> float:
    """Distance from xy point `q` to the hand's footprint at `point` along `axis`."""
    d = q - point[:2]
    along = max(abs(float(d @ axis)) - HAND_HALF_LENGTH, 0.0)
    across = max(abs(float(d @ np.array([-axis[1], axis[0]]))) - HAND_HALF_WIDTH, 0.0)
    return float(np.hypot(along, across))


class PickPlaceExpert(WaypointExpert):
    """Pick object 0, put it in / on object 1 (see the module docstring).

    Args:
        pick: Category (`SHAPES` key) of the object to pick, object 0 of the observation.
        place: Category of the place object (a `PLACES` key), object 1.
        noise_std: Std of the Gaussian noise added to the six arm dimensions.
        fixtures: Fixed obstacles of the scene (`FIXTURES`).

    Attributes:
        phase: The current waypoint phase (0-7).
        attempts: Grasps started this episode.
        yaw: The grasp yaw of the current attempt (rad).
    """

    def __init__(
        self, pick: str, place: str, noise_std: float = 0.0, fixtures: Sequence[Fixture] = ()
    ) -> None:
        super().__init__(noise_std)
        if pick not in SHAPES:
            raise ValueError(f"pick: expected one of {sorted(SHAPES)}, got {pick!r}")
        if place not in PLACES:
            raise ValueError(f"place: expected one of {sorted(PLACES)}, got {place!r}")
        self.pick, self.place = pick, place
        self.shape, self.place_shape, self.place_spec = SHAPES[pick], SHAPES[place], PLACES[place]
        self.fixtures = tuple(fixtures)
        self.attempts, self.yaw = 0, 0.0
        self._grasp_offset = np.zeros(2)
        self._grasp_z = 0.0
        self._hold_at = np.zeros(3)
        self._held = np.zeros(3)  # object centre - eef when the fingers closed
        self._carry_z = self._transit_z = 0.0

    # -- geometry from the observation --------------------------------------------------

    def _centre(self, obs: npt.NDArray[np.float64]) -> tuple[np.ndarray, np.ndarray]:
        """Object 0's box centre (world) and rotation."""
        pos, rot = _obj(obs, 0)
        return pos + rot @ self.shape.centre, rot

    def _bottom(self, obs: npt.NDArray[np.float64]) -> float:
        """Height of object 0's lowest box corner."""
        centre, rot = self._centre(obs)
        return float(centre[2] - (np.abs(rot) @ self.shape.half)[2])

    def _neighbors(
        self, obs: npt.NDArray[np.float64], floor: float
    ) -> list[tuple[np.ndarray, float, float]]:
        """`(xy, radius, top)` of every other object.

        The objects are the whole 7-value blocks after the proprio: the articulated joints
        that follow them are fewer than 7 in these suites (none in libero_object, 4 in
        libero_spatial).
        """
        n = (obs.shape[0] - PROPRIO_DIM) // OBJECT_DIM
        out = []
        for k in range(1, n):
            pos, rot = _obj(obs, k)
            if k == 1:  # the place object: its own footprint and height
                half = np.abs(rot) @ self.place_shape.half
                centre = pos + rot @ self.place_shape.centre
                out.append((centre[:2], float(np.hypot(half[0], half[1])), centre[2] + half[2]))
                continue
            height = max(2 * (float(pos[2]) - floor), NEIGHBOR_MIN_HEIGHT)
            out.append((pos[:2], NEIGHBOR_RADIUS, floor + height))
        return out

    def _plan_grasp(self, obs: npt.NDArray[np.float64]) -> None:
        """Picks the grasp yaw and point for the current object pose (module docstring)."""
        centre, rot = self._centre(obs)
        floor = self._bottom(obs)
        neighbors = self._neighbors(obs, floor)
        best: tuple[tuple[float, float, float], float, np.ndarray] | None = None
        for yaw, point in grasp_yaw_candidates(self.shape, rot, centre):
            axis, hand = _closing_axis(yaw), point[2] + HAND_BOTTOM
            gaps = [
                _footprint_distance(point, axis, xy) - radius
                for xy, radius, top in neighbors
                if top > hand
            ]
            gaps += [_footprint_box_distance(point, axis, f) for f in self.fixtures if f.top > hand]
            clear = min(gaps, default=np.inf)
            # Enough clearance, then the smallest turn, then the side nearer the robot
            # (at -x: the far side of a bowl can be out of reach).
            key = (-min(clear, CLEARANCE), round(abs(yaw), 6), float(point[0]))
            if best is None or key < best[0]:
                best = (key, yaw, point)
        point = centre if best is None else best[2]  # none fits: the centre at yaw 0
        self.yaw = 0.0 if best is None else best[1]
        self._grasp_offset = (point - centre)[:2]
        self._grasp_z = float(point[2])

    # -- the state machine ---------------------------------------------------------------

    def _plan(self, obs: npt.NDArray[np.float64]) -> None:
        self.attempts = 1
        self._transit_z = float(obs[EEF_POS][2])
        self._plan_grasp(obs)

    def _restart(self, obs: npt.NDArray[np.float64]) -> None:
        """Lost the object: plan a new grasp from its pose now (after the last: give up)."""
        if self.attempts < MAX_ATTEMPTS:
            self.attempts += 1
            self._plan_grasp(obs)
            self.phase, self._phase_steps = 0, 0

    def _slipped(self, obs: npt.NDArray[np.float64]) -> bool:
        centre, _ = self._centre(obs)
        return bool(np.linalg.norm(centre - obs[EEF_POS] - self._held) > SLIP_TOL)

    @staticmethod
    def servo(
        obs: npt.NDArray[np.float64], target: npt.ArrayLike, yaw: float, gripper: float
    ) -> npt.NDArray[np.float64]:
        """The clean action driving the eef to `target` at gripper-down `yaw`.

        (`WaypointExpert.servo` over `dice_rl.envs.libero`'s eef slices.)
        """
        pos = np.clip(POS_GAIN * (np.asarray(target) - obs[EEF_POS]), -1.0, 1.0)
        err = rot_error(down_at_yaw(yaw), quat_to_mat(obs[EEF_QUAT]))
        rot = np.clip(err / ROT_SCALE, -1.0, 1.0)
        return np.array([*pos, *rot, gripper])

    def _grasp_point(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The planned grasp point on the object where it is now."""
        centre, _ = self._centre(obs)
        return np.array([*(centre[:2] + self._grasp_offset), self._grasp_z])

    def _yaw_error(self, obs: npt.NDArray[np.float64]) -> float:
        r = quat_to_mat(obs[EEF_QUAT])
        return abs(wrap(float(np.arctan2(r[1, 0], r[0, 0])) - self.yaw))

    def _clean(self, obs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        eef, phase, yaw = obs[EEF_POS], self.phase, self.yaw
        place_pos, place_rot = _obj(obs, 1)
        place_xy = (place_pos + place_rot @ self.place_shape.centre)[:2]
        if phase == 0:  # above the grasp point, turning to the grasp yaw
            target = self._grasp_point(obs) + np.array([0.0, 0.0, HOVER_DZ])
            if np.linalg.norm(target[:2] - eef[:2]) > TRANSIT_XY:  # high until above it
                target[2] = max(target[2], self._transit_z)
            there = self.reached(obs, target, HOVER_TOL) and self._yaw_error(obs) < YAW_TOL
            if there or self._phase_steps > 60:
                self._next()
            return self.servo(obs, target, yaw, OPEN)
        if phase == 1:  # straight down to it
            target = self._grasp_point(obs)
            err = target - eef
            down = err[2] > -GRASP_TOL and np.linalg.norm(err[:2]) < HOVER_TOL
            if down or self._phase_steps > 40:
                self._hold_at = target  # held still from here (noise would walk the eef)
                self._next()
            return self.servo(obs, target, yaw, OPEN)
        if phase == 2:  # close in place
            if self._phase_steps >= CLOSE_STEPS:
                centre, _ = self._centre(obs)
                self._held = centre - eef
                # Carry height: the object's bottom over the place object's top.
                lift = place_pos[2] + self.place_spec.top + CARRY_CLEARANCE - self._bottom(obs)
                self._carry_z = float(eef[2] + max(lift, 0.05))
                self._hold_at = np.array([eef[0], eef[1], self._carry_z])
                self._next()
            return self.servo(obs, self._hold_at, yaw, CLOSE)
        if phase in (3, 4) and self._slipped(obs):  # dropped on the way: grasp again
            self._restart(obs)
            return self.servo(obs, eef, yaw, OPEN)
        if phase == 5 and self._slipped(obs):  # it tipped on touching down: let go here
            self._hold_at = eef.copy()
            self._next()
            return self.servo(obs, eef, yaw, OPEN)
        centre, _ = self._centre(obs)
        if phase == 3:  # straight up
            if eef[2] > self._carry_z - 0.02 or self._phase_steps > 60:
                self._next()
            return self.servo(obs, self._hold_at, yaw, CLOSE)
        if phase == 4:  # the object over the place object
            offset = np.array([*(place_xy - centre[:2]), self._carry_z - eef[2]])
            if np.linalg.norm(offset[:2]) < PLACE_TOL or self._phase_steps > 80:
                self._next()
            return self.servo(obs, eef + offset, yaw, CLOSE)
        if phase == 5:  # down to the release height
            # The object's bottom at the release height, the hand's underside over the
            # place object's top.
            dz = place_pos[2] + self.place_spec.release - self._bottom(obs)
            top = place_pos[2] + self.place_spec.top + HAND_CLEARANCE
            dz = max(dz, top - (eef[2] + HAND_BOTTOM))
            offset = np.array([*(place_xy - centre[:2]), dz])
            there = abs(offset[2]) < 0.01 and np.linalg.norm(offset[:2]) < PLACE_TOL
            if there or self._phase_steps > 40:
                self._hold_at = eef + offset
                self._next()
            return self.servo(obs, eef + offset, yaw, CLOSE)
        if phase == 6:
            # A box grasped across its centre stays midway between the opening fingers, so
            # that neither drags it up; fingers around a wall (a rim grasp) keep the object
            # centred over the place object until it is let go.
            target = self._hold_at + np.array([*(place_xy - centre[:2]), 0.0])
            if self.shape.rim is None:
                axis = np.array([*_closing_axis(yaw), 0.0])
                grasped = np.array([*centre[:2], self._hold_at[2]])
                target = self._hold_at + axis * float(axis @ (grasped - self._hold_at))
            if self._phase_steps >= RELEASE_STEPS:
                self._hold_at = above(target, RETREAT_DZ)
                self._next()
            return self.servo(obs, target, yaw, OPEN)
        return self.servo(obs, self._hold_at, yaw, OPEN)  # up, and stay


def make_libero_expert(name: str, noise_std: float = 0.0) -> PickPlaceExpert:
    """The scripted expert of LIBERO task `name` (`<suite>/<task>`, index or task name).

    Args:
        name: A task of `libero_object` or `libero_spatial`, e.g. `libero_object/1`.
        noise_std: Std of the Gaussian noise on the six arm dimensions (gripper clean).

    Raises:
        ValueError: Unknown task, or a suite without an expert.

    Example:
        >>> make_libero_expert("libero_object/1", 0.3).pick
        'cream_cheese'
    """
    pick, place = task_objects(name)
    return PickPlaceExpert(pick, place, noise_std, FIXTURES[_parse(name)[0]])
