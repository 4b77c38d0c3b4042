"""Starting and stopping the Rust agent server, `dice serve`, as a local subprocess.

`launch_server` / `Server` (with `find_binary`, `wait_for_health`, `read_listening_line`)
manage a `dice` process; nothing here serves anything from Python. Not to be confused with
`dice_rl.env_server` (a Gymnasium env served from this Python process as the Env service)
nor `dice_rl.serve_env` (that one's command line).

Example:
    >>> import dice_rl
    >>> with dice_rl.launch_server() as server:                      # doctest: +SKIP
    ...     dice_rl.server_info(server.address).presets[:2]
    ['default', 'lift']
"""

from __future__ import annotations

import importlib.util
import os
import queue
import re
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from dice_rl.credentials import Credentials, make_channel

__all__ = ["Server", "find_binary", "launch_server", "wait_for_health"]

_LISTENING = "listening on "


# Where the platform wheel puts the binary (`scripts/build_wheel.py`): inside the package,
# with an `$ORIGIN`-relative RUNPATH to the torch wheel's libraries in the same
# site-packages (`dice_rl/bin/dice` -> `../../torch/lib`).
PACKAGED_BINARY = Path(__file__).resolve().parent / "bin" / "dice"

# What to do when no binary is found; `find_binary` ends its error with it.
INSTALL_HINT = (
    "install the platform wheel, which ships it and brings torch==2.15.0: `pip install "
    "dice-rl` on Linux x86_64 from an index that has it, or `pip install "
    "dist/dice_rl-*-manylinux_*.whl` made in a checkout by `python scripts/build_wheel.py`; "
    "or build it from source in a checkout: `bash scripts/setup.sh` (a .venv with "
    "torch==2.15.0, then `LIBTORCH_USE_PYTORCH=1 cargo build --release --locked`), and pass "
    "binary= or set DICE_BIN to target/release/dice"
)


def _checkout_root() -> Path | None:
    """The repository root when this module runs from a checkout (editable install)."""
    here = Path(__file__).resolve()
    if len(here.parents) < 5 or here.parents[2].parts[-2:] != ("clients", "python"):
        return None
    # clients/python/src/dice_rl/server.py -> repository root.
    root = here.parents[4]
    return root if (root / "Cargo.toml").is_file() else None


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def find_binary(binary: str | os.PathLike[str] | None = None) -> Path:
    """The `dice` binary.

    Looks at `binary`, else `$DICE_BIN`, else the one the platform wheel installs in this
    package (`dice_rl/bin/dice`), else `$CARGO_TARGET_DIR/release/dice`, else
    `target/release/dice` of this checkout (an editable install), else `dice` on PATH.

    Raises:
        FileNotFoundError: None of them exists; the message lists where it looked and how
            to install or build the binary.
    """
    tried: list[str] = []
    candidates: list[str | os.PathLike[str]] = []
    if binary is not None:
        candidates.append(binary)
    elif os.environ.get("DICE_BIN"):
        candidates.append(os.environ["DICE_BIN"])
    else:
        candidates.append(PACKAGED_BINARY)
        if os.environ.get("CARGO_TARGET_DIR"):
            candidates.append(Path(os.environ["CARGO_TARGET_DIR"]) / "release" / "dice")
        root = _checkout_root()
        if root is not None:
            candidates.append(root / "target" / "release" / "dice")
        on_path = shutil.which("dice")
        if on_path:
            candidates.append(on_path)
    for c in candidates:
        path = Path(c)
        tried.append(str(path))
        if _is_executable(path):
            return path
    raise FileNotFoundError(f"dice binary not found (tried {', '.join(tried)}); {INSTALL_HINT}")


def binary_env(exe: Path, env: dict[str, str] | None = None) -> dict[str, str] | None:
    """The environment to run `exe` in: `env` (None: inherit), plus torch's libraries.

    The platform wheel's binary finds libtorch through its RUNPATH, `../../torch/lib`, which
    holds when torch is installed in the same site-packages as `dice_rl` (pip's usual
    layout). When it is elsewhere (a `--user` or `--target` install, a system torch), the
    folder of the importable torch is put first on `LD_LIBRARY_PATH`. Any other binary, or
    one that finds torch next to it, runs in `env` unchanged.
    """
    if exe != PACKAGED_BINARY or (exe.parent.parent.parent / "torch" / "lib").is_dir():
        return env
    spec = importlib.util.find_spec("torch")
    if spec is None or not spec.submodule_search_locations:
        return env
    lib = Path(next(iter(spec.submodule_search_locations))) / "lib"
    out = dict(os.environ if env is None else env)
    out["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (str(lib), out.get("LD_LIBRARY_PATH", "")) if p
    )
    return out


def wait_for_health(
    address: str,
    timeout: float = 30.0,
    service: str = "",
    credentials: Credentials | None = None,
) -> None:
    """Blocks until the gRPC health service at `address` reports SERVING.

    A server that is resuming its saved agents reports NOT_SERVING until they are back.

    Raises:
        TimeoutError: Not SERVING within `timeout` seconds.
    """
    deadline = time.monotonic() + timeout
    last: object = None
    with make_channel(address, credentials=credentials) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2.0)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
            except grpc.RpcError as err:
                last = err.code() if isinstance(err, grpc.Call) else err
            time.sleep(0.05)
    raise TimeoutError(f"{address}: not SERVING after {timeout}s (last: {last})")


def read_listening_line(
    proc: subprocess.Popen[str], timeout: float, what: str = "server"
) -> tuple[str, threading.Thread]:
    """Reads the `listening on HOST:PORT` line of `proc`.

    Returns the address and the thread that keeps draining its stdout afterwards (so the
    pipe never fills).

    Raises:
        ValueError: `proc` was started without `stdout=subprocess.PIPE`.
        RuntimeError: The process exited or printed something else first.
        TimeoutError: No line within `timeout` seconds.
    """
    (first,), thread = _read_lines(proc, timeout, what, 1)
    return _listening_address(first, what), thread


def _listening_address(line: str, what: str) -> str:
    """`HOST:PORT` of a `listening on HOST:PORT` line."""
    if not line.startswith(_LISTENING):
        raise RuntimeError(f"{what}: expected `listening on HOST:PORT`, got {line!r}")
    return line[len(_LISTENING) :].strip()


def _read_lines(
    proc: subprocess.Popen[str], timeout: float, what: str, n: int
) -> tuple[list[str], threading.Thread]:
    """The first `n` stdout lines of `proc`, and the thread that keeps draining it."""
    if proc.stdout is None:
        raise ValueError(
            f"{what}: proc.stdout: expected a pipe (start the process with "
            "stdout=subprocess.PIPE), got None"
        )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump(stream: IO[str]) -> None:
        for line in stream:
            lines.put(line)
        lines.put(None)

    thread = threading.Thread(target=pump, args=(proc.stdout,), daemon=True)
    thread.start()
    out = []
    deadline = time.monotonic() + timeout
    for _ in range(n):
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            raise TimeoutError(f"{what}: no `listening on` line after {timeout}s") from None
        if line is None:
            raise RuntimeError(f"{what} exited with {proc.wait()} before listening")
        out.append(line)
    return out, thread


class Server:
    """A running `dice serve` process; `close()` stops it (SIGTERM, then SIGKILL).

    Made by `launch_server`.

    Args:
        proc: The process.
        address: `127.0.0.1:PORT` it listens on.
        data_dir: Its data directory (checkpoints).
        tmp: A temporary data directory owned by this object, removed on close.
        metrics_url: `http://HOST:PORT` of its metrics and dashboard listener, when started
            with `--metrics-addr` (`/metrics`, `/`, `/api/history`).
    """

    def __init__(
        self,
        proc: subprocess.Popen[str],
        address: str,
        data_dir: Path,
        tmp: tempfile.TemporaryDirectory[str] | None = None,
        metrics_url: str | None = None,
    ) -> None:
        self.proc = proc
        self.address = address
        self.data_dir = data_dir
        self.metrics_url = metrics_url
        self._tmp = tmp

    @property
    def running(self) -> bool:
        """The process has not exited."""
        return self.proc.poll() is None

    def close(self, timeout: float = 10.0) -> int | None:
        """Stops the server; idempotent. Returns its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return self.proc.returncode

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Server(address={self.address!r}, pid={self.proc.pid}, running={self.running})"


def launch_server(
    data_dir: str | os.PathLike[str] | None = None,
    *,
    binary: str | os.PathLike[str] | None = None,
    extra_args: Sequence[str] = (),
    global_args: Sequence[str] = (),
    threads: int | None = 1,
    env: dict[str, str] | None = None,
    stderr: IO[str] | int | None = None,
    timeout: float = 60.0,
    resume: bool = False,
    credentials: Credentials | None = None,
) -> Server:
    """Starts `dice --threads 1 serve --addr 127.0.0.1:0`, waits until it is healthy.

    Args:
        data_dir: Data directory for checkpoints and durable agents (None: a temporary
            one, removed on close).
        binary: The `dice` binary (see `find_binary`).
        extra_args: More `serve` flags, e.g. `["--max-message-bytes", "65536"]`.
        global_args: Flags before the subcommand, e.g. `["--device", "cuda"]`.
        threads: libtorch intra-op threads, sent as `--threads N` before the subcommand
            unless `global_args` already has `--threads` (which then wins). The default,
            1, is the recommendation: with libtorch's unbounded default, 200 pretraining
            steps of the builtin task took 8-17 s instead of 0.7 s on a 2-core machine.
            Raise it only on a machine with cores to spare. 0: libtorch's default; None:
            no flag (the binary's default, also libtorch's).
        env: Environment of the process (None: inherit).
        stderr: Where its logs go (None: inherit).
        timeout: Seconds to wait for the `listening on` line and for health.
        resume: Rebuild the durable agents saved in `data_dir` (`--resume`).
        credentials: TLS material for the health check (a server with `[tls]`).

    Example:
        >>> with launch_server() as server:                          # doctest: +SKIP
        ...     server.running
        True
    """
    if threads is not None and (
        isinstance(threads, bool) or not isinstance(threads, int) or threads < 0
    ):
        raise ValueError(
            f"threads: expected an integer >= 0 (0: libtorch's default) or None, got {threads!r}"
        )
    exe = find_binary(binary)
    globals_ = list(global_args)
    has_threads = any(str(a).split("=")[0] == "--threads" for a in globals_)
    if threads is not None and not has_threads:
        globals_ = ["--threads", str(threads), *globals_]
    tmp = None
    if data_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="dice-data-")
        data_dir = tmp.name
    cmd = [
        str(exe), *globals_, "serve", "--addr", "127.0.0.1:0",
        "--resume" if resume else "--data-dir", os.fspath(data_dir), *extra_args,
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=stderr,
        stdin=subprocess.DEVNULL,
        text=True,
        env=binary_env(exe, env),
    )
    server = Server(proc, "", Path(data_dir), tmp)
    metrics = any(str(a).split("=")[0] == "--metrics-addr" for a in extra_args)
    what = " ".join(cmd)
    try:
        # With --metrics-addr, `dice serve` prints the metrics line right after `listening on`.
        lines, _ = _read_lines(proc, timeout, what, 2 if metrics else 1)
        server.address = _listening_address(lines[0], what)
        if metrics:
            found = re.match(r"metrics on (http://\S+)/metrics,", lines[1])
            if found is None:
                raise RuntimeError(f"{what}: expected `metrics on http://...`, got {lines[1]!r}")
            server.metrics_url = found[1]
        wait_for_health(server.address, timeout, credentials=credentials)
    except BaseException:
        server.close()
        raise
    return server
