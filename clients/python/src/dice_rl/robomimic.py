"""Demonstrations in robomimic's HDF5 layout, read and written.

The layout is robomimic's (`robomimic/scripts/dataset_states_to_obs.py`)::

    data                       attrs: total (sum of num_samples), env_args (JSON string)
    data/demo_<i>              attrs: num_samples (T)
    data/demo_<i>/actions      float64 [T, act_dim]
    data/demo_<i>/rewards      float64 [T]
    data/demo_<i>/dones        int64 [T]: 1 on the last step of a terminated episode
    data/demo_<i>/obs/<key>    float64 [T, d]: observation before action t
    data/demo_<i>/next_obs/<key> float64 [T, d]: observation after it (the final one last)
    data/demo_<i>/obs/<image>  uint8 [T, H, W, C], optional: camera images (`images=`), gzip
    data/demo_<i>/next_obs/<image> uint8 [T, H, W, C]
    data/demo_<i>/states       float64 [T, state_dim], optional (simulator states)
    mask/train, mask/valid     demo names (bytes), robomimic's 90/10 split, optional

`env_args` is `{"env_name": ..., "type": 1, "env_kwargs": {...}}` for robosuite (type 2 is
Gymnasium). A flat observation vector is split into named keys by `obs_keys` (key ->
slice), or stored under the single key `flat`. Two additions robomimic ignores: the
attribute `data.attrs["dice_obs_keys"]` (JSON list, the keys in flat-vector order, so the
flat vector reads back exactly), and per-demo `proposal_noise` / `proposal_chunks` (float32)
for external-prior episodes.

Reading concatenates the low-dimensional keys ([T] or [T, d]) into the flat observation,
in the order asked for, else the `dice_obs_keys` order, else sorted by name (image keys
are left out unless named, and then refused); `read_hdf5_images` reads the image keys
(uint8 [T+1, H, W, C] per demo, HWC and the right way up as robomimic stores them), and
`read_hdf5(..., cameras=[...])` puts them in each episode's `images` (pixel demos).
Row T is `next_obs[T-1]`; `terminated` is `dones[-1]`. Float32 values pass exactly through
the float64 datasets. Demos are read as stored: robomimic's own datasets may go on for
steps after the first reward (the dice-rl adapters end an episode at its success step); the
server cuts every demo at its first reward when `replay.demos_end_at_success` is on (the
default).

Example:
    >>> import numpy as np, tempfile, os
    >>> from dice_rl.demos import Episode
    >>> from dice_rl.robomimic import read_hdf5, write_hdf5
    >>> ep = Episode(obs=np.arange(8).reshape(4, 2), actions=np.ones((3, 1)),
    ...              rewards=[0, 0, 1], terminated=True)
    >>> path = os.path.join(tempfile.mkdtemp(), "demos.hdf5")
    >>> write_hdf5(path, [ep], env_args={"env_name": "Lift", "type": 1, "env_kwargs": {}},
    ...            obs_keys={"a": slice(0, 1), "b": slice(1, 2)})
    3
    >>> episodes, env_args = read_hdf5(path)
    >>> episodes[0].obs[:, 1].tolist(), env_args["env_name"]
    ([1.0, 3.0, 5.0, 7.0], 'Lift')
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dice_rl.demos import Episode, _atomic_file

__all__ = [
    "ENV_TYPE_GYM",
    "ENV_TYPE_ROBOSUITE",
    "FLAT_KEY",
    "HDF5_SUFFIXES",
    "ROBOMIMIC_LOW_DIM_KEYS",
    "Hdf5FormatError",
    "is_hdf5",
    "read_hdf5",
    "read_hdf5_images",
    "read_hdf5_layout",
    "write_hdf5",
]

FLAT_KEY = "flat"
"""The observation key of files written without `obs_keys`."""
ENV_TYPE_ROBOSUITE = 1
"""robomimic's `EnvType.ROBOSUITE_TYPE`."""
ENV_TYPE_GYM = 2
"""robomimic's `EnvType.GYM_TYPE`."""
HDF5_SUFFIXES = (".hdf5", ".h5")
"""File names ending so are robomimic files; anything else is a `.pb` demo file."""
ROBOMIMIC_LOW_DIM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
"""robomimic's low-dim observation keys in the order of the robosuite adapter's vector
(`dice_rl.envs.robosuite`): pass them as `obs_keys` to read robomimic's own files."""
_ORDER_ATTR = "dice_obs_keys"
_PROPOSALS = ("proposal_noise", "proposal_chunks")


class Hdf5FormatError(ValueError):
    """A file that is not in robomimic's layout; the message names file, demo and dataset."""


def is_hdf5(path: str | os.PathLike[str]) -> bool:
    """Whether `path` names an HDF5 file (by its suffix, see `HDF5_SUFFIXES`)."""
    return Path(path).suffix.lower() in HDF5_SUFFIXES


def _h5py() -> Any:
    try:
        import h5py
    except ImportError as err:  # pragma: no cover - h5py is in the `data` extra
        raise ImportError("robomimic files need h5py: pip install 'dice-rl[data]'") from err
    return h5py


def _layout(obs_keys: Mapping[str, slice] | None, obs_dim: int) -> list[tuple[str, slice]]:
    """The keys in flat-vector order; they must cover [0, obs_dim) once, in order."""
    if obs_keys is None:
        return [(FLAT_KEY, slice(0, obs_dim))]
    items = []
    for key, sl in obs_keys.items():
        if not isinstance(sl, slice) or sl.step not in (None, 1):
            raise ValueError(f"obs_keys[{key!r}]: expected a slice with step 1, got {sl!r}")
        if not key or "/" in key:
            raise ValueError(f"obs_keys: {key!r} is not a valid key")
        start, stop, _ = sl.indices(obs_dim)
        items.append((start, stop, key))
    items.sort()
    pos = 0
    for start, stop, key in items:
        if start != pos or stop <= start:
            raise ValueError(
                f"obs_keys: the slices must cover the {obs_dim} observation columns exactly "
                f"once; {key!r} is [{start}, {stop}) where column {pos} comes next"
            )
        pos = stop
    if pos != obs_dim:
        raise ValueError(f"obs_keys: the slices end at column {pos}, obs_dim is {obs_dim}")
    return [(key, slice(start, stop)) for start, stop, key in items]


def _check_episodes(episodes: Sequence[Episode]) -> tuple[int, int]:
    if not episodes:
        raise ValueError("episodes: nothing to write")
    obs_dim, act_dim = episodes[0].obs.shape[-1], episodes[0].actions.shape[-1]
    for i, ep in enumerate(episodes):
        t = len(ep)
        if ep.actions.ndim != 2 or t == 0 or ep.actions.shape[1] != act_dim:
            raise ValueError(f"episode {i}: actions {ep.actions.shape}, expected [T>0, {act_dim}]")
        if ep.obs.shape != (t + 1, obs_dim):
            raise ValueError(f"episode {i}: obs {ep.obs.shape}, expected [{t + 1}, {obs_dim}]")
        if ep.rewards.shape != (t,):
            raise ValueError(f"episode {i}: rewards {ep.rewards.shape}, expected [{t}]")
    return int(obs_dim), int(act_dim)


def _check_images(
    images: Sequence[Mapping[str, npt.ArrayLike]], episodes: Sequence[Episode], low_dim: list[str]
) -> list[dict[str, npt.NDArray[np.uint8]]]:
    """The image arrays, checked: uint8 [T+1, H, W, C] per episode, the same keys and sizes."""
    if len(images) != len(episodes):
        raise ValueError(f"images: {len(images)} dicts for {len(episodes)} episodes")
    out: list[dict[str, npt.NDArray[np.uint8]]] = []
    first: dict[str, tuple[int, ...]] | None = None
    for i, (frames, ep) in enumerate(zip(images, episodes, strict=True)):
        arrays = {k: np.asarray(v) for k, v in frames.items()}
        for key, a in arrays.items():
            if not key or "/" in key or key in low_dim:
                raise ValueError(f"images: {key!r} is not a valid image key (or is an obs key)")
            if a.dtype != np.uint8 or a.ndim != 4 or a.shape[0] != len(ep) + 1:
                raise ValueError(
                    f"images[{i}][{key!r}]: {a.dtype} {a.shape}, expected uint8 "
                    f"[{len(ep) + 1}, H, W, C]"
                )
        shapes = {k: a.shape[1:] for k, a in arrays.items()}
        if first is not None and shapes != first:
            raise ValueError(f"images[{i}]: keys and sizes {shapes}, images[0] has {first}")
        first = shapes
        out.append(arrays)
    return out


def write_hdf5(
    path: str | os.PathLike[str],
    episodes: Sequence[Episode],
    *,
    env_args: Mapping[str, Any],
    obs_keys: Mapping[str, slice] | None = None,
    states: Sequence[npt.ArrayLike] | None = None,
    images: Sequence[Mapping[str, npt.ArrayLike]] | None = None,
    mask: bool = True,
    valid_fraction: float = 0.1,
    mask_seed: int = 0,
) -> int:
    """Writes episodes as a robomimic HDF5 file (see the module docstring for the layout).

    The file is written next to `path` under a temporary name and renamed into place, so
    a failure leaves no file (and an existing `path` untouched).

    Args:
        path: File to (over)write.
        episodes: Episodes of one obs/act shape, each of at least one step.
        env_args: robomimic's env metadata, `{"env_name", "type", "env_kwargs"}`.
        obs_keys: Names of the observation parts: key -> slice of the flat observation;
            the slices must cover it exactly once. None: one key, `flat`.
        states: Simulator states per episode, [T, state_dim] each (robomimic's `states`).
        images: Camera images per episode: key (e.g. `agentview_image`) -> uint8
            [T+1, H, W, C], the same keys and sizes in every episode; written as
            `obs/<key>` and `next_obs/<key>` (uint8, gzip, one chunk per frame). None:
            the episodes' own `images`, when any episode has some.
        mask: Write `mask/train` and `mask/valid` (robomimic's train/valid split).
        valid_fraction: Share of the demos in `mask/valid` (robomimic: int(0.1 * N)).
        mask_seed: Seed of the shuffle that picks the validation demos.

    Returns:
        Samples written (`data.attrs["total"]`).

    Raises:
        ValueError: Episodes of mixed or bad shapes, or `obs_keys` that do not partition
            the observation.
    """
    h5py = _h5py()
    episodes = list(episodes)
    obs_dim, _ = _check_episodes(episodes)
    layout = _layout(obs_keys, obs_dim)
    if states is not None and len(states) != len(episodes):
        raise ValueError(f"states: {len(states)} arrays for {len(episodes)} episodes")
    if images is None and any(ep.images for ep in episodes):
        images = [ep.images for ep in episodes]
    frames = None if images is None else _check_images(images, episodes, [k for k, _ in layout])
    if not isinstance(env_args, Mapping):
        raise ValueError(
            f"env_args: expected a mapping (robomimic's env metadata), got {env_args!r}"
        )
    total = 0
    with _atomic_file(path) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, ep in enumerate(episodes):
            t = len(ep)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = t
            g.create_dataset("actions", data=ep.actions.astype(np.float64))
            g.create_dataset("rewards", data=ep.rewards.astype(np.float64))
            dones = np.zeros(t, dtype=np.int64)
            dones[-1] = int(ep.terminated)
            g.create_dataset("dones", data=dones)
            for key, sl in layout:
                g.create_dataset(f"obs/{key}", data=ep.obs[:-1, sl].astype(np.float64))
                g.create_dataset(f"next_obs/{key}", data=ep.obs[1:, sl].astype(np.float64))
            for key, a in (frames[i] if frames is not None else {}).items():
                chunk = (1, *a.shape[1:])
                for name, part in ((f"obs/{key}", a[:-1]), (f"next_obs/{key}", a[1:])):
                    g.create_dataset(name, data=part, chunks=chunk, compression="gzip")
            if states is not None:
                s = np.asarray(states[i], dtype=np.float64)
                if s.ndim != 2 or s.shape[0] != t:
                    raise ValueError(f"states[{i}]: {s.shape}, expected [{t}, state_dim]")
                g.create_dataset("states", data=s)
            for name in _PROPOSALS:
                value = getattr(ep, name)
                if value is not None:
                    g.create_dataset(name, data=value)
            total += t
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(dict(env_args), indent=4)
        data.attrs[_ORDER_ATTR] = json.dumps([key for key, _ in layout])
        if mask:
            names = [f"demo_{i}" for i in range(len(episodes))]
            n_valid = int(valid_fraction * len(names))
            valid = np.zeros(len(names), dtype=bool)
            valid[:n_valid] = True
            np.random.default_rng(mask_seed).shuffle(valid)
            train_names = [n for n, v in zip(names, valid, strict=True) if not v]
            valid_names = [n for n, v in zip(names, valid, strict=True) if v]
            f.create_dataset("mask/train", data=np.array(train_names, dtype="S"))
            f.create_dataset("mask/valid", data=np.array(valid_names, dtype="S"))
    return total


def _demo_names(path: str, data: Any) -> list[str]:
    names = [n for n in data if n.startswith("demo_")]
    if not names:
        raise Hdf5FormatError(f"{path}: data: no demo_<i> groups")

    def order(name: str) -> tuple[int, str]:
        suffix = name[len("demo_") :]
        return (int(suffix), "") if suffix.isdigit() else (2**62, name)

    return sorted(names, key=order)


def _dataset(path: str, group: Any, name: str, where: str, what: str = "") -> Any:
    """`group[name]`, which must be a dataset (`what`, if given: what it holds, for errors)."""
    item = group.get(name)
    note = f" ({what})" if what else ""
    if item is None:
        raise Hdf5FormatError(f"{path}: {where}/{name}: missing dataset{note}")
    if not hasattr(item, "shape"):
        raise Hdf5FormatError(f"{path}: {where}/{name}: a group, expected a dataset{note}")
    return item


def _raw_hint(demo: Any) -> str:
    """For a demo with `states` but no `obs` (a raw robosuite file): how to convert it."""
    if demo.get("states") is None:
        return ""
    return (
        " (states but no observations: a raw robosuite file; make the observations with "
        "`dice-rl demos extract IN OUT --task robosuite/<lift|can|square>`)"
    )


def _default_keys(path: str, data: Any, first: str) -> list[str]:
    order = data.attrs.get(_ORDER_ATTR)
    if order is not None:
        return list(json.loads(order))
    obs = data[first].get("obs")
    if obs is None:
        raise Hdf5FormatError(f"{path}: data/{first}/obs: missing group{_raw_hint(data[first])}")
    keys = sorted(k for k in obs if hasattr(obs[k], "shape") and obs[k].ndim <= 2)
    if not keys:
        raise Hdf5FormatError(f"{path}: data/{first}/obs: no low-dimensional observation keys")
    return keys


def _read_obs(path: str, g: Any, where: str, keys: list[str], t: int) -> list[np.ndarray]:
    if g.get("obs") is None:
        raise Hdf5FormatError(f"{path}: {where}/obs: missing group{_raw_hint(g)}")
    parts = []
    for key in keys:
        cur = _dataset(path, g, f"obs/{key}", where)
        nxt = _dataset(path, g, f"next_obs/{key}", where)
        if cur.ndim > 2:
            raise Hdf5FormatError(
                f"{path}: {where}/obs/{key}: shape {cur.shape}, only [T] or [T, d] observation "
                "keys make a flat observation"
            )
        for name, ds in ((f"obs/{key}", cur), (f"next_obs/{key}", nxt)):
            if ds.shape[:1] != (t,) or ds.shape[1:] != cur.shape[1:]:
                raise Hdf5FormatError(
                    f"{path}: {where}/{name}: shape {ds.shape}, expected {(t, *cur.shape[1:])} "
                    f"({t} actions)"
                )
        c = np.asarray(cur[()], dtype=np.float64).reshape(t, -1)
        n = np.asarray(nxt[()], dtype=np.float64).reshape(t, -1)
        parts.append(np.concatenate([c, n[-1:]], axis=0))
    return parts


def read_hdf5_layout(
    path: str | os.PathLike[str],
    *,
    obs_keys: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
) -> tuple[list[Episode], dict[str, Any], dict[str, slice]]:
    """Reads a robomimic file: its episodes, `env_args` and where each key sits in obs.

    Args:
        path: A robomimic HDF5 file (written by `write_hdf5` or by robomimic).
        obs_keys: Observation keys to concatenate, in this order (None: see the module
            docstring).
        cameras: Image keys (e.g. `agentview_image`) to read into each episode's
            `images` (`read_hdf5_images`), for an agent whose `vision.cameras` are these
            names; None: no images.

    Returns:
        (episodes, env_args, key -> slice of the flat observation).

    Raises:
        Hdf5FormatError: Not an HDF5 file, or a dataset missing or of the wrong length;
            the message names the file, the demo and the dataset.
    """
    h5py = _h5py()
    where_file = os.fspath(path)
    try:
        f = h5py.File(where_file, "r")
    except OSError as err:
        raise Hdf5FormatError(f"{where_file}: cannot open as HDF5 ({err})") from None
    with f:
        data = f.get("data")
        if data is None:
            raise Hdf5FormatError(f"{where_file}: missing group `data`")
        raw = data.attrs.get("env_args")
        try:
            env_args = json.loads(raw) if raw is not None else {}
        except (TypeError, ValueError) as err:
            raise Hdf5FormatError(f"{where_file}: data.attrs['env_args']: {err}") from None
        names = _demo_names(where_file, data)
        keys = list(obs_keys) if obs_keys else _default_keys(where_file, data, names[0])
        episodes: list[Episode] = []
        widths: list[int] | None = None
        for name in names:
            where = f"data/{name}"
            g = data[name]
            actions = _dataset(where_file, g, "actions", where)
            if actions.ndim != 2 or actions.shape[0] == 0:
                raise Hdf5FormatError(
                    f"{where_file}: {where}/actions: shape {actions.shape}, expected [T>0, A]"
                )
            t = int(actions.shape[0])
            if "num_samples" in g.attrs and int(g.attrs["num_samples"]) != t:
                raise Hdf5FormatError(
                    f"{where_file}: {where}: num_samples {int(g.attrs['num_samples'])} but "
                    f"actions has {t} rows"
                )
            vectors = {}
            for vec in ("rewards", "dones"):
                ds = _dataset(where_file, g, vec, where)
                if ds.shape != (t,):
                    raise Hdf5FormatError(
                        f"{where_file}: {where}/{vec}: shape {ds.shape}, expected ({t},)"
                    )
                vectors[vec] = np.asarray(ds[()])
            parts = _read_obs(where_file, g, where, keys, t)
            shape = [p.shape[1] for p in parts]
            if widths is not None and shape != widths:
                raise Hdf5FormatError(
                    f"{where_file}: {where}/obs: key widths {shape}, data/{names[0]} has {widths}"
                )
            widths = shape
            extra = {n: np.asarray(g[n][()]) for n in _PROPOSALS if n in g}
            episodes.append(
                Episode(
                    obs=np.concatenate(parts, axis=1),
                    actions=np.asarray(actions[()]),
                    rewards=vectors["rewards"],
                    terminated=bool(vectors["dones"][-1]),
                    **extra,
                )
            )
    assert widths is not None
    if cameras is not None:
        for ep, frames in zip(episodes, read_hdf5_images(path, keys=cameras), strict=True):
            ep.images = frames
    bounds = np.cumsum([0, *widths])
    spans = zip(keys, bounds[:-1], bounds[1:], strict=True)
    layout = {k: slice(int(a), int(b)) for k, a, b in spans}
    return episodes, env_args, layout


def read_hdf5_images(
    path: str | os.PathLike[str], *, keys: Sequence[str] | None = None
) -> list[dict[str, npt.NDArray[np.uint8]]]:
    """The camera images of a robomimic file, per demo in demo-number order.

    Args:
        path: A robomimic HDF5 file (written by `write_hdf5` with `images`, or by robomimic).
        keys: Image keys to read; None: every uint8 `obs/<key>` of the first demo with
            three or more dimensions per step ([T, H, W, C]).

    Returns:
        Per demo, key -> uint8 [T+1, H, W, C]: `obs/<key>` and the last row of
        `next_obs/<key>`, as the flat observations are read.

    Raises:
        Hdf5FormatError: Not an HDF5 file, or an image dataset missing or of the wrong shape.
    """
    h5py = _h5py()
    where_file = os.fspath(path)
    try:
        f = h5py.File(where_file, "r")
    except OSError as err:
        raise Hdf5FormatError(f"{where_file}: cannot open as HDF5 ({err})") from None
    with f:
        data = f.get("data")
        if data is None:
            raise Hdf5FormatError(f"{where_file}: missing group `data`")
        names = _demo_names(where_file, data)
        if keys is None:
            obs = data[names[0]].get("obs")
            if obs is None:
                raise Hdf5FormatError(f"{where_file}: data/{names[0]}/obs: missing group")
            keys = sorted(
                k for k in obs if hasattr(obs[k], "shape") and obs[k].ndim >= 4
                and obs[k].dtype == np.uint8
            )  # fmt: skip
        out = []
        for name in names:
            where, g = f"data/{name}", data[name]
            t = int(_dataset(where_file, g, "actions", where).shape[0])
            frames = {}
            for key in keys:
                cur = _dataset(where_file, g, f"obs/{key}", where)
                nxt = _dataset(where_file, g, f"next_obs/{key}", where)
                if cur.ndim < 4 or cur.shape[0] != t or nxt.shape != cur.shape:
                    raise Hdf5FormatError(
                        f"{where_file}: {where}/obs/{key}: shape {cur.shape} (next_obs "
                        f"{nxt.shape}), expected [{t}, H, W, C] in both ({t} actions)"
                    )
                frames[key] = np.concatenate(
                    [np.asarray(cur[()], dtype=np.uint8), np.asarray(nxt[-1:], dtype=np.uint8)]
                )
            out.append(frames)
    return out


def read_hdf5(
    path: str | os.PathLike[str],
    *,
    obs_keys: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
) -> tuple[list[Episode], dict[str, Any]]:
    """Reads the episodes and `env_args` of a robomimic file.

    Example (pixel demos for an agent with `vision.cameras` set; its `task.obs_dim` is
    the 9 proprio values)::

        from dice_rl.envs.robosuite import PROPRIO_KEYS
        episodes, _ = read_hdf5("lift.hdf5", obs_keys=PROPRIO_KEYS,
                                cameras=["agentview_image", "robot0_eye_in_hand_image"])
        agent.upload_demos(episodes)

    Args:
        path: A robomimic HDF5 file (written by `write_hdf5` or by robomimic).
        obs_keys: Observation keys to concatenate into the flat observation, in this
            order. None: the writer's order (`dice_obs_keys`), else every low-dimensional
            key of `obs/` sorted by name.
        cameras: Image keys to read into each episode's `images` (uint8 [T+1, H, W, C]
            per key); None: no images.

    Returns:
        (episodes in demo-number order, env_args).

    Raises:
        Hdf5FormatError: See `read_hdf5_layout`.
    """
    episodes, env_args, _ = read_hdf5_layout(path, obs_keys=obs_keys, cameras=cameras)
    return episodes, env_args
