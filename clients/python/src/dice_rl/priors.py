"""Priors trained in PyTorch, brought to a dice agent (`dice-rl priors import`).

A dice agent's prior is frozen during finetuning, so it may as well be trained elsewhere.
Two ways in:

- **Native weights** (fastest: tiled sampling, bf16): a state dict of `ResMlpFlow`, this
  module's PyTorch twin of the server's `res_mlp` network (sinusoidal time embedding ->
  Linear -> GELU; `in_x(x) + in_obs(obs)`; blocks `h + down(GELU(up(LN(h + time(temb)))))`;
  `out(LN(h))`). `import_prior` writes it as `prior.safetensors` under the server's names
  and the agent loads it with `prior.weights`.
- **TorchScript** (any architecture): a scripted module whose `forward(t, obs, x)` takes
  `t` `[N]` in [0, 1], the normalised observations `obs` `[N, obs_dim]` and the normalised
  noisy chunk `x` `[N, h*A]` (steps major), float32, and returns the velocity (flow) or
  the noise estimate (diffusion; `t` is the DDPM timestep over
  `prior.diffusion_train_steps`, cosine schedule). The agent loads it with
  `prior.net = "torchscript"` and `prior.torchscript`.

Either way the prior works in the space of the normaliser it was trained with: min-max
bounds of observations and per-step actions mapped to [-1, 1]. `import_prior` writes them
as `normalizer.json` (`prior.normalizer`), so the agent uses them instead of fitting its own
on the uploaded demos. The imported folder's `prior.toml` holds the overrides;
`prior_overrides(folder)` reads them for `Agent.create`, and `dice-rl finetune --prior
FOLDER` passes them on.

The server integrates the network with its own sampler (forward Euler over
`prior.sample_steps` for flow, DDIM eta = 0 for diffusion), exactly as `euler_sample`
here does for a flow: the same latents give the same chunks (`noise=` on `Agent.act`).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

try:
    import torch
    from torch import nn
except ModuleNotFoundError as err:  # pragma: no cover - the message is the point
    raise ModuleNotFoundError(
        "dice_rl.priors needs PyTorch: pip install 'dice-rl[priors]'", name=err.name
    ) from None

from dice_rl.demos import _new_mode

__all__ = [
    "ResMlpFlow",
    "dice_state_dict",
    "euler_sample",
    "import_prior",
    "prior_overrides",
    "read_normalizer",
    "sinusoidal_embedding",
]


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """`[sin(1000 t f_i), cos(1000 t f_i)]`, `f_i = 10000^(-i / (dim/2))`: `[N]` -> `[N, dim]`.

    The server's time embedding, to the bit in float32.
    """
    half = dim // 2
    i = torch.arange(half, dtype=torch.float32, device=t.device)
    freqs = torch.exp(i * (-math.log(10000.0) / half)) * 1000.0
    args = t.to(torch.float32).unsqueeze(-1) * freqs.unsqueeze(0)
    return torch.cat([args.sin(), args.cos()], dim=-1)


class _Block(nn.Module):
    def __init__(self, width: int, hidden: int, time_dim: int) -> None:
        super().__init__()
        self.time = nn.Linear(time_dim, width)
        self.ln = nn.LayerNorm(width)
        self.up = nn.Linear(width, hidden)
        self.down = nn.Linear(hidden, width)

    def forward(self, h: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        u = self.ln(h + self.time(temb))
        return h + self.down(nn.functional.gelu(self.up(u)))


class ResMlpFlow(nn.Module):
    """The server's `res_mlp` prior network in PyTorch: `forward(t, obs, x) -> [N, h*A]`.

    Train it with any flow-matching (or DDPM) loss in the normalised space, then
    `import_prior` its state dict (or `torch.jit.script` it). Sizes are the `prior.*` keys
    of the same names; the authors' Can prior is `width=512, blocks=4, ffn_mult=4,
    time_dim=64` (about 8.6M parameters).
    """

    def __init__(
        self,
        obs_dim: int,
        chunk_dim: int,
        width: int = 512,
        blocks: int = 4,
        ffn_mult: int = 4,
        time_dim: int = 64,
    ) -> None:
        super().__init__()
        self.time_dim = time_dim
        self.time_mlp = nn.Linear(time_dim, time_dim)
        self.in_x = nn.Linear(chunk_dim, width)
        self.in_obs = nn.Linear(obs_dim, width, bias=False)
        self.blocks = nn.ModuleList(
            [_Block(width, ffn_mult * width, time_dim) for _ in range(blocks)]
        )
        self.out_ln = nn.LayerNorm(width)
        self.out = nn.Linear(width, chunk_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, t: torch.Tensor, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Velocity (or noise estimate) `[N, h*A]` at times `t` `[N]`."""
        temb = nn.functional.gelu(self.time_mlp(sinusoidal_embedding(t, self.time_dim)))
        h = self.in_x(x) + self.in_obs(obs)
        for block in self.blocks:
            h = block(h, temb)
        return self.out(self.out_ln(h))


def dice_state_dict(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A `ResMlpFlow` state dict under the server's variable names.

    `blocks.0.up.weight` becomes `prior.block0.up.weight`; values float32, contiguous.
    """
    out = {}
    for name, value in state.items():
        key = "prior." + re.sub(r"^blocks\.(\d+)\.", r"block\1.", name)
        out[key] = value.detach().to(torch.float32).contiguous().cpu()
    return out


def _resmlp_sizes(state: Mapping[str, torch.Tensor]) -> dict[str, int]:
    """Network sizes read off a `ResMlpFlow` state dict's shapes."""
    need = ("time_mlp.weight", "in_x.weight", "in_obs.weight", "out.weight")
    missing = [k for k in need if k not in state]
    if missing:
        raise ValueError(
            f"state dict: expected a ResMlpFlow layout (keys {', '.join(need)}, "
            f"blocks.<i>.{{time,ln,up,down}}.*), missing {', '.join(missing)}"
        )
    blocks = {int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k))}
    if not blocks:
        raise ValueError("state dict: expected blocks.<i>.* entries, got none")
    width, chunk = state["in_x.weight"].shape
    return {
        "width": int(width),
        "blocks": max(blocks) + 1,
        "ffn_mult": int(state["blocks.0.up.weight"].shape[0]) // int(width),
        "time_embed_dim": int(state["time_mlp.weight"].shape[0]),
        "obs_dim": int(state["in_obs.weight"].shape[1]),
        "chunk_dim": int(chunk),
    }


def _bounds(value: Any, field: str) -> list[float]:
    try:
        arr = np.asarray(value.cpu() if isinstance(value, torch.Tensor) else value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"{field}: expected a non-empty 1-D list of finite numbers, got {value!r}"
        ) from None
    if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
        raise ValueError(f"{field}: expected a non-empty 1-D list of finite numbers, got {arr!r}")
    return [float(v) for v in arr]


def read_normalizer(spec: Mapping[str, Any]) -> dict[str, dict[str, list[float]]]:
    """The server's normaliser layout, checked (equal lengths, lo <= hi).

    From `{"obs": {"lo", "hi"}, "act": {"lo", "hi"}}` or flat `obs_min`, `obs_max`,
    `action_min`, `action_max` (the usual PyTorch checkpoint keys).
    """
    if not isinstance(spec, Mapping):
        raise ValueError(
            "normalizer: expected {'obs': {'lo', 'hi'}, 'act': {'lo', 'hi'}} or a mapping with "
            f"obs_min, obs_max, action_min, action_max; got {type(spec).__name__} {spec!r}"
        )
    if "obs" in spec or "act" in spec:
        parts = []
        for what in ("obs", "act"):
            part = spec.get(what)
            if not isinstance(part, Mapping):
                raise ValueError(
                    f"normalizer {what}: expected {{'lo': [...], 'hi': [...]}}, got {part!r}"
                )
            for end in ("lo", "hi"):
                if end not in part:
                    raise ValueError(
                        f"normalizer {what}.{end}: expected a list of bounds, got none (keys "
                        f"{', '.join(map(str, part)) or 'none'})"
                    )
            parts.append((part["lo"], part["hi"]))
        (obs_lo, obs_hi), (act_lo, act_hi) = parts
    else:
        keys = ("obs_min", "obs_max", "action_min", "action_max")
        missing = [k for k in keys if k not in spec]
        if missing:
            raise ValueError(
                "normalizer: expected {'obs': {'lo', 'hi'}, 'act': {'lo', 'hi'}} or keys "
                f"{', '.join(keys)}; missing {', '.join(missing)}"
            )
        obs_lo, obs_hi, act_lo, act_hi = (spec[k] for k in keys)
    out = {}
    for what, lo, hi in (("obs", obs_lo, obs_hi), ("act", act_lo, act_hi)):
        lo_, hi_ = _bounds(lo, f"normalizer {what}.lo"), _bounds(hi, f"normalizer {what}.hi")
        if len(lo_) != len(hi_):
            raise ValueError(
                f"normalizer {what}: expected lo and hi of one length, got {len(lo_)} and "
                f"{len(hi_)}"
            )
        bad = [j for j, (a, b) in enumerate(zip(lo_, hi_, strict=True)) if a > b]
        if bad:
            raise ValueError(
                f"normalizer {what}[{bad[0]}]: expected lo <= hi, got {lo_[bad[0]]} > {hi_[bad[0]]}"
            )
        out[what] = {"lo": lo_, "hi": hi_}
    return out


def _check_new_folder(out: Path) -> None:
    """`out` must not exist or be an empty folder (`import_prior` never overwrites one)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out}: expected a new or empty folder, got a file")
    if any(out.iterdir()):
        raise FileExistsError(
            f"{out}: expected a new or empty folder, got one with files in it (remove it or "
            "choose another folder; it is never overwritten)"
        )


def _load_source(src: Path, trusted: bool) -> tuple[str, Any]:
    """('torchscript', path) for a scripted module, else ('state_dict', the loaded object).

    A state dict is read with `weights_only=True` (tensors, numbers, strings and containers:
    no code runs) unless `trusted`.
    """
    try:
        torch.jit.load(str(src), map_location="cpu")
        return "torchscript", src
    except RuntimeError:
        pass
    try:
        obj = torch.load(src, map_location="cpu", weights_only=not trusted)
    except Exception as err:
        hint = (
            ""
            if trusted
            else "; if it holds numpy arrays and you trust it, pass trusted=True (--trusted)"
        )
        raise ValueError(
            f"{src}: expected a TorchScript module or a torch.save'd state dict "
            f"({str(err).splitlines()[0]}){hint}"
        ) from None
    return "state_dict", obj


def import_prior(
    src: str | Path,
    out: str | Path,
    *,
    normalizer: Mapping[str, Any] | str | Path | None = None,
    kind: str = "flow",
    sample_steps: int | None = None,
    trusted: bool = False,
) -> dict[str, Any]:
    """Converts a prior trained in PyTorch into a folder a dice agent loads.

    Args:
        src: A TorchScript file (`torch.jit.save`), or a `torch.save`d `ResMlpFlow` state
            dict, bare or under `state_dict` / `model` / `ema`, with the normaliser under
            `normalizer` (either layout of `read_normalizer`) when `normalizer` is None.
        out: The folder to write (created; `prior.safetensors` or `prior.pt`,
            `normalizer.json`, `prior.toml`). It must not exist or be empty: an existing
            one with files in it is refused, never overwritten. Everything is written to a
            temporary folder next to it and renamed into place, so nothing is left in it
            when the input is bad.
        normalizer: The normalisation statistics (a mapping, or a JSON file); None: the
            checkpoint's own.
        kind: `flow` (the network is a velocity) or `diffusion` (a noise estimate).
        sample_steps: `prior.sample_steps` to record (None: the preset's).
        trusted: Read a state dict with `weights_only=False` (needed for numpy arrays in
            it; unpickling can run code, so only for files you trust).

    Returns:
        The `prior.*` overrides for `Agent.create` (also in `out/prior.toml`).

    Raises:
        FileExistsError: `out` is a file or a folder with files in it.
        ValueError: A bad source or normaliser (the message names the field, e.g.
            `normalizer obs.hi`, what was expected and what was given).
    """
    src, out = Path(src), Path(out)
    if kind not in ("flow", "diffusion"):
        raise ValueError(f"kind: expected 'flow' or 'diffusion', got {kind!r}")
    _check_new_folder(out)
    fmt, obj = _load_source(src, trusted)
    state: Mapping[str, torch.Tensor] | None = None
    if fmt == "state_dict":
        if not isinstance(obj, Mapping):
            raise ValueError(f"{src}: expected a state dict (a mapping), got {type(obj).__name__}")
        if normalizer is None:
            normalizer = obj.get("normalizer")
        for key in ("ema", "state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
        state = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if normalizer is None:
        raise ValueError(
            f"{src}: no normalisation statistics: pass normalizer= (or --normalizer FILE), "
            "or save them in the checkpoint under 'normalizer'"
        )
    if isinstance(normalizer, str | Path):
        try:
            normalizer = json.loads(Path(normalizer).read_text())
        except ValueError as err:
            raise ValueError(
                f"normalizer {normalizer}: expected a JSON object, got a file that is not "
                f"JSON ({err})"
            ) from None
    norm = read_normalizer(normalizer)
    sizes = None if state is None else _resmlp_sizes(state)
    if sizes is not None:
        if sizes["obs_dim"] != len(norm["obs"]["lo"]):
            raise ValueError(
                f"normalizer obs: expected {sizes['obs_dim']} bounds (the network's "
                f"obs_dim), got {len(norm['obs']['lo'])}"
            )
        act_dim, chunk_dim = len(norm["act"]["lo"]), sizes["chunk_dim"]
        if chunk_dim % act_dim:
            raise ValueError(
                f"normalizer act: expected act_dim bounds (a divisor of the network's "
                f"chunk_dim {chunk_dim} = task.horizon * task.act_dim), got {act_dim}"
            )
    overrides: dict[str, Any] = {"prior.kind": kind}
    if sample_steps is not None:
        overrides["prior.sample_steps"] = int(sample_steps)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        os.chmod(tmp, _new_mode(folder=True))
        if state is not None and sizes is not None:
            from safetensors.torch import save_file

            save_file(dice_state_dict(state), str(tmp / "prior.safetensors"))
            os.chmod(tmp / "prior.safetensors", _new_mode())
            overrides.update(
                {
                    "prior.net": "res_mlp",
                    "prior.weights": str((out / "prior.safetensors").resolve()),
                }
            )
            overrides.update(
                {f"prior.{k}": v for k, v in sizes.items() if k not in ("obs_dim", "chunk_dim")}
            )
        else:
            shutil.copyfile(src, tmp / "prior.pt")
            overrides.update(
                {"prior.net": "torchscript", "prior.torchscript": str((out / "prior.pt").resolve())}
            )
        overrides["prior.normalizer"] = str((out / "normalizer.json").resolve())
        (tmp / "normalizer.json").write_text(json.dumps(norm, indent=1))
        (tmp / "prior.toml").write_text(
            "# The config of an agent with this imported prior (`dice-rl priors import`).\n"
            "[prior]\n"
            + "".join(
                f"{k.removeprefix('prior.')} = {json.dumps(v)}\n" for k, v in overrides.items()
            )
        )
        _check_new_folder(out)
        if out.is_dir():
            out.rmdir()  # empty (an OSError if something was written there meanwhile)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return overrides


def prior_overrides(folder: str | Path) -> dict[str, Any]:
    """The overrides `import_prior` wrote to `folder/prior.toml`."""
    import tomllib

    path = Path(folder) / "prior.toml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not an imported prior (run `dice-rl priors import`)")
    table = tomllib.loads(path.read_text()).get("prior", {})
    return {f"prior.{k}": v for k, v in table.items()}


def euler_sample(
    net: nn.Module, obs: torch.Tensor, z: torch.Tensor, steps: int = 10
) -> torch.Tensor:
    """The server's flow sampler: forward Euler from `z` over `steps` uniform steps.

    `net(t, obs, x)` on normalised `obs` `[N, o]`, `z` `[N, h*A]`.
    """
    x, dt = z.to(torch.float32), 1.0 / steps
    with torch.no_grad():
        for i in range(steps):
            t = torch.full((x.shape[0],), i * dt, dtype=torch.float32)
            x = x + net(t, obs, x) * dt
    return x
