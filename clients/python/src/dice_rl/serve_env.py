"""`python -m dice_rl.serve_env --env-id ID --addr ADDR`: serve a Gymnasium env.

Prints exactly one line, ``listening on HOST:PORT`` (flushed), once serving, and stops on
SIGTERM or SIGINT.

Example:
    .. code-block:: console

        $ python -m dice_rl.serve_env --env-id InvertedPendulum-v5 --addr 127.0.0.1:0
        listening on 127.0.0.1:40123
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import types
from typing import Any

import gymnasium as gym

from dice_rl.env_server import EnvServer
from dice_rl.env_server import serve_env as _serve_env

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Runs the command line (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m dice_rl.serve_env", description="Serve a Gymnasium env as dice.v1.Env"
    )
    parser.add_argument("--env-id", required=True, help="Gymnasium id, e.g. InvertedPendulum-v5")
    parser.add_argument("--addr", default="127.0.0.1:0", help="host:port (port 0: any free one)")
    parser.add_argument(
        "--kwarg", action="append", default=[], metavar="KEY=VALUE",
        help="keyword argument of gymnasium.make (value parsed as Python literal when it can be)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    env = gym.make(args.env_id, **dict(_kwarg(kv) for kv in args.kwarg))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    server = _serve_env(env, args.addr, env_id=args.env_id)
    print(f"listening on {server.address}", flush=True)
    while not stop.wait(0.5):
        pass
    server.stop(grace=1.0)
    env.close()
    return 0


def _kwarg(kv: str) -> tuple[str, Any]:
    import ast

    key, _, raw = kv.partition("=")
    try:
        return key, ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return key, raw


class _CallableModule(types.ModuleType):
    """A module that calls `env_server.serve_env` when called.

    Importing this module rebinds the attribute `dice_rl.serve_env` to it; staying callable
    as the function `dice_rl.serve_env(env, ...)` keeps that rebinding harmless.
    """

    def __call__(self, *args: Any, **kwargs: Any) -> EnvServer:
        return _serve_env(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule

if __name__ == "__main__":
    sys.exit(main())
