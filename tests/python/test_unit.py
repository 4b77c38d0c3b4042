"""Fast pure-Python tests: tensors, demo files, errors, overrides, serve_env + RemoteEnv."""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import pickle
import signal
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import grpc
import gymnasium as gym
import numpy as np
import pytest
from google.protobuf.internal.encoder import _VarintBytes
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import dice_rl
from dice_rl.client import format_overrides
from dice_rl.demos import iter_episodes
from dice_rl.env_server import numeric_info
from dice_rl.errors import from_code
from dice_rl.pb import env_pb2, env_pb2_grpc, tensor_pb2
from dice_rl.tensor import box_from_spec, spec_from_box, to_numpy, to_tensor

# -- tensors ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("dtype", "wire"),
    [
        (np.float32, tensor_pb2.DTYPE_FLOAT32),
        (np.float64, tensor_pb2.DTYPE_FLOAT64),
        (np.int64, tensor_pb2.DTYPE_INT64),
        (np.int32, tensor_pb2.DTYPE_INT32),
        (np.uint8, tensor_pb2.DTYPE_UINT8),
        (np.bool_, tensor_pb2.DTYPE_BOOL),
    ],
)
def test_tensor_round_trips_every_dtype(dtype, wire):
    x = (np.arange(24) % 7).reshape(2, 3, 4).astype(dtype)
    t = to_tensor(x, dtype)
    assert t.dtype == wire
    assert list(t.shape) == [2, 3, 4]
    assert len(t.data) == x.size * np.dtype(dtype).itemsize
    y = to_numpy(t)
    assert y.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(y, x)


def test_decode_is_zero_copy_and_read_only():
    t = to_tensor(np.ones((3, 2)))
    y = to_numpy(t)
    assert not y.flags.writeable
    assert not y.flags.owndata  # a view of the message bytes
    with pytest.raises(ValueError):
        y[0, 0] = 2.0


def test_encode_converts_float64_and_layout():
    x = np.arange(6, dtype=np.float64).reshape(2, 3).T  # float64, Fortran order
    t = to_tensor(x)
    assert t.dtype == tensor_pb2.DTYPE_FLOAT32
    assert t.data == np.ascontiguousarray(x, dtype="<f4").tobytes()
    big = np.arange(4, dtype=">f4")
    assert to_tensor(big).data == np.arange(4, dtype="<f4").tobytes()
    scalar = to_tensor(2.5)
    assert list(scalar.shape) == [] and to_numpy(scalar) == np.float32(2.5)


def test_decode_refuses_wrong_byte_length_and_unspecified_dtype():
    t = tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=[2, 3], data=b"\0" * 20)
    with pytest.raises(ValueError, match="expected 24 bytes"):
        to_numpy(t)
    with pytest.raises(ValueError):
        to_numpy(tensor_pb2.Tensor(shape=[1], data=b"\0" * 4))


def test_box_from_spec_drops_batch_dims_and_fills_missing_bounds():
    spec = tensor_pb2.TensorSpec(
        name="chunks", dtype=1, shape=[-1, 4, 2], low=[-1.0] * 8, high=[2.0] * 8
    )
    box = box_from_spec(spec)
    assert box.shape == (4, 2) and box.dtype == np.float32
    assert np.all(box.low == -1.0) and np.all(box.high == 2.0)
    free = box_from_spec(tensor_pb2.TensorSpec(name="obs", dtype=1, shape=[-1, 6]))
    assert free.shape == (6,) and np.all(np.isinf(free.low)) and np.all(np.isinf(free.high))
    with pytest.raises(ValueError, match="low has 3 values"):
        box_from_spec(tensor_pb2.TensorSpec(name="x", dtype=1, shape=[2], low=[0, 0, 0]))


def test_spec_from_box_sends_only_finite_bounds():
    bounded = spec_from_box("action", spaces.Box(-3.0, 3.0, (2,), np.float32))
    assert list(bounded.low) == [-3.0, -3.0] and list(bounded.high) == [3.0, 3.0]
    unbounded = spec_from_box("obs", spaces.Box(-np.inf, np.inf, (4,), np.float64))
    assert list(unbounded.shape) == [4] and not unbounded.low and not unbounded.high
    assert unbounded.dtype == tensor_pb2.DTYPE_FLOAT32


# -- demo files ------------------------------------------------------------------------


def _episode(t: int, seed: int) -> dice_rl.Episode:
    rng = np.random.default_rng(seed)
    return dice_rl.Episode(
        obs=rng.normal(size=(t + 1, 6)),
        actions=rng.uniform(-1, 1, size=(t, 2)),
        rewards=np.eye(t)[-1],
        terminated=seed % 2 == 0,
    )


def test_demo_file_round_trip(tmp_path):
    episodes = [_episode(t, s) for s, t in enumerate([1, 5, 60, 300])]
    path = tmp_path / "demos.pb"
    assert dice_rl.save_episodes(path, episodes) == 4
    loaded = dice_rl.load_episodes(path)
    assert len(loaded) == 4
    for a, b in zip(episodes, loaded, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        assert a.terminated == b.terminated and b.obs.dtype == np.float32


def test_demo_file_is_varint_length_delimited(tmp_path):
    ep = _episode(700, 1)  # > 16 KiB: a three-byte length prefix
    path = tmp_path / "one.pb"
    dice_rl.save_episodes(path, [ep, ep.to_proto()])
    data = ep.to_proto().SerializeToString()
    record = _VarintBytes(len(data)) + data
    assert len(_VarintBytes(len(data))) == 3
    assert path.read_bytes() == record + record


def test_truncated_demo_file_is_refused(tmp_path):
    path = tmp_path / "cut.pb"
    dice_rl.save_episodes(path, [_episode(10, 0)])
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ValueError, match="runs past the end"):
        list(iter_episodes(path))


# -- errors and overrides --------------------------------------------------------------


def test_status_codes_map_to_python_exceptions():
    cases = {
        3: (dice_rl.InvalidArgumentError, ValueError),
        5: (dice_rl.NotFoundError, LookupError),
        9: (dice_rl.FailedPreconditionError, RuntimeError),
        8: (dice_rl.ResourceExhaustedError, RuntimeError),
        6: (dice_rl.AlreadyExistsError, ValueError),
        14: (dice_rl.UnavailableError, ConnectionError),
        4: (dice_rl.DeadlineExceededError, TimeoutError),
        16: (dice_rl.UnauthenticatedError, PermissionError),
        7: (dice_rl.PermissionDeniedError, PermissionError),
    }
    for code, (cls, builtin) in cases.items():
        err = from_code(code, "obs.shape: expected [-1, 6], got [1, 5]", "r1")
        assert type(err) is cls and isinstance(err, builtin)
        assert isinstance(err, dice_rl.DiceError) and err.code.value[0] == code
        assert "expected [-1, 6]" in str(err) and err.request_id == "r1"
        # Picklable, as a worker process sending it to its parent needs.
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is cls and back.code == err.code and str(back) == str(err)
        assert back.request_id == "r1"
    other = from_code(grpc.StatusCode.INTERNAL, "boom")
    assert type(other) is dice_rl.DiceError and other.code == grpc.StatusCode.INTERNAL


def test_overrides_are_written_as_toml():
    assert format_overrides({"seed": 3, "learner.reduction": "mean", "x.on": True}) == [
        "seed=3",
        'learner.reduction="mean"',
        "x.on=true",
    ]
    assert format_overrides(["a.b=1"]) == ["a.b=1"]
    assert format_overrides({"actor.hidden": np.array([64, 64])}) == ["actor.hidden=[64, 64]"]


# -- serve_env and RemoteEnv against each other ----------------------------------------


class LineEnv(gym.Env):
    """Walk along a line; success (`is_success`) and termination at x >= 3."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.steps = 0
        self.x = 0.0
        self.start = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.start = float(self.np_random.uniform(-1, 1))
        self.x = self.start
        return self._obs(), {"start": self.start}

    def step(self, action):
        self.steps += 1
        self.x += float(np.clip(action[0], -1, 1))
        done = self.x >= 3.0
        info = {"is_success": done, "x": np.float32(self.x), "vec": np.zeros(2), "tag": "a"}
        return self._obs(), float(done), done, False, info

    def _obs(self):
        return np.array([self.x, self.start], dtype=np.float32)


@pytest.fixture
def line_env():
    env = LineEnv()
    with dice_rl.serve_env(env, env_id="line") as server:
        remote = dice_rl.RemoteEnv(server.address)
        yield env, remote, server
        remote.close()


def test_remote_env_spaces_come_from_the_spec(line_env):
    _, remote, _ = line_env
    assert remote.env_spec.env_id == "line"
    assert remote.observation_space == spaces.Box(-10.0, 10.0, (2,), np.float32)
    assert remote.action_space == spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_remote_env_passes_the_gymnasium_checker(line_env):
    _, remote, _ = line_env
    check_env(remote, skip_render_check=True)


def test_remote_reset_is_seeded_and_infos_are_numeric(line_env):
    _, remote, _ = line_env
    obs_a, info_a = remote.reset(seed=7)
    obs_b, info_b = remote.reset(seed=7)
    obs_c, _ = remote.reset(seed=8)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.array_equal(obs_a, obs_c)
    assert info_a == info_b and set(info_a) == {"start", "success"}
    assert info_a["success"] is False


def test_step_chunk_stops_at_episode_end_and_reports_success(line_env):
    env, remote, _ = line_env
    remote.reset(seed=0)
    before = env.steps
    obs, rewards, terminated, truncated, info = remote.step_chunk(np.ones((10, 1)))
    executed = env.steps - before
    assert 3 <= executed <= 4 and obs.shape == (executed, 2) and rewards.shape == (executed,)
    assert terminated and not truncated and info["success"] is True
    assert rewards[-1] == 1.0 and np.all(rewards[:-1] == 0.0)
    assert info["x"] == pytest.approx(float(obs[-1, 0]))
    assert "vec" not in info and "tag" not in info
    with pytest.raises(dice_rl.FailedPreconditionError, match="Reset"):
        remote.step(np.zeros(1))


def test_env_service_refuses_malformed_actions(line_env):
    env, remote, server = line_env
    remote.reset(seed=0)
    stub = env_pb2_grpc.EnvStub(grpc.insecure_channel(server.address))
    bad = [
        (to_tensor(np.zeros((1, 1)), np.float64), "actions.dtype", "DTYPE_FLOAT32"),
        (to_tensor(np.zeros((1, 3))), "actions.shape", "[1, 3]"),
        (tensor_pb2.Tensor(dtype=1, shape=[2, 1], data=b"\0" * 4), "actions.data", "8 bytes"),
        (to_tensor(np.full((1, 1), np.nan)), "actions", "NaN"),
    ]
    for tensor, field, detail in bad:
        with pytest.raises(grpc.RpcError) as exc:
            stub.Step(env_pb2.StepRequest(actions=tensor))
        assert exc.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert field in exc.value.details() and detail in exc.value.details()
    assert env.steps == 0  # nothing was executed
    remote.step(np.zeros(1))
    assert env.steps == 1


def test_numeric_info_keeps_scalars_only():
    info = {"a": 1, "b": np.float64(2.5), "c": np.array([3.0]), "d": [1], "e": np.zeros(2)}
    assert numeric_info(info) == {"a": 1.0, "b": 2.5, "c": 3.0}


def test_serve_env_module_prints_listening_and_stops_on_sigterm():
    proc = subprocess.Popen(
        [sys.executable, "-m", "dice_rl.serve_env", "--env-id", "Pendulum-v1"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), line
        env = dice_rl.RemoteEnv(line.split()[-1])
        assert env.env_spec.env_id == "Pendulum-v1" and env.env_spec.max_episode_steps == 200
        obs, _ = env.reset(seed=0)
        assert obs.shape == (3,)
        env.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_env_stays_callable_after_importing_the_cli_module():
    importlib.import_module("dice_rl.serve_env")
    with dice_rl.serve_env(LineEnv()) as server:
        assert dice_rl.RemoteEnv(server.address).env_spec.action.shape == [1]
    server.stop()  # idempotent


@pytest.mark.parametrize(
    "module",
    [
        "client",
        "demos",
        "env_server",
        "errors",
        "pb",
        "tensor",
        "__init__",
        "tasks",
        "robomimic",
        "cli",
        "success",
    ],
)
def test_docstring_examples_run(module):
    mod = importlib.import_module("dice_rl" if module == "__init__" else f"dice_rl.{module}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
    assert result.attempted > 0 or module in ("errors",)


def test_find_binary_prefers_dice_bin_then_cargo_target_dir(tmp_path, monkeypatch):
    from dice_rl.server import find_binary

    fake = tmp_path / "target" / "release" / "dice"
    fake.parent.mkdir(parents=True)
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.delenv("DICE_BIN", raising=False)
    monkeypatch.setenv("CARGO_TARGET_DIR", str(tmp_path / "target"))
    assert find_binary() == fake
    monkeypatch.setenv("DICE_BIN", str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="missing"):
        find_binary()


def fake_binary(path):
    path.parent.mkdir(parents=True)
    path.write_text("#!/bin/sh\n")
    path.chmod(0o755)
    return path


def test_find_binary_prefers_the_platform_wheels_binary_after_dice_bin(tmp_path, monkeypatch):
    # An installed platform wheel has site-packages/dice_rl/bin/dice: it wins over
    # CARGO_TARGET_DIR and PATH, and DICE_BIN over it.
    from dice_rl import server

    packaged = fake_binary(tmp_path / "site" / "dice_rl" / "bin" / "dice")
    other = fake_binary(tmp_path / "target" / "release" / "dice")
    monkeypatch.setattr(server, "PACKAGED_BINARY", packaged)
    monkeypatch.delenv("DICE_BIN", raising=False)
    monkeypatch.setenv("CARGO_TARGET_DIR", str(tmp_path / "target"))
    assert server.find_binary() == packaged
    monkeypatch.setenv("DICE_BIN", str(other))
    assert server.find_binary() == other


def test_find_binary_says_how_to_install_or_build_the_binary(tmp_path, monkeypatch):
    # No binary anywhere (a pure-Python install outside a checkout): the message lists
    # where it looked, the platform wheel and the build commands.
    from dice_rl import server

    monkeypatch.setattr(server, "PACKAGED_BINARY", tmp_path / "dice_rl" / "bin" / "dice")
    monkeypatch.setattr(server, "_checkout_root", lambda: None)
    monkeypatch.delenv("DICE_BIN", raising=False)
    monkeypatch.delenv("CARGO_TARGET_DIR", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(FileNotFoundError) as err:
        server.find_binary()
    message = str(err.value)
    assert f"tried {tmp_path / 'dice_rl' / 'bin' / 'dice'}); install" in message
    for part in (
        "`pip install dice-rl`",
        "python scripts/build_wheel.py",
        "bash scripts/setup.sh",
        "LIBTORCH_USE_PYTORCH=1 cargo build --release --locked",
        "DICE_BIN",
    ):
        assert part in message, part


def test_binary_env_points_the_packaged_binary_at_a_torch_installed_elsewhere(
    tmp_path, monkeypatch
):
    # The RUNPATH finds site-packages/torch/lib next to dice_rl; when torch is not there,
    # the importable torch's lib folder goes first on LD_LIBRARY_PATH.
    from dice_rl import server

    packaged = fake_binary(tmp_path / "site" / "dice_rl" / "bin" / "dice")
    monkeypatch.setattr(server, "PACKAGED_BINARY", packaged)
    env = server.binary_env(packaged, {"LD_LIBRARY_PATH": "/x"})
    assert env is not None
    spec = importlib.util.find_spec("torch")  # the dev venv's, not imported
    assert spec is not None and spec.submodule_search_locations
    torch_lib = str(Path(next(iter(spec.submodule_search_locations))) / "lib")
    assert env["LD_LIBRARY_PATH"] == f"{torch_lib}:/x"
    (tmp_path / "site" / "torch" / "lib").mkdir(parents=True)
    assert server.binary_env(packaged, {"A": "1"}) == {"A": "1"}
    assert server.binary_env(tmp_path / "other", None) is None


def test_read_listening_line_refuses_a_process_without_a_stdout_pipe():
    # A ValueError naming the field, what it expects and what it got (an assert would
    # vanish under `python -O`).
    from dice_rl.server import read_listening_line

    no_pipe = types.SimpleNamespace(stdout=None)
    with pytest.raises(
        ValueError, match=r"^dice serve-env: proc\.stdout: expected a pipe .*got None$"
    ):
        read_listening_line(no_pipe, 1.0, "dice serve-env")  # type: ignore[arg-type]


def test_vector_runner_run_needs_a_count():
    agent = types.SimpleNamespace(obs_dim=3, act_dim=1, horizon=2)  # no call reaches it
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")])
    try:
        runner = dice_rl.VectorRunner(envs, agent)  # type: ignore[arg-type]
        with pytest.raises(
            ValueError, match=r"num_chunks / num_episodes: expected .*got both None"
        ):
            runner.run()
    finally:
        envs.close()


def test_success_has_one_definition_used_everywhere():
    from dice_rl import cli, env_server, expert_rollout, success

    assert env_server.is_success is success.is_success  # the old import path still works
    assert cli.rollout is expert_rollout.rollout
    infos = {"success": np.array([0, 1, 0]), "is_success": np.array([1, 0, 0])}
    infos["_is_success"] = np.array([False, True, True])
    assert success.vector_success(infos, 3).tolist() == [False, True, False]
    for i in range(3):
        one = {k: infos[k][i] for k in success.SUCCESS_KEYS if infos.get(f"_{k}", [True] * 3)[i]}
        assert success.is_success(one) == success.vector_success(infos, 3)[i]


def test_finetune_does_not_import_the_cli():
    # cli -> finetune -> expert_rollout, one way: importing finetune alone leaves cli out.
    code = "import sys, dice_rl.finetune; assert 'dice_rl.cli' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_credentials_never_print_the_token_and_read_pem_files(tmp_path, monkeypatch):
    ca = tmp_path / "ca.pem"
    ca.write_bytes(b"-----BEGIN CERTIFICATE-----\n")
    creds = dice_rl.Credentials.from_files(token="s3cret-0123456789", ca=ca)
    assert creds.uses_tls and creds.root_certificates == ca.read_bytes()
    assert "s3cret" not in repr(creds) and "<redacted>" in repr(creds)
    assert not dice_rl.Credentials(token="t").uses_tls
    with pytest.raises(ValueError, match="cert and key"):
        dice_rl.Credentials.from_files(cert=ca)
    for var in ("DICE_TOKEN", "DICE_TLS_CA", "DICE_TLS_CERT", "DICE_TLS_KEY"):
        monkeypatch.delenv(var, raising=False)
    assert dice_rl.Credentials.from_env() is None
    monkeypatch.setenv("DICE_TOKEN", "from-env-0123456789")
    env = dice_rl.Credentials.from_env()
    assert env is not None and env.token == "from-env-0123456789" and not env.uses_tls


def test_the_documented_submodules_are_attributes_after_a_plain_import() -> None:
    # A fresh interpreter: in this one, other tests have imported the submodules already.
    code = (
        "import sys, dice_rl\n"
        "assert 'dice_rl.priors' not in sys.modules\n"
        "print(dice_rl.tasks.make_env.__name__, dice_rl.priors.prior_overrides.__name__,"
        " dice_rl.evaluation.episode_noise.__name__)\n"
        "try:\n    dice_rl.no_such_thing\nexcept AttributeError as e:\n    print(e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert out == [
        "make_env prior_overrides episode_noise",
        "module 'dice_rl' has no attribute 'no_such_thing'",
    ]
