"""dice_rl: the Python client of the dice-rl DICE-RL service.

- `Agent`: create, pretrain, act (prior, residual, best-of-N), push, train, checkpoints;
  `Transition` + `Agent.push_transitions`: steps with every field named.
- `launch_server`: start a local `dice serve` process.
- `Credentials`: bearer token and TLS for servers with auth or TLS on.
- `VectorRunner` / `EnvRunner`: drive Gymnasium envs with an agent, whole chunks per episode.
- `StepPolicy`: one action per call for an env loop of your own (`act`, `observe`, `reset`).
- `serve_env` / `RemoteEnv`: any Gymnasium env as the Env service, and back.
- `save_episodes` / `load_episodes`: the demo file format.
- `GYM_IDS`: the Gymnasium ids registered on import (`gym.make("dice_rl/robosuite-lift-v0")`).
- `dice_rl.evaluation` (`evaluate_episodes`): fixed-seed evaluation, each episode's
  latents drawn from its seed, so outcomes do not depend on the number of envs.
- `dice_rl.vla` (imported on its own; needs torch): your own VLA or latent policy as an
  external prior (`LatentPolicy`, `TorchFlowPolicy`, `VlaRunner`); `dice_rl.vla_pi0` and
  `dice_rl.vla_openpi` (in `.venv-vla`): pi0-style models and openpi servers as that prior.

Example:
    >>> import dice_rl
    >>> issubclass(dice_rl.InvalidArgumentError, ValueError)
    True
"""

from dice_rl.client import (
    ActMode,
    ActResult,
    ActTimings,
    Agent,
    PretrainProgress,
    PushResult,
    Transition,
    UploadResult,
    list_checkpoints,
    server_info,
)
from dice_rl.credentials import Credentials
from dice_rl.demos import Episode, load_episodes, save_episodes
from dice_rl.env_server import EnvServer, RemoteEnv, ServerTls, serve_env
from dice_rl.envs import GYM_IDS  # importing dice_rl.envs registers the Gymnasium ids
from dice_rl.errors import (
    AlreadyExistsError,
    DeadlineExceededError,
    DiceError,
    FailedPreconditionError,
    InvalidArgumentError,
    NotFoundError,
    PermissionDeniedError,
    ResourceExhaustedError,
    UnauthenticatedError,
    UnavailableError,
)
from dice_rl.gym import EnvRunner, StepPolicy, VectorRunner
from dice_rl.server import Server, find_binary, launch_server
from dice_rl.tensor import box_from_spec, to_numpy, to_tensor

__version__ = "0.1.0"

# Submodules the docs name as `dice_rl.<module>.<name>` after a plain `import dice_rl`; each
# is imported on first use, since some need optional packages (torch, ray, a simulator).
_SUBMODULES = frozenset({
    "analyze", "evaluation", "experts", "extract", "finetune", "priors", "ray", "robomimic",
    "success", "tasks", "vla", "vla_openpi", "vla_pi0",
})  # fmt: skip


def __getattr__(name: str) -> object:
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "GYM_IDS",
    "ActMode",
    "ActResult",
    "ActTimings",
    "Agent",
    "AlreadyExistsError",
    "Credentials",
    "DeadlineExceededError",
    "DiceError",
    "EnvRunner",
    "EnvServer",
    "Episode",
    "FailedPreconditionError",
    "InvalidArgumentError",
    "NotFoundError",
    "PermissionDeniedError",
    "PretrainProgress",
    "PushResult",
    "RemoteEnv",
    "ResourceExhaustedError",
    "Server",
    "ServerTls",
    "StepPolicy",
    "Transition",
    "UnauthenticatedError",
    "UnavailableError",
    "UploadResult",
    "VectorRunner",
    "box_from_spec",
    "find_binary",
    "launch_server",
    "list_checkpoints",
    "load_episodes",
    "save_episodes",
    "serve_env",
    "server_info",
    "to_numpy",
    "to_tensor",
]
