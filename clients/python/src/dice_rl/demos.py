"""Demonstration episodes and the demo file format.

A demo file is a sequence of length-delimited `dice.v1.Episode` messages: the message's
byte length as a varint, then the message. That is what prost's `encode_length_delimited`
writes (`dice demos --out FILE`) and what `load_episodes` reads.

Example:
    >>> import numpy as np, tempfile, os
    >>> from dice_rl.demos import Episode, save_episodes, load_episodes
    >>> ep = Episode(obs=np.zeros((4, 6)), actions=np.ones((3, 2)),
    ...              rewards=[0, 0, 1], terminated=True)
    >>> path = os.path.join(tempfile.mkdtemp(), "demos.pb")
    >>> save_episodes(path, [ep, ep])
    2
    >>> [len(e) for e in load_episodes(path)]
    [3, 3]
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from google.protobuf.message import DecodeError

from dice_rl._proto.dice.v1 import agent_pb2
from dice_rl.tensor import to_numpy, to_tensor

__all__ = ["Episode", "iter_episodes", "load_episodes", "save_episodes"]


@dataclass
class Episode:
    """One demonstration episode of T steps (converted to float32 on construction).

    Args:
        obs: Observations s_0 .. s_T, [T+1, obs_dim]: row t is seen before action t, the
            last row is the final observation (after the last action).
        actions: Actions, [T, act_dim].
        rewards: Rewards, [T].
        terminated: The episode ended in a terminal state (success), not a time-out.
        proposal_noise: External prior only: latents of M proposals for every observation,
            [T+1, M, horizon, act_dim].
        proposal_chunks: External prior only: the raw base chunks they made, same shape.
        images: Agents with cameras (`Agent.cameras`; required then, refused otherwise):
            camera name -> uint8 images of s_0 .. s_T, [T+1, H, W, C] (HWC). Empty for
            state observations.
    """

    obs: npt.NDArray[np.float32]
    actions: npt.NDArray[np.float32]
    rewards: npt.NDArray[np.float32]
    terminated: bool = True
    proposal_noise: npt.NDArray[np.float32] | None = None
    proposal_chunks: npt.NDArray[np.float32] | None = None
    images: dict[str, npt.NDArray[np.uint8]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        self.terminated = bool(self.terminated)
        if self.proposal_noise is not None:
            self.proposal_noise = np.asarray(self.proposal_noise, dtype=np.float32)
        if self.proposal_chunks is not None:
            self.proposal_chunks = np.asarray(self.proposal_chunks, dtype=np.float32)
        images = {}
        for name, value in dict(self.images or {}).items():
            a = np.asarray(value)
            if a.dtype != np.uint8:
                # No cast: float images in [0, 1] would silently become zeros.
                raise ValueError(
                    f"images[{name}]: expected uint8 [T+1, H, W, C], got dtype {a.dtype}"
                )
            images[str(name)] = a
        self.images = images

    def __len__(self) -> int:
        """Steps T (actions)."""
        return int(self.actions.shape[0]) if self.actions.ndim else 0

    def to_proto(self) -> agent_pb2.Episode:
        """The `dice.v1.Episode` message."""
        msg = agent_pb2.Episode(
            obs=to_tensor(self.obs),
            actions=to_tensor(self.actions),
            rewards=to_tensor(self.rewards),
            terminated=self.terminated,
        )
        if self.proposal_noise is not None:
            msg.proposal_noise.CopyFrom(to_tensor(self.proposal_noise))
        if self.proposal_chunks is not None:
            msg.proposal_chunks.CopyFrom(to_tensor(self.proposal_chunks))
        for name, frames in self.images.items():
            msg.images.tensors[name].CopyFrom(to_tensor(frames, np.uint8))
        return msg

    @classmethod
    def from_proto(cls, msg: agent_pb2.Episode) -> Episode:
        """Decodes a `dice.v1.Episode` message."""
        return cls(
            obs=to_numpy(msg.obs),
            actions=to_numpy(msg.actions),
            rewards=to_numpy(msg.rewards),
            terminated=msg.terminated,
            proposal_noise=to_numpy(msg.proposal_noise) if msg.HasField("proposal_noise") else None,
            proposal_chunks=(
                to_numpy(msg.proposal_chunks) if msg.HasField("proposal_chunks") else None
            ),
            images={name: to_numpy(t) for name, t in sorted(msg.images.tensors.items())},
        )


def as_proto(episode: Episode | agent_pb2.Episode) -> agent_pb2.Episode:
    """An episode as a message (messages pass through unchanged)."""
    return episode if isinstance(episode, agent_pb2.Episode) else episode.to_proto()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        bits = n & 0x7F
        n >>= 7
        if n:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def save_episodes(
    path: str | os.PathLike[str], episodes: Iterable[Episode | agent_pb2.Episode]
) -> int:
    """Writes episodes as length-delimited messages; returns how many were written.

    Args:
        path: File to (over)write.
        episodes: `Episode` objects or `dice.v1.Episode` messages.
    """
    n = 0
    with open(path, "wb") as f:
        for ep in episodes:
            data = as_proto(ep).SerializeToString()
            f.write(_varint(len(data)))
            f.write(data)
            n += 1
    return n


def iter_episodes(path: str | os.PathLike[str]) -> Iterator[agent_pb2.Episode]:
    """Yields the `dice.v1.Episode` messages of a demo file in order.

    Raises:
        ValueError: The file ends inside a length prefix or a message, or a message is not
            an `Episode`.
    """
    with open(path, "rb") as f:
        buf = f.read()
    pos = 0
    while pos < len(buf):
        size, shift = 0, 0
        while True:
            if pos >= len(buf) or shift > 63:
                raise ValueError(f"{os.fspath(path)}: truncated length prefix at byte {pos}")
            b = buf[pos]
            pos += 1
            size |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                break
        if pos + size > len(buf):
            raise ValueError(
                f"{os.fspath(path)}: message of {size} bytes at byte {pos} runs past the end "
                f"({len(buf)} bytes)"
            )
        msg = agent_pb2.Episode()
        try:
            msg.ParseFromString(buf[pos : pos + size])
        except DecodeError as err:
            raise ValueError(
                f"{os.fspath(path)}: the {size} bytes at byte {pos} are not a dice.v1.Episode "
                f"({err}); is this a demo file (dice-rl demos generate, dice demos)?"
            ) from None
        pos += size
        yield msg


def _new_mode(folder: bool = False) -> int:
    """The mode `open(path, "w")` (`mkdir` for a `folder`) gives: 0o666 (0o777) less the umask.

    For what `tempfile.mkstemp` / `mkdtemp` make (0o600 / 0o700) before it is renamed into
    place. The umask is read from /proc/self/status where there is one (setting it to read
    it back is not thread-safe).
    """
    mask = None
    try:
        with open("/proc/self/status") as f:
            mask = next((int(ln.split()[1], 8) for ln in f if ln.startswith("Umask:")), None)
    except OSError:
        pass
    if mask is None:
        mask = os.umask(0o022)
        os.umask(mask)
    return (0o777 if folder else 0o666) & ~mask


def _check_output(path: str | os.PathLike[str]) -> Path:
    """`path` as a Path, once it is known that a file can be written there.

    Raises:
        OSError: Its folder does not exist, is not a folder or is not writable, or `path`
            is a folder (the message names `path`).
    """
    target = Path(path)
    folder = target.parent
    if not folder.is_dir():
        error = NotADirectoryError if folder.exists() else FileNotFoundError
        got = "a file" if folder.exists() else "no such folder"
        raise error(f"{os.fspath(path)}: expected an existing folder {folder}, got {got}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(
            f"{os.fspath(path)}: expected a writable folder {os.fspath(folder)}, got one "
            "this user cannot write to"
        )
    if target.is_dir():
        raise IsADirectoryError(f"{os.fspath(path)}: expected a file name, got a folder")
    return target


@contextmanager
def _atomic_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary file next to `path`, renamed onto it when the block succeeds.

    On failure it is removed and `path` is left as it was. The file gets the mode a plain
    `open(path, "w")` would give (`_new_mode`), not `mkstemp`'s 0o600.
    """
    target = _check_output(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _new_mode())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_episodes(path: str | os.PathLike[str]) -> list[Episode]:
    """Reads every episode of a demo file (see the module docstring for the format).

    Raises:
        ValueError: As `iter_episodes`, or an episode's tensors are malformed (the error
            names the file and the episode).
    """
    episodes = []
    for i, msg in enumerate(iter_episodes(path)):
        try:
            episodes.append(Episode.from_proto(msg))
        except ValueError as err:
            raise ValueError(
                f"{os.fspath(path)}: episode {i}: {err}; is this a demo file (dice-rl demos "
                "generate, dice demos)?"
            ) from None
    return episodes
