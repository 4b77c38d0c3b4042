"""Driving Gymnasium envs with an `Agent`: each env executes whole action chunks.

`VectorRunner` drives a `gymnasium.vector.VectorEnv`: every env keeps a queue of the rest of
its current chunk; before each vector step one act call refills the envs whose queue is
empty, on their current real observations. An env's episode ends on termination,
truncation or success (`info["success"]` or `info["is_success"]`, `dice_rl.success`); its
queue is then dropped, so every episode starts with index 0 of a chunk chosen on its first
observation. Every real transition is pushed (the action as executed, clipped to the action
space), and finished episodes are reported like Gymnasium's `RecordEpisodeStatistics`.
For an agent with cameras (`Agent.cameras`) its envs have a `Dict` observation space: the
camera keys' uint8 images go with the act calls and pushes (`images`, `final_images`) and
one flat key (e.g. `proprio`) is the agent's `obs`.
`EnvRunner` does the same for one plain `gymnasium.Env`. `StepPolicy` is for a loop of
your own: one action per call from the same chunks, the executed steps recorded and pushed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.vector import AutoresetMode, VectorEnv

from dice_rl.client import ActMode, ActResult, Agent, PushResult, Transition, _step_field
from dice_rl.success import is_success, step_success

__all__ = ["EnvRunner", "StepPolicy", "VectorRunner"]

Array = npt.NDArray[Any]


@dataclass
class _Rows:
    """Steps collected during one chunk, pushed in one call (time order per env)."""

    env_ids: list[Array] = field(default_factory=list)
    obs: list[Array] = field(default_factory=list)
    actions: list[Array] = field(default_factory=list)
    rewards: list[Array] = field(default_factory=list)
    terminated: list[Array] = field(default_factory=list)
    truncated: list[Array] = field(default_factory=list)
    next_obs: list[Array] = field(default_factory=list)
    # Camera -> its images of `obs` / `next_obs` (agents with cameras; else empty).
    images: dict[str, list[Array]] = field(default_factory=dict)
    next_images: dict[str, list[Array]] = field(default_factory=dict)

    def add(
        self,
        mask: npt.ArrayLike,
        *,
        images: Mapping[str, Array] | None = None,
        next_images: Mapping[str, Array] | None = None,
        **cols: npt.ArrayLike,
    ) -> None:
        keep = np.asarray(mask, dtype=bool)
        for name, col in cols.items():
            getattr(self, name).append(np.asarray(col)[keep])
        for name, frames in (("images", images), ("next_images", next_images)):
            for cam, a in (frames or {}).items():
                getattr(self, name).setdefault(cam, []).append(np.asarray(a)[keep])

    def __len__(self) -> int:
        return sum(len(e) for e in self.env_ids)

    def columns(self) -> dict[str, Any]:
        """Every column concatenated, keyed by `Agent.push`'s argument names.

        With images: `images`, and `final_images` (the `next_images` of the rows that end
        an episode, in order) when some row does.
        """
        out: dict[str, Any] = {c: np.concatenate(getattr(self, c)) for c in _COLUMNS}
        if self.images:
            out["images"] = {cam: np.concatenate(v) for cam, v in self.images.items()}
        ends = np.asarray(out["terminated"], bool) | np.asarray(out["truncated"], bool)
        if self.next_images and ends.any():
            out["final_images"] = {
                cam: np.concatenate(v)[ends] for cam, v in self.next_images.items()
            }
        return out

    def push(self, agent: Agent) -> int:
        n = len(self)
        if n:
            # By keyword: the column names are `Agent.push`'s argument names.
            agent.push(**self.columns())
        return n


_COLUMNS = ("env_ids", "obs", "actions", "rewards", "terminated", "truncated", "next_obs")


def _act_seed(act_seed: int | None, act_calls: int) -> int | None:
    """The seed of act call `act_calls` (counted from 0): `act_seed + act_calls`, or None."""
    return None if act_seed is None else act_seed + act_calls


def _bounds(space: gym.Space[Any]) -> tuple[Array, Array] | None:
    """The float32 `(low, high)` of a `Box` action space (None for any other space)."""
    if not isinstance(space, gym.spaces.Box):
        return None
    return space.low.astype(np.float32), space.high.astype(np.float32)


def _check_space(what: str, space: gym.Space[Any], dim: int, key: str) -> None:
    """Raises ValueError unless `space` is flat with `dim` entries (the agent's `key`)."""
    if space.shape != (dim,):
        hint = (
            f"create the agent with -s {key}={space.shape[0]}"
            if space.shape is not None and len(space.shape) == 1
            else "flatten it to one dimension first"
        )
        raise ValueError(
            f"{what} space shape: expected ({dim},) (the agent's {key}), got {space.shape}: {hint}"
        )


def _check_spaces(obs_space: gym.Space[Any], act_space: gym.Space[Any], agent: Agent) -> None:
    """Raises ValueError unless the env's flat spaces match the agent's dims."""
    _check_space("observation", obs_space, agent.obs_dim, "task.obs_dim")
    _check_space("action", act_space, agent.act_dim, "task.act_dim")


def pixel_obs_key(space: gym.spaces.Dict, agent: Agent, obs_key: str | None) -> str:
    """The key of a `Dict` observation space that is the agent's flat `obs`.

    Raises ValueError unless every camera of the agent is a uint8 `Box` key of its image
    shape and the obs key (`obs_key`, or the one key that is not a camera) is flat with
    `obs_dim` entries.
    """
    cameras, keys = agent.cameras, list(space.spaces)
    if not cameras:
        raise ValueError(
            f"observation space: a Dict {keys}, but the agent has no vision.cameras: create "
            "it with -s vision.cameras=[...] naming the image keys, or flatten the space"
        )
    for cam, shape in cameras.items():
        sub = space.spaces.get(cam)
        if sub is None:
            raise ValueError(
                f"observation space: no key {cam!r} (the agent's cameras are {list(cameras)}); "
                f"the Dict has {keys}"
            )
        if not isinstance(sub, gym.spaces.Box) or sub.dtype != np.uint8 or sub.shape != shape:
            raise ValueError(
                f"observation space[{cam!r}]: expected a uint8 Box of shape {shape} (the "
                f"agent's image_specs), got {sub}"
            )
    rest = [k for k in keys if k not in cameras]
    if obs_key is None:
        if len(rest) != 1:
            raise ValueError(
                f"observation space: expected one key besides the cameras {list(cameras)} "
                f"(the agent's obs), got {rest}: pass obs_key"
            )
        obs_key = rest[0]
    elif obs_key not in rest:
        raise ValueError(f"obs_key: {obs_key!r} is not a non-camera key of the Dict {keys}")
    _check_space(f"observation[{obs_key!r}]", space.spaces[obs_key], agent.obs_dim, "task.obs_dim")
    return obs_key


def observation_layout(
    space: gym.Space[Any], agent: Agent, obs_key: str | None
) -> tuple[str | None, tuple[str, ...]]:
    """`(obs_key, cameras)` of an env observation space for `agent`.

    A `Dict` space (pixel envs): its flat key and the agent's cameras, checked by
    `pixel_obs_key`. A flat space: `(None, ())`.

    Raises:
        ValueError: A flat space with `obs_key` given, or for an agent with cameras; or a
            `Dict` space that does not fit the agent (`pixel_obs_key`).
    """
    if isinstance(space, gym.spaces.Dict):
        return pixel_obs_key(space, agent, obs_key), tuple(agent.cameras)
    if obs_key is not None:
        raise ValueError(
            f"obs_key: {obs_key!r} names a key of a Dict observation space; the env's is {space}"
        )
    cameras = getattr(agent, "cameras", {})  # stand-ins for an Agent may lack it
    if cameras:
        raise ValueError(
            f"observation space: {space}, but the agent has cameras {list(cameras)}: its "
            "envs need a Dict observation space with a uint8 image per camera and the flat "
            "obs (e.g. robosuite obs='pixels')"
        )
    return None, ()


class VectorRunner:
    """Runs a `VectorEnv` with an `Agent`; each env executes its chunks from index 0.

    Each env has a queue of the actions left of its current chunk. A round is one vector
    step: when some queues are empty, ONE act call is made on exactly those envs' current
    observations (the act's obs has only their rows, in env order) and refills their queues
    with the fresh chunks; then every env executes the next action of its queue (clipped to
    `single_action_space` with `clip_actions`). When an env's episode ends (termination,
    truncation, or success with `end_on_success`) its queue is dropped, so its next episode
    starts with index 0 of a fresh chunk chosen on that episode's first observation. Queues
    therefore drift out of phase across envs; `step()` runs `horizon` rounds whatever the
    phases. Act call j (counted over the runner's life, `act_calls`) uses seed
    `act_seed + j`.

    Every real step is pushed with the executed action, its true `next_obs` (`final_obs`
    in SAME_STEP mode) and `terminated` (env termination or success) / `truncated` (time
    limit, not a success) flags. An env whose episode ended is reset at once: by the
    vector env itself in SAME_STEP mode, with `reset_mask` in NEXT_STEP mode (so its
    autoreset pseudo-step never runs) and DISABLED mode, and with `reset_mask` in every
    mode when a success ended an episode the env itself did not end. So every act is made
    on a real observation and every executed step is a real one, pushed.

    Pixel envs: for an agent with cameras (`Agent.cameras`) the env's observation space is
    a `gymnasium.spaces.Dict` holding a uint8 [H, W, C] `Box` per camera name and a flat
    [obs_dim] key (`obs_key`; e.g. the robosuite adapter's `proprio` with `obs="pixels"`).
    That key is the `obs` of every act and push, the cameras' images go with them
    (`images`, and the pushes' `final_images`: those of the final observation of each
    step that ends an episode, taken as its `next_obs` is), and `reset`, `step` and
    `infos["final_obs"]` give Dict observations of those keys.

    Args:
        envs: The vector env (`Box` observation [obs_dim] and action [act_dim] spaces; a
            `Dict` observation space for an agent with cameras, see above).
        agent: The agent to act with and push to.
        mode: Act mode (None: the agent's rollout default).
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        act_seed: When set, act call j uses seed `act_seed + j` (reproducible actions).
        push: Push the transitions (False for evaluation).
        end_on_success: End an env's episode at its success step.
        env_id_offset: Env ids pushed are `env_id_offset + i` (keep runners sharing an
            agent apart).
        clip_actions: Clip every executed (and pushed) action to the bounds of
            `single_action_space` (a `Box`).
        obs_key: Pixel envs: the `Dict` key that is the agent's `obs` (None: the one key
            that is not a camera).

    Example:
        >>> import gymnasium as gym, dice_rl
        >>> envs = gym.vector.SyncVectorEnv(                           # doctest: +SKIP
        ...     [lambda: dice_rl.RemoteEnv(addr) for _ in range(4)])
        >>> runner = VectorRunner(envs, agent)                         # doctest: +SKIP
        >>> obs, info = runner.reset(seed=0)                           # doctest: +SKIP
        >>> obs, rewards, terminations, truncations, infos = runner.step()  # doctest: +SKIP
        >>> infos["_episode"].shape                                    # doctest: +SKIP
        (4,)
    """

    def __init__(
        self,
        envs: VectorEnv[Any, Any, Any],
        agent: Agent,
        *,
        mode: ActMode | None = None,
        k: int | None = None,
        act_seed: int | None = None,
        push: bool = True,
        end_on_success: bool = True,
        env_id_offset: int = 0,
        clip_actions: bool = True,
        obs_key: str | None = None,
    ) -> None:
        self.envs, self.agent = envs, agent
        self.num_envs = envs.num_envs
        self.single_observation_space = envs.single_observation_space
        self.single_action_space = envs.single_action_space
        self.autoreset_mode = AutoresetMode(
            envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        self.horizon = agent.horizon
        self.obs_key: str | None = obs_key
        """Pixel envs: the `Dict` key sent as `obs` (None for a flat observation space)."""
        self.cameras: tuple[str, ...] = ()
        """Pixel envs: the `Dict` keys sent as `images` (the agent's cameras, in order)."""
        self._check_env_spaces()
        self.mode, self.k, self.act_seed = mode, k, act_seed
        self.push_transitions, self.end_on_success = push, end_on_success
        self._bounds = _bounds(self.single_action_space) if clip_actions else None
        self.env_ids = np.arange(env_id_offset, env_id_offset + self.num_envs, dtype=np.int64)
        self.env_steps = 0
        """Real env steps executed (all pushed with `push`)."""
        self.pushed_steps = 0
        """Steps pushed to the agent."""
        self.act_calls = 0
        """Act calls made."""
        self.episodes: list[dict[str, Any]] = []
        """Every finished episode: `env`, `r` (return), `l` (length), `t` (seconds),
        `success`, `start_env_steps` (`env_steps` when it began)."""
        self._obs: Array | None = None
        self._images: dict[str, Array] = {}  # camera -> uint8 [num_envs, H, W, C]
        # Per env: its current chunk and how many of its actions are left (0: act).
        self._chunks = np.zeros((self.num_envs, self.horizon, agent.act_dim), np.float32)
        self._left = np.zeros(self.num_envs, dtype=np.int64)
        self._closed = False
        self._reset_stats(np.ones(self.num_envs, dtype=bool))

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        """Resets every env (Gymnasium `VectorEnv.reset`) and drops every queued action.

        Episodes in progress are dropped from the statistics (their pushed steps stay staged
        on the server).
        """
        obs, info = self.envs.reset(seed=seed, options=options)  # type: ignore[arg-type]
        self._obs, self._images = self._split(obs)
        self._left[:] = 0
        self._reset_stats(np.ones(self.num_envs, dtype=bool))
        return self._join(np.array(self._obs), self._images), info

    def step(self) -> tuple[Array, Array, Array, Array, dict[str, Any]]:
        """Runs `horizon` rounds: acts for the envs whose queue is empty, steps every env.

        Every env executes exactly `horizon` env steps per call; where queues are out of
        phase, an env may finish a chunk chosen in an earlier call and start a new one.

        Returns:
            `(obs, rewards, terminations, truncations, infos)`: `obs` is each env's current
            observation (the next episode's first one where an episode ended); `rewards`
            sums each env's rewards over the `horizon` env steps of this call that belong to
            the episode running at its start; terminations / truncations say whether and
            how that episode ended in this call (later episodes started and ended in the
            same call are only in `episodes`); `infos["episode"]` has `r`, `l`, `t`,
            `success` arrays of that episode with the `_episode` mask, and
            `infos["final_obs"]` (mask `_final_obs`) its last observation. `infos["q"]`
            (mask `_q`) is the Q of the chunk each env got from an act call in this call
            (its last one when it got several). Pixel envs: `obs` and `final_obs` are
            Dicts of the obs key and the cameras (batched, like the vector env's).
        """
        if self._obs is None:
            raise RuntimeError("VectorRunner.step() before reset(): call reset(seed=...) first")
        n, rows_of_env = self.num_envs, np.arange(self.num_envs)
        rewards = np.zeros(n, dtype=np.float64)
        terms, truncs, ended = (np.zeros(n, dtype=bool) for _ in range(3))
        final_obs = np.zeros_like(self._obs)
        final_images = {cam: np.zeros_like(a) for cam, a in self._images.items()}
        ep = {
            "r": np.zeros(n),
            "l": np.zeros(n, dtype=np.int64),
            "t": np.zeros(n),
            "success": np.zeros(n, dtype=bool),
        }
        q, got_chunk = np.zeros(n), np.zeros(n, dtype=bool)
        rows, everyone = _Rows(), np.ones(n, dtype=bool)
        for _ in range(self.horizon):
            need = self._left == 0
            if need.any():
                result = self._act(self._obs[need], {c: a[need] for c, a in self._images.items()})
                self._chunks[need] = np.asarray(result.chunks, dtype=np.float32)
                self._left[need] = self.horizon
                q[need], got_chunk[need] = np.asarray(result.q), True
            actions = self._chunks[rows_of_env, self.horizon - self._left]
            self._left -= 1
            if self._bounds is not None:
                actions = np.clip(actions, *self._bounds).astype(np.float32)
            obs, rew, term, trunc, infos = self.envs.step(actions)
            obs, images = self._split(obs)
            rew = np.asarray(rew, dtype=np.float64)
            env_done = np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool)
            success = self._success(infos, env_done)
            done_term = np.asarray(term, dtype=bool) | (success & self.end_on_success)
            done_trunc = np.asarray(trunc, dtype=bool) & ~done_term
            done = done_term | done_trunc
            next_obs = np.array(obs)
            next_images = {cam: np.array(a) for cam, a in images.items()}
            if self.autoreset_mode == AutoresetMode.SAME_STEP and env_done.any():
                fin = np.asarray(infos.get("_final_obs", np.zeros(n, bool)), bool) & env_done
                for i in np.flatnonzero(fin):
                    final = infos["final_obs"][i]
                    if self.obs_key is None:
                        next_obs[i] = np.asarray(final, dtype=np.float32)
                    else:
                        next_obs[i] = np.asarray(final[self.obs_key], dtype=np.float32)
                        for cam, frames in next_images.items():
                            frames[i] = final[cam]
            rows.add(
                everyone, env_ids=self.env_ids, obs=self._obs, actions=actions,
                rewards=rew.astype(np.float32), terminated=done_term, truncated=done_trunc,
                next_obs=next_obs, images=self._images, next_images=next_images,
            )  # fmt: skip
            self.env_steps += n
            self._ep_return += rew
            self._ep_length += 1
            self._ep_success |= success
            rewards[~ended] += rew[~ended]
            for i in np.flatnonzero(done):
                record = self._finish(int(i))
                if not ended[i]:
                    ended[i], terms[i], truncs[i] = True, done_term[i], done_trunc[i]
                    final_obs[i] = next_obs[i]
                    for cam, frames in final_images.items():
                        frames[i] = next_images[cam][i]
                    for key in ep:
                        ep[key][i] = record[key]
            self._obs, self._images = obs, images
            self._left[done] = 0  # the next episode starts with a fresh chunk
            # SAME_STEP has already reset the envs that ended themselves.
            forced = done & ~env_done if self.autoreset_mode == AutoresetMode.SAME_STEP else done
            if forced.any():
                self._reset_envs(forced)
        if self.push_transitions:
            self.pushed_steps += self._push_rows(rows)
        infos_out: dict[str, Any] = {
            "episode": ep, "_episode": ended, "final_obs": self._join(final_obs, final_images),
            "_final_obs": ended, "q": q, "_q": got_chunk,
        }  # fmt: skip
        return self._join(np.array(self._obs), self._images), rewards, terms, truncs, infos_out

    def run(
        self,
        num_chunks: int | None = None,
        *,
        num_episodes: int | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        """Calls `step()` `num_chunks` times, or until `num_episodes` episodes finished.

        Resets first when `seed` is given or nothing has run yet.

        Returns:
            `env_steps`, `pushed_steps`, `act_calls`, `episodes`, `mean_return` and
            `success_rate` over the episodes finished during this call.
        """
        if num_chunks is None and num_episodes is None:
            raise ValueError(
                "run(): num_chunks / num_episodes: expected at least one of them, got both None"
            )
        if seed is not None or self._obs is None:
            self.reset(seed=seed)
        first = len(self.episodes)
        steps0, pushed0, calls0 = self.env_steps, self.pushed_steps, self.act_calls
        chunks = 0
        while (num_chunks is None or chunks < num_chunks) and (
            num_episodes is None or len(self.episodes) - first < num_episodes
        ):
            self.step()
            chunks += 1
        done = self.episodes[first:]
        return {
            "env_steps": self.env_steps - steps0,
            "pushed_steps": self.pushed_steps - pushed0,
            "act_calls": self.act_calls - calls0,
            "episodes": len(done),
            "mean_return": float(np.mean([e["r"] for e in done])) if done else float("nan"),
            "success_rate": float(np.mean([e["success"] for e in done])) if done else float("nan"),
        }

    def close(self) -> None:
        """Closes the vector env; idempotent (the agent stays open)."""
        if not self._closed:
            self._closed = True
            self.envs.close()

    def __repr__(self) -> str:
        return f"VectorRunner({self.envs}, {self.agent})"

    # -- plumbing ---------------------------------------------------------------------

    # Hooks a subclass may override (`dice_rl.vla.VlaRunner` does): the env-space check,
    # the act call's arguments and the push of one `step()`'s rows.

    def _check_env_spaces(self) -> None:
        """Raises ValueError unless the env's spaces match the agent's dims (and cameras).

        Sets `obs_key` and `cameras` for a `Dict` observation space (pixel envs).
        """
        space = self.single_observation_space
        self.obs_key, self.cameras = observation_layout(space, self.agent, self.obs_key)
        if self.obs_key is None:
            _check_spaces(space, self.single_action_space, self.agent)
        else:
            _check_space("action", self.single_action_space, self.agent.act_dim, "task.act_dim")

    def _act_kwargs(self, obs: Array) -> dict[str, Any]:
        """`Agent.act`'s arguments (all but `seed`) for the observations `obs` [S, ...]."""
        return {"obs": obs.reshape(len(obs), -1), "mode": self.mode, "k": self.k}

    def _push_rows(self, rows: _Rows) -> int:
        """Pushes the steps of one `step()` call; returns how many were pushed."""
        return rows.push(self.agent)

    def _split(self, obs: Any) -> tuple[Array, dict[str, Array]]:
        """A batch of env observations as float32 `obs` rows and camera -> uint8 images.

        No images for a flat observation space.
        """
        if self.obs_key is None:
            return np.array(obs, dtype=np.float32), {}
        images = {cam: np.array(obs[cam], dtype=np.uint8) for cam in self.cameras}
        return np.array(obs[self.obs_key], dtype=np.float32), images

    def _join(self, obs: Array, images: Mapping[str, Array]) -> Any:
        """The observations as the env gives them: `obs`, or for pixel envs a Dict.

        The Dict has the obs key and the cameras' images (copies).
        """
        if self.obs_key is None:
            return obs
        return {self.obs_key: obs, **{cam: np.array(a) for cam, a in images.items()}}

    def _act(self, obs: Array, images: Mapping[str, Array] | None = None) -> ActResult:
        kwargs = self._act_kwargs(obs)
        if images:
            kwargs["images"] = dict(images)
        seed = _act_seed(self.act_seed, self.act_calls)
        self.act_calls += 1
        return self.agent.act(**kwargs, seed=seed)

    def _success(self, infos: dict[str, Any], env_done: Array) -> Array:
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        return step_success(infos, env_done, self.num_envs, same_step)

    def _reset_envs(self, mask: Array) -> None:
        obs, _ = self.envs.reset(options={"reset_mask": np.array(mask, dtype=bool)})
        assert self._obs is not None
        rows, images = self._split(obs)
        self._obs[mask] = rows[mask]
        for cam, frames in images.items():
            self._images[cam][mask] = frames[mask]

    def _reset_stats(self, mask: Array) -> None:
        if not hasattr(self, "_ep_return"):
            self._ep_return = np.zeros(self.num_envs)
            self._ep_length = np.zeros(self.num_envs, dtype=np.int64)
            self._ep_success = np.zeros(self.num_envs, dtype=bool)
            self._ep_start = np.full(self.num_envs, time.perf_counter())
            self._ep_start_steps = np.zeros(self.num_envs, dtype=np.int64)
        self._ep_return[mask] = 0.0
        self._ep_length[mask] = 0
        self._ep_success[mask] = False
        self._ep_start[mask] = time.perf_counter()
        self._ep_start_steps[mask] = self.env_steps

    def _finish(self, i: int) -> dict[str, Any]:
        record = {
            "env": int(self.env_ids[i]),
            "r": float(self._ep_return[i]),
            "l": int(self._ep_length[i]),
            "t": round(time.perf_counter() - float(self._ep_start[i]), 6),
            "success": bool(self._ep_success[i]),
            "start_env_steps": int(self._ep_start_steps[i]),
        }
        self.episodes.append(record)
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[i] = True
        self._reset_stats(mask)
        return record


class EnvRunner:
    """Runs one plain `gymnasium.Env` with an `Agent`, one act call per chunk.

    A chunk stops early at the end of the episode (termination, truncation, or success
    with `end_on_success`), so every episode starts with a fresh chunk; every executed step
    is pushed with the executed action (clipped to `action_space` with `clip_actions`).

    Args:
        env: The env (`Box` observation [obs_dim] and action [act_dim] spaces).
        agent: The agent to act with and push to.
        mode: Act mode (None: the agent's rollout default).
        k: Candidates per state for best-of-N.
        act_seed: When set, act call j uses seed `act_seed + j`.
        push: Push the transitions (False for evaluation).
        end_on_success: End the episode at its success step.
        env_id: Env id of the pushed steps.
        clip_actions: Clip every executed (and pushed) action to the bounds of
            `action_space` (a `Box`).

    Example:
        >>> runner = EnvRunner(dice_rl.RemoteEnv(addr), agent)         # doctest: +SKIP
        >>> runner.run_episode(seed=0)["l"] > 0                        # doctest: +SKIP
        True
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        agent: Agent,
        *,
        mode: ActMode | None = None,
        k: int | None = None,
        act_seed: int | None = None,
        push: bool = True,
        end_on_success: bool = True,
        env_id: int = 0,
        clip_actions: bool = True,
    ) -> None:
        self.env, self.agent = env, agent
        self.observation_space, self.action_space = env.observation_space, env.action_space
        _check_spaces(self.observation_space, self.action_space, agent)
        self._bounds = _bounds(self.action_space) if clip_actions else None
        self.horizon = agent.horizon
        self.mode, self.k, self.act_seed = mode, k, act_seed
        self.push_transitions, self.end_on_success, self.env_id = push, end_on_success, env_id
        self.env_steps = self.pushed_steps = self.act_calls = 0
        self.episodes: list[dict[str, Any]] = []
        self._obs: Array | None = None
        self._ret, self._len, self._success = 0.0, 0, False
        self._closed = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        """Starts an episode (Gymnasium `reset`)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs, dtype=np.float32).ravel()
        self._ret, self._len, self._success = 0.0, 0, False
        return np.array(self._obs), info

    def step(self) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        """Chooses one chunk and executes it, stopping early at the episode's end.

        Returns:
            `(obs, reward, terminated, truncated, info)` of the chunk: the summed reward,
            the last observation, and in `info` the last step's info, `"steps"` executed,
            `"q"`, and `"episode"` (`r`, `l`, `success`) when the episode ended.
        """
        if self._obs is None:
            raise RuntimeError("EnvRunner.step() with no episode running: call reset() first")
        seed = _act_seed(self.act_seed, self.act_calls)
        self.act_calls += 1
        result = self.agent.act(self._obs, mode=self.mode, k=self.k, seed=seed)
        rows = _Rows()
        total, terminated, truncated = 0.0, False, False
        info: dict[str, Any] = {}
        steps = 0
        chunk = np.asarray(result.chunks[0], dtype=np.float32)
        if self._bounds is not None:
            chunk = np.clip(chunk, *self._bounds).astype(np.float32)
        for action in chunk:
            obs, reward, term, trunc, info = self.env.step(action)
            steps += 1
            next_obs = np.asarray(obs, dtype=np.float32).ravel()
            success = is_success(info)
            self._success |= success
            terminated = bool(term) or (success and self.end_on_success)
            truncated = bool(trunc) and not terminated
            one = np.ones(1, dtype=bool)
            rows.add(
                one, env_ids=[self.env_id], obs=self._obs[None], actions=action[None],
                rewards=[float(reward)], terminated=[terminated], truncated=[truncated],
                next_obs=next_obs[None],
            )  # fmt: skip
            total += float(reward)
            self._obs = next_obs
            if terminated or truncated:
                break
        self.env_steps += steps
        self._ret += total
        self._len += steps
        if self.push_transitions:
            self.pushed_steps += rows.push(self.agent)
        out = dict(info)
        out.update(steps=steps, q=float(result.q[0]))
        last = self._obs
        if terminated or truncated:
            out["episode"] = {"r": self._ret, "l": self._len, "success": self._success}
            self.episodes.append(dict(out["episode"]))
            self._obs = None
        return np.array(last), total, terminated, truncated, out

    def run_episode(self, *, seed: int | None = None) -> dict[str, Any]:
        """Resets, runs one whole episode and returns its `{"r", "l", "success"}`."""
        self.reset(seed=seed)
        while True:
            _, _, terminated, truncated, info = self.step()
            if terminated or truncated:
                return dict(info["episode"])

    def close(self) -> None:
        """Closes the env; idempotent."""
        if not self._closed:
            self._closed = True
            self.env.close()


class StepPolicy:
    """One action per call from an `Agent`'s chunks, for an env loop of your own.

    The convention of openpi-client's `ActionChunkBroker` and LeRobot's `select_action`:
    `act(obs)` returns the next action [act_dim] of the current chunk and makes a new act
    call (on `obs`) only when the chunk is used up, so a chunk of `horizon` actions is
    executed in order. `reset()` (at the start of every episode) and an episode end seen by
    `observe` drop what is left of the chunk: every episode starts at index 0 of a fresh
    chunk chosen on its first observation, as in `VectorRunner` and `EnvRunner`.

    With `push` (the default), `observe` records each executed step and pushes them as
    `Transition`s (`Agent.push_transitions`): all of them when an episode ends, else
    `push_every` at a time. The step observed last is held back until the next one arrives,
    so that `reset()` or `close()` in the middle of an episode can still mark it `truncated`
    and push it: the server then never joins an abandoned episode to the next one of the
    same `env_id`. After an episode end, `reset()` or `close()`, every observed step has
    been pushed.

    Args:
        agent: The agent to act with and push to.
        mode: Act mode (None: the agent's rollout default).
        k: Candidates per state for best-of-N (None: the config's `act.k`).
        act_seed: When set, act call j (counted over the policy's life, `act_calls`) uses
            seed `act_seed + j` (reproducible actions).
        action_space: Clip every chunk to this `Box`'s bounds before its actions are
            returned (its shape must be (act_dim,)); None returns the chunks as chosen.
        push: Record the steps given to `observe` and push them (False for evaluation).
        push_every: Push once this many steps of an episode in progress are recorded
            (None: the agent's horizon).
        env_id: Env id of the pushed steps (keep policies sharing an agent apart).

    Example:
        >>> policy = StepPolicy(agent, action_space=env.action_space)  # doctest: +SKIP
        >>> obs, _ = env.reset(seed=0)                                 # doctest: +SKIP
        >>> policy.reset()                                             # doctest: +SKIP
        >>> done = False                                               # doctest: +SKIP
        >>> while not done:                                            # doctest: +SKIP
        ...     action = policy.act(obs)
        ...     next_obs, reward, terminated, truncated, _ = env.step(action)
        ...     policy.observe(obs, action, reward, terminated, truncated, next_obs)
        ...     obs, done = next_obs, terminated or truncated
        >>> agent.stats().pushed_steps == policy.env_steps             # doctest: +SKIP
        True
    """

    def __init__(
        self,
        agent: Agent,
        *,
        mode: ActMode | None = None,
        k: int | None = None,
        act_seed: int | None = None,
        action_space: gym.Space[Any] | None = None,
        push: bool = True,
        push_every: int | None = None,
        env_id: int = 0,
    ) -> None:
        if push_every is not None and (
            isinstance(push_every, bool) or not isinstance(push_every, int) or push_every < 1
        ):
            raise ValueError(
                f"push_every: expected an integer >= 1 or None (the horizon), got {push_every!r}"
            )
        self.agent = agent
        self.horizon, self.obs_dim, self.act_dim = agent.horizon, agent.obs_dim, agent.act_dim
        self._bounds = None
        if action_space is not None:
            _check_space("action", action_space, self.act_dim, "task.act_dim")
            self._bounds = _bounds(action_space)
            if self._bounds is None:
                raise ValueError(
                    f"action_space: expected a gymnasium.spaces.Box, got {type(action_space)}"
                )
        self.mode, self.k, self.act_seed = mode, k, act_seed
        self.push_transitions, self.env_id = push, env_id
        self.push_every = self.horizon if push_every is None else push_every
        self.act_calls = 0
        """Act calls made."""
        self.env_steps = 0
        """Steps given to `observe`."""
        self.pushed_steps = 0
        """Steps pushed to the agent."""
        self.episodes = 0
        """Episodes ended (by `observe`, or cut by `reset()` / `close()` after some steps)."""
        self.last_result: ActResult | None = None
        """The reply of the last act call."""
        self.chunk_index: int | None = None
        """Index in its chunk of the action `act` returned last (None before the first)."""
        self._chunk = np.zeros((self.horizon, self.act_dim), dtype=np.float32)
        self._next = self.horizon  # index of the next action in `_chunk` (horizon: act)
        self._pending: list[Transition] = []
        self._closed = False

    @property
    def pending_steps(self) -> int:
        """Steps recorded by `observe` and not pushed yet."""
        return len(self._pending)

    def reset(self) -> None:
        """Starts a new episode: the next `act` makes a fresh act call (index 0).

        If the previous episode is still open (its last observed step neither terminated
        nor truncated), that step is marked `truncated` and the recorded steps are pushed,
        so the episode ends on the server where it ended here.
        """
        self._next = self.horizon
        self._cut()

    def act(self, obs: npt.ArrayLike) -> Array:
        """The next action to execute in `obs`, float32 [act_dim].

        Makes an act call on `obs` when the current chunk is used up (or after `reset()`
        or an episode end), else returns the chunk's next action; clipped to
        `action_space` when one was given.

        Args:
            obs: The env's current observation, [obs_dim].
        """
        self._check_open()
        row = _step_field("obs", obs, self.obs_dim, "task.obs_dim")
        if self._next >= self.horizon:
            seed = _act_seed(self.act_seed, self.act_calls)
            self.act_calls += 1
            result = self.agent.act(row, mode=self.mode, k=self.k, seed=seed)
            chunk = np.asarray(result.chunks[0], dtype=np.float32)
            if self._bounds is not None:
                chunk = np.clip(chunk, *self._bounds).astype(np.float32)
            self._chunk, self._next, self.last_result = chunk, 0, result
        action = np.array(self._chunk[self._next])
        self.chunk_index = self._next
        self._next += 1
        return action

    def select_action(self, obs: npt.ArrayLike) -> Array:
        """`act(obs)`, under LeRobot's name."""
        return self.act(obs)

    def observe(
        self,
        obs: npt.ArrayLike,
        action: npt.ArrayLike,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs: npt.ArrayLike,
    ) -> PushResult | None:
        """Records one executed step (Gymnasium's `step` results plus `obs` and `action`).

        An episode end (`terminated` or `truncated`; `terminated` wins when both are set)
        drops the rest of the chunk and pushes every recorded step; otherwise the steps
        are pushed `push_every` at a time (the newest one held back, see the class
        docstring). Each field is checked here (shape, finite values), so a bad step
        raises at once, naming the argument, and is not recorded.

        Args:
            obs: Observation the action was taken in, [obs_dim].
            action: The action as executed, [act_dim].
            reward: Step reward.
            terminated: The episode ended in a terminal state (pass True at a success
                step that ends the episode).
            truncated: The episode was cut (time limit).
            next_obs: Observation after the step, [obs_dim].

        Returns:
            The push this call made, or None.
        """
        self._check_open()
        if not math.isfinite(float(reward)):
            raise ValueError(f"reward: expected a finite number, got {reward!r}")
        step = Transition(
            obs=_step_field("obs", obs, self.obs_dim, "task.obs_dim"),
            action=_step_field("action", action, self.act_dim, "task.act_dim"),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated) and not bool(terminated),
            next_obs=_step_field("next_obs", next_obs, self.obs_dim, "task.obs_dim"),
            env_id=self.env_id,
        )
        self.env_steps += 1
        ends = step.terminated or step.truncated
        if ends:
            self._next = self.horizon  # the next episode starts with a fresh chunk
            self.episodes += 1
        if not self.push_transitions:
            return None
        self._pending.append(step)
        if ends:
            return self._push(len(self._pending))
        if len(self._pending) > self.push_every:
            return self._push(self.push_every)
        return None

    def close(self) -> None:
        """Ends an open episode as `reset()` does and pushes what is left; idempotent.

        The agent stays open.
        """
        if not self._closed:
            self._cut()
            self._closed = True

    def __enter__(self) -> StepPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"StepPolicy({self.agent}, env_id={self.env_id})"

    # -- plumbing ---------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self!r} is closed")

    def _cut(self) -> None:
        """Marks an open episode's last recorded step truncated and pushes everything."""
        if not self._pending:
            return
        last = self._pending[-1]
        if not (last.terminated or last.truncated):
            self._pending[-1] = replace(last, truncated=True)
            self.episodes += 1
        self._push(len(self._pending))

    def _push(self, n: int) -> PushResult:
        """Pushes the first `n` recorded steps (kept recorded when the push fails)."""
        result = self.agent.push_transitions(self._pending[:n])
        del self._pending[:n]
        self.pushed_steps += n
        return result
