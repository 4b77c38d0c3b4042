"""The command line `python -m dice_rl.serve_env` (`dice-serve-env`): serve a Gymnasium env.

A thin command line over `dice_rl.env_server.serve_env` (which does the serving): it
serves `gymnasium.make(--env-id)`, or the task env `dice_rl.tasks.make_env(--task)` (e.g.
`robosuite/lift`, `dm_control/reacher-easy`; checked before anything is built), at
`--addr`; a `Reset` after `Close` serves a fresh env built the same way. `GetSpec`'s
`max_episode_steps` is the step the env truncates at (a task adapter's `horizon`). LIBERO
tasks (`libero/libero_object/0`) are served from their own venv:
`.venv-libero/bin/python -m dice_rl.serve_env --task libero/...` (`scripts/setup_libero.sh`).
(`dice_rl.server` is unrelated: it starts the Rust agent server, `dice serve`, as a
subprocess.)

Prints exactly one line, ``listening on HOST:PORT`` (flushed), once serving, and stops on
SIGTERM or SIGINT. An env that cannot be built (`--env-id`, `--task`, `--kwarg`) or an
`--addr` that cannot be bound ends it with one line on stderr, ``serve_env: FLAG VALUE:
why``, and exit status 1. ``--token-env NAME`` (repeatable) requires the bearer token held
by that environment variable; ``--tls-cert/--tls-key`` (and ``--tls-client-ca``) serve TLS
only.

Example:
    .. code-block:: console

        $ python -m dice_rl.serve_env --env-id InvertedPendulum-v5 --addr 127.0.0.1:0
        listening on 127.0.0.1:40123
"""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
import threading
import types
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from dice_rl.env_server import EnvServer, ServerTls
from dice_rl.env_server import serve_env as _serve_env

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Runs the command line (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m dice_rl.serve_env", description="Serve a Gymnasium env as dice.v1.Env"
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--env-id", help="Gymnasium id, e.g. InvertedPendulum-v5")
    which.add_argument("--task", help="task id (dice_rl.tasks), e.g. dm_control/reacher-easy")
    parser.add_argument("--addr", default="127.0.0.1:0", help="host:port (port 0: any free one)")
    parser.add_argument(
        "--kwarg", action="append", default=[], metavar="KEY=VALUE",
        help="keyword argument of gymnasium.make or of the task's make_env (value parsed as "
        "Python literal when it can be)",
    )  # fmt: skip
    parser.add_argument(
        "--token-env", action="append", default=[], metavar="NAME",
        help="environment variable holding a bearer token that may call the env (repeatable)",
    )  # fmt: skip
    parser.add_argument("--tls-cert", help="PEM certificate chain: serve TLS only")
    parser.add_argument("--tls-key", help="PEM key of --tls-cert")
    parser.add_argument("--tls-client-ca", help="PEM CA: require client certificates it signed")
    args = parser.parse_args(argv)
    missing = [name for name in args.token_env if not os.environ.get(name)]
    if missing:
        parser.error(f"--token-env {missing[0]}: the variable is unset or empty")
    if (args.tls_cert is None) != (args.tls_key is None):
        parser.error("--tls-cert and --tls-key: give both or neither")
    tls = None
    if args.tls_cert:
        tls = ServerTls(
            certificate_chain=_read(args.tls_cert),
            private_key=_read(args.tls_key),
            client_ca=_read(args.tls_client_ca) if args.tls_client_ca else None,
        )
    tokens = [os.environ[name] for name in args.token_env]
    kwargs = dict(_kwarg(kv) for kv in args.kwarg)
    factory: Callable[[], gym.Env[Any, Any]]
    if args.task is not None:
        from dice_rl import tasks

        try:
            tasks.check_task(args.task, "--task")
        except (ValueError, ModuleNotFoundError) as err:
            parser.error(str(err))
        flag, env_id = "--task", args.task
        factory = functools.partial(tasks.make_env, args.task, **kwargs)
    else:
        flag, env_id = "--env-id", args.env_id
        factory = functools.partial(gym.make, args.env_id, **kwargs)
    try:
        env = factory()
    except (gym.error.Error, ModuleNotFoundError, ValueError, TypeError) as err:
        return _fail(f"{flag} {env_id}: {err}")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        server = _serve_env(env, args.addr, env_id=env_id, tokens=tokens, tls=tls, factory=factory)
    except TypeError as err:  # a space that is no Box
        env.close()
        return _fail(f"{flag} {env_id}: {err}")
    except OSError:
        env.close()
        return _fail(f"--addr {args.addr}: could not bind (in use, or not an address of this host)")
    print(f"listening on {server.address}", flush=True)
    while not stop.wait(0.5):
        pass
    server.stop(grace=1.0)
    server.env.close()
    return 0


def _fail(message: str) -> int:
    print(f"serve_env: {message}", file=sys.stderr, flush=True)
    return 1


def _read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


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
