"""A pi0-style VLA as the external prior: `PiZeroPolicy` around `pi_zero_pytorch.PiZero`.

`pi-zero-pytorch` (lucidrains) is a pi0-style model: a transformer over image tokens (from
a vision encoder such as its `SigLIP`), language tokens and the robot's joint state, with
a flow-matching action expert that attends to the image and language prefix. No package
ships pi0 weights: the model is built at any size with random weights (`PiZeroPolicy.small`)
or from your own trained `PiZero`, and `pretrain_pi0` trains it on demonstration chunks with
the package's own flow-matching loss (the field `sample` integrates).

It lives in its own venv (its opencv-python needs numpy >= 2, this project's venv pins
numpy < 2 for robosuite): `bash scripts/setup_vla.sh` makes `.venv-vla`, with this package.

What the agent sees and scores (`dice_rl.vla.LatentPolicy`):

- `embed(obs)`: the mean of the prefix tokens' final hidden states (the image tokens and
  the instruction's tokens after the model's last layer and final norm: what pi0's action
  expert attends to), float32 [S, dim], followed by the joint state (`include_state`,
  the default: pi0 gives the state to the action expert only, so without it the latent of a
  state-only task would not change from state to state);
- `sample(obs, noise)`: the action expert's flow integrated FROM THE GIVEN NOISE, with the
  model's own integrator (`model.odeint_fn`: torchdiffeq, midpoint steps by default) on its
  own time grid (`linspace(0, 1, steps)`, t = 0 the noise, t = 1 the chunk), the prefix's
  keys and values computed once and cached, exactly as `PiZero.sample_actions` does; that
  sampler draws its noise itself (`torch.randn`, no argument takes it), so this calls the
  model's velocity, `forward_with_reward_cfg`, directly. Given the same noise the two give
  the same chunks. Deterministic: the same observations and noise give the same chunks.

Observations are flat float32 rows (what `dice_rl.VlaRunner` passes on), laid out as

==========================  ==============================================================
slice                       meaning
==========================  ==============================================================
``0:state_dim``             the joint state (the model's `dim_joint_state`)
``state_dim:obs_dim``       with `obs_image=True` only: the image, H x W x 3 pixel values
                            0..255 (uint8 values as floats), row-major HWC
==========================  ==============================================================

With `obs_image=False` (state-only tasks) the model sees a blank (black) image. The image
goes to the vision encoder as float [3, H, W] in [0, 1]. `PackedObservation` turns an env
with a `Dict` observation (`"state"` and an HWC uint8 `"image"`) into such rows, and
`PiZeroPolicy.pack_obs` builds them by hand.

Language: one instruction per policy, tokenised by `tokenize`: a byte-level tokenizer,
token 1 (BOS) then each UTF-8 byte b as b + 2 (`VOCAB_SIZE` = 258 ids; 0 is the padding id,
never produced), at most `max_text_len` tokens. All rows share it, so nothing is padded.

Example:
    >>> import numpy as np
    >>> from dice_rl.vla_pi0 import PiZeroPolicy, tokenize
    >>> tokenize("go", 8).tolist()  # BOS, then the bytes + 2
    [1, 105, 113]
    >>> policy = PiZeroPolicy.small(state_dim=4, act_dim=2, horizon=4, instruction="go")
    >>> policy.obs_dim, policy.latent_dim  # state only (blank image); 64 + the state's 4
    (4, 68)
    >>> obs = np.zeros((3, 4), np.float32)
    >>> noise = np.random.default_rng(0).standard_normal((3, 5, 4, 2), np.float32)
    >>> policy.sample(obs, noise).shape, policy.embed(obs).shape
    ((3, 5, 4, 2), (3, 68))
    >>> bool((policy.sample(obs, noise) == policy.sample(obs, noise)).all())
    True
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

_SETUP = "bash scripts/setup_vla.sh"
try:
    import torch
    from pi_zero_pytorch import PiZero, SigLIP
except ModuleNotFoundError as _err:
    raise ModuleNotFoundError(
        f"dice_rl.vla_pi0 needs pi-zero-pytorch and torch ({_err.name} is not installed). "
        f"They live in their own venv: run `{_SETUP}` and use .venv-vla/bin/python "
        "(pi-zero-pytorch needs numpy >= 2; this project's venv pins numpy < 2)",
        name=_err.name,
    ) from _err

from dice_rl.vla import (  # noqa: E402 - after the friendlier import error
    LatentPolicy,
    check_training,
    fit,
    train_mode,
)

__all__ = ["VOCAB_SIZE", "PackedObservation", "PiZeroPolicy", "pretrain_pi0", "tokenize"]

F32 = npt.NDArray[np.float32]
VOCAB_SIZE = 258
"""Token ids of `tokenize`: 0 padding (never produced), 1 BOS, 2..257 the bytes."""
PAD_ID, BOS_ID = 0, 1


def tokenize(text: str, max_len: int = 48) -> npt.NDArray[np.int64]:
    """Byte-level token ids of `text`: BOS (1), then each UTF-8 byte b as b + 2.

    Args:
        text: The instruction ("" gives BOS alone).
        max_len: At most this many ids (BOS included); longer text is cut.

    Returns:
        int64 [n], 1 <= n <= max_len.
    """
    if isinstance(max_len, bool) or not isinstance(max_len, int) or max_len < 1:
        raise ValueError(f"max_len: expected an integer >= 1, got {max_len!r}")
    ids = [BOS_ID, *(b + 2 for b in text.encode("utf-8"))]
    return np.array(ids[:max_len], dtype=np.int64)


class PiZeroPolicy(LatentPolicy):
    """A `dice_rl.vla.LatentPolicy` around a `pi_zero_pytorch.PiZero` (float32, no grad).

    See the module's docstring for the observation layout, the latent and the sampler.

    Args:
        model: The model. It needs a vision encoder (`vit`) that takes float [B, 3, H, W]
            images; its `dim_action_input` is the action length and its joint-state
            projection's input the state length.
        horizon: h, steps per chunk (the trajectory length sampled).
        image_shape: (H, W, 3) of the images the vision encoder takes.
        instruction: The language instruction of every observation (`tokenize`d).
        obs_image: Observation rows carry the image after the state (else a blank image).
        include_state: `embed` appends the joint state to the pooled prefix.
        steps: Points on the integration time grid, `linspace(0, 1, steps)` (as
            `PiZero.sample_actions(steps=...)`: steps - 1 solver steps).
        max_text_len: At most this many instruction tokens.
        device: Where the model runs.
    """

    def __init__(
        self,
        model: PiZero,
        *,
        horizon: int,
        image_shape: tuple[int, int, int],
        instruction: str = "",
        obs_image: bool = False,
        include_state: bool = True,
        steps: int = 10,
        max_text_len: int = 48,
        device: str | torch.device = "cpu",
    ) -> None:
        for name, value, low in (("horizon", horizon, 1), ("steps", steps, 2)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        if getattr(model, "vit", None) is None:
            raise ValueError(
                "model: expected a PiZero with a vision encoder (vit=...); this policy feeds "
                "it images"
            )
        shape = tuple(int(v) for v in image_shape)
        if len(shape) != 3 or shape[2] != 3 or min(shape) < 1:
            raise ValueError(f"image_shape: expected (H, W, 3), got {tuple(image_shape)}")
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.image_shape: tuple[int, int, int] = (shape[0], shape[1], shape[2])
        self.instruction = instruction
        self.token_ids = tokenize(instruction, max_text_len)
        """The instruction's token ids, int64 [n] (every row's language tokens)."""
        self.obs_image, self.include_state = bool(obs_image), bool(include_state)
        self.steps = steps
        self._horizon = horizon
        self.state_dim = int(model.to_joint_state_tokens.in_features)
        """Length of the joint state (the model's `dim_joint_state`)."""
        self.dim = int(model.dim)
        """Width of the model's prefix tokens (the pooled embedding's length)."""

    @classmethod
    def small(
        cls,
        state_dim: int,
        act_dim: int,
        horizon: int,
        *,
        image_size: int = 16,
        patch_size: int = 8,
        dim: int = 64,
        depth: int = 1,
        heads: int = 2,
        instruction: str = "",
        obs_image: bool = False,
        include_state: bool = True,
        steps: int = 6,
        seed: int | None = 0,
    ) -> PiZeroPolicy:
        """A small randomly initialised pi0 (CPU-sized: `dim` 64, one layer by default).

        A `SigLIP` vision encoder (square `image_size` images in `patch_size` patches, one
        layer, width `dim`) and a `PiZero` of width `dim`, `depth` layers, `heads` heads of
        `dim // heads`, over `VOCAB_SIZE` token ids, sampling on `steps` time points (6: five
        midpoint steps, ten velocity evaluations). With `seed` set the weights are drawn
        under `torch.manual_seed(seed)` (the caller's torch random state is left as it was).
        """
        if dim % heads:
            raise ValueError(f"dim: expected a multiple of heads = {heads}, got {dim}")
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(seed)
            vit = SigLIP(
                image_size=image_size, patch_size=patch_size, dim=dim, depth=1, heads=heads,
                mlp_dim=2 * dim,
            )  # fmt: skip
            model = PiZero(
                dim=dim, num_tokens=VOCAB_SIZE, dim_action_input=act_dim,
                dim_joint_state=state_dim, depth=depth, heads=heads, dim_head=dim // heads,
                vit=vit, vit_dim=dim, lm_pad_id=PAD_ID,
            )  # fmt: skip
        return cls(
            model, horizon=horizon, image_shape=(image_size, image_size, 3),
            instruction=instruction, obs_image=obs_image, include_state=include_state,
            steps=steps,
        )  # fmt: skip

    # -- LatentPolicy -------------------------------------------------------------------

    @property
    def latent_dim(self) -> int:
        """D: `dim`, plus `state_dim` with `include_state`."""
        return self.dim + (self.state_dim if self.include_state else 0)

    @property
    def horizon(self) -> int:
        """h: steps per chunk."""
        return self._horizon

    @property
    def act_dim(self) -> int:
        """A: action length (the model's `dim_action_input`)."""
        return int(self.model.dim_action_input)

    @property
    def obs_dim(self) -> int:
        """Length of an observation row: the state, then the image's H * W * 3 values."""
        h, w, c = self.image_shape
        return self.state_dim + (h * w * c if self.obs_image else 0)

    def pack_obs(self, state: npt.ArrayLike, image: npt.ArrayLike | None = None) -> F32:
        """Observation rows from states [S, state_dim] and images [S, H, W, 3] (0..255).

        `image` must be given exactly when `obs_image` is set.
        """
        rows = np.asarray(state, dtype=np.float32).reshape(-1, self.state_dim)
        if not self.obs_image:
            if image is not None:
                raise ValueError("image: this policy has obs_image=False (blank images)")
            return rows
        if image is None:
            raise ValueError("image: required, this policy has obs_image=True")
        pixels = np.asarray(image)
        want = (len(rows), *self.image_shape)
        if pixels.shape != want and pixels.shape != want[1:]:
            raise ValueError(f"image: expected shape {want} (S x H x W x 3), got {pixels.shape}")
        flat = pixels.reshape(len(rows), -1).astype(np.float32)
        return np.concatenate([rows, flat], axis=1)

    def inputs(self, obs: npt.ArrayLike) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The model's inputs for observation rows [S, obs_dim].

        Returns:
            `(images, token_ids, joint_state)`: float [S, 3, H, W] in [0, 1], int64
            [S, n] (the instruction's ids on every row), float [S, state_dim], as
            `PiZero.forward` / `sample_actions` take them.
        """
        rows = self._check_obs(obs)
        s = len(rows)
        state = torch.from_numpy(np.ascontiguousarray(rows[:, : self.state_dim]))
        h, w, c = self.image_shape
        if self.obs_image:
            pixels = np.ascontiguousarray(rows[:, self.state_dim :]).reshape(s, h, w, c)
            images = torch.from_numpy(pixels).permute(0, 3, 1, 2) / 255.0
        else:
            images = torch.zeros(s, c, h, w)
        tokens = torch.from_numpy(self.token_ids).expand(s, -1)
        return images.to(self.device), tokens.to(self.device), state.to(self.device)

    def embed(self, obs: npt.ArrayLike) -> F32:
        """Pooled prefix embedding [+ joint state]: float32 [S, latent_dim].

        The prefix (image and instruction tokens) runs through the model's layers as in
        its full forward (`forward_only_vision_language`); the tokens' hidden states after
        the final norm (captured there, the method returns only logits) are averaged.
        """
        images, tokens, state = self.inputs(obs)
        with torch.no_grad(), self._eval(), _capture(self.model.final_norm) as seen:
            self.model.forward_only_vision_language(images, tokens)
        pooled = seen[-1].float().mean(dim=1)
        if self.include_state:
            pooled = torch.cat([pooled, state.float()], dim=1)
        return pooled.cpu().numpy()

    def velocity(self, obs: npt.ArrayLike, x: npt.ArrayLike, t: float) -> F32:
        """The action expert's flow at time `t` for chunks x [S, K, h, A]: float32 [S, K, h, A].

        One uncached forward pass per call; `sample` integrates this field.
        """
        z = self._check_noise(obs, x, "x")
        s, k = z.shape[:2]
        images, tokens, state = self._repeat(self.inputs(obs), k)
        xt = torch.from_numpy(z).to(self.device).reshape(s * k, *z.shape[2:])
        with torch.no_grad(), self._eval():
            flow, _ = self.model.forward_with_reward_cfg(
                images, tokens, state, xt, times=torch.tensor(float(t), device=self.device)
            )
        return flow.float().reshape(z.shape).cpu().numpy()

    def sample(self, obs: npt.ArrayLike, noise: npt.ArrayLike) -> F32:
        """Base chunks float32 [S, K, h, A] integrated from noise of that shape.

        The model's integrator (`model.odeint_fn`) from x(0) = noise over
        `linspace(0, 1, steps)`, the prefix cached after the first evaluation: what
        `PiZero.sample_actions(..., steps=steps)` computes after drawing its own noise.
        """
        z = self._check_noise(obs, noise, "noise")
        s, k = z.shape[:2]
        images, tokens, state = self._repeat(self.inputs(obs), k)
        x0 = torch.from_numpy(z).to(self.device).reshape(s * k, *z.shape[2:])
        cache: list[Any] = [None]

        def flow(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            out, (kv, _) = self.model.forward_with_reward_cfg(
                images, tokens, state, x, times=t, cached_state_keys_values=(cache[0], None)
            )
            cache[0] = kv
            return out

        times = torch.linspace(0.0, 1.0, self.steps, device=self.device)
        with torch.no_grad(), self._eval():
            trajectory = self.model.odeint_fn(flow, x0, times)
        return trajectory[-1].float().reshape(z.shape).cpu().numpy()

    # -- helpers --------------------------------------------------------------------

    def _check_obs(self, obs: npt.ArrayLike) -> F32:
        rows = np.asarray(obs, dtype=np.float32)
        if rows.ndim != 2 or rows.shape[1] != self.obs_dim:
            layout = "state" + (" + H*W*3 image" if self.obs_image else "")
            raise ValueError(
                f"obs: expected shape (S, {self.obs_dim}) (S rows of {layout}), got {rows.shape}"
            )
        return rows

    def _check_noise(self, obs: npt.ArrayLike, noise: npt.ArrayLike, field: str) -> F32:
        z = np.array(noise, dtype=np.float32)  # a copy: torch warns on read-only arrays
        s = len(np.asarray(obs))
        want = (self.horizon, self.act_dim)
        if z.ndim != 4 or z.shape[0] != s or z.shape[2:] != want:
            raise ValueError(
                f"{field}: expected shape ({s}, K, {want[0]}, {want[1]}) (S observations x K "
                f"x horizon x act_dim), got {z.shape}"
            )
        return z

    @staticmethod
    def _repeat(tensors: Sequence[torch.Tensor], k: int) -> tuple[torch.Tensor, ...]:
        return tuple(t.repeat_interleave(k, dim=0) for t in tensors)

    def _eval(self) -> AbstractContextManager[None]:
        return train_mode(self.model, training=False)


def pretrain_pi0(
    policy: PiZeroPolicy,
    obs: npt.ArrayLike,
    action_chunks: npt.ArrayLike,
    *,
    steps: int = 1000,
    lr: float = 3e-4,
    batch_size: int = 64,
    seed: int = 0,
    callback: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Trains `policy.model` on demo chunks with pi-zero-pytorch's own flow loss, in place.

    Each step draws a batch of rows `(s, a)` and calls `PiZero.forward(images, tokens,
    state, a, return_language_loss=False)` in training mode: the package draws `eps ~
    N(0, I)` and a time `t` from the model's `sample_times_fn` (pi0's Beta schedule by
    default, `t = 0.999 (1 - u)`, `u ~ Beta(1.5, 1)`: weighted towards the noisy end),
    and regresses the action expert's flow at `x_t = (1 - t) eps + t a` onto `a - eps`
    (mean squared error, times the model's `flow_loss_weight`); Adam steps on every
    trainable parameter (the vision encoder and the transformer included). That is the
    field `sample` integrates: t = 0 the noise, t = 1 the chunk, the flow the velocity
    `forward_with_reward_cfg` returns. The language loss is left out (every row carries
    the same instruction, there is nothing to learn from it).

    Every random draw (batches, noise, times) happens under `torch.manual_seed(seed)`
    (the caller's torch random state is restored after), so the same seed, data and
    initial weights give the same weights on CPU. Each module's training flag is
    restored after.

    Args:
        policy: The policy whose model is trained.
        obs: Observation rows [N, obs_dim] (the policy's layout, `PiZeroPolicy.inputs`).
        action_chunks: Their chunks [N, horizon, act_dim] (`dice_rl.vla.demo_chunks`).
        steps: Gradient steps.
        lr: Adam learning rate.
        batch_size: Rows per step (at most N).
        seed: Seed of the batch, noise and time draws.
        callback: Called as `callback(step, loss)` after every step.

    Returns:
        The loss of every step.
    """
    rows = policy._check_obs(obs)  # batches become the model's inputs step by step
    a = torch.from_numpy(np.array(action_chunks, dtype=np.float32)).to(policy.device)
    check_training(steps, batch_size, torch.from_numpy(rows), a, (policy.horizon, policy.act_dim))

    def loss(idx: torch.Tensor) -> torch.Tensor:
        images, tokens, state = policy.inputs(rows[idx.numpy()])
        value, _ = policy.model(
            images, tokens, state, a[idx.to(policy.device)], return_language_loss=False
        )
        return value

    # The package draws its noise and times on the model's device: fork that generator too.
    dev = policy.device
    devices: list[int] = []
    if dev.type == "cuda":
        devices = [torch.cuda.current_device() if dev.index is None else dev.index]
    params = [p for p in policy.model.parameters() if p.requires_grad]
    with train_mode(policy.model, training=True):
        return fit(params, loss, len(rows), steps=steps, lr=lr, batch_size=batch_size,
                   seed=seed, callback=callback, devices=devices)  # fmt: skip


@contextmanager
def _capture(module: torch.nn.Module) -> Iterator[list[torch.Tensor]]:
    """Records `module`'s outputs while the block runs."""
    seen: list[torch.Tensor] = []

    def hook(_module: torch.nn.Module, _args: Any, out: torch.Tensor) -> None:
        seen.append(out)

    handle = module.register_forward_hook(hook)
    try:
        yield seen
    finally:
        handle.remove()


class PackedObservation(gym.ObservationWrapper):
    """An env with a `Dict` observation as `PiZeroPolicy` rows (a flat float32 `Box`).

    The observation's `state_key` entry ([state_dim]) and, with the policy's `obs_image`,
    its `image_key` entry (uint8 [H, W, 3]) become one row `policy.pack_obs(state, image)`;
    other entries are dropped.

    Args:
        env: An env whose observation space is a `gymnasium.spaces.Dict`.
        policy: The policy whose layout the rows follow.
        state_key: The joint state's key.
        image_key: The image's key.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        policy: PiZeroPolicy,
        *,
        state_key: str = "state",
        image_key: str = "image",
    ) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or state_key not in space.spaces:
            raise ValueError(
                f"env: expected a Dict observation space with {state_key!r}, got {space}"
            )
        if policy.obs_image and image_key not in space.spaces:
            raise ValueError(f"env: the policy takes images, the observation has no {image_key!r}")
        self.policy, self.state_key, self.image_key = policy, state_key, image_key
        low = np.full(policy.obs_dim, -np.inf, np.float32)
        high = np.full(policy.obs_dim, np.inf, np.float32)
        if policy.obs_image:
            low[policy.state_dim :], high[policy.state_dim :] = 0.0, 255.0
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)

    def observation(self, observation: dict[str, Any]) -> F32:
        """The row of one `Dict` observation."""
        image = observation[self.image_key] if self.policy.obs_image else None
        return self.policy.pack_obs(observation[self.state_key], image)[0]
