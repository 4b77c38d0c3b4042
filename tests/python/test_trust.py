"""A service people can trust: durable replay, resume, graceful shutdown, damaged files,
limits, and the Python client's token and TLS support, all against the real `dice serve`.

The crash test kills the server with SIGKILL while clients push and the background
learner trains, restarts it with `--resume`, re-sends the pushes that got no reply (as a
real client would), and checks that every acknowledged step is stored exactly once.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import re
import signal
import struct
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

import dice_rl

from conftest import CHILD_ENV, GLOBAL_ARGS, SMALL, dice_binary, start_server

OBS, ACT = 6, 2  # the builtin task
STEPS = 600  # a Train call long enough to be in flight when SIGTERM arrives
DURABLE = '[durability]\nenabled = true\nfsync = "{fsync}"\nsnapshot_every_s = {every}\n'


def config(tmp: Path, text: str) -> str:
    path = tmp / "server.toml"
    path.write_text(text)
    return str(path)


@dataclass
class Pusher:
    """One client pushing synthetic episodes; remembers what the server acknowledged."""

    agent: dice_rl.Agent
    env_id: int
    rng: np.random.Generator
    acked: list[tuple[int, dict[str, np.ndarray]]] = field(default_factory=list)
    pending: tuple[int, dict[str, np.ndarray]] | None = None
    step_in_episode: int = 0

    def batch(self, n: int, episode_len: int) -> dict[str, np.ndarray]:
        ends = []
        for _ in range(n):
            self.step_in_episode += 1
            ends.append(self.step_in_episode == episode_len)
            if ends[-1]:
                self.step_in_episode = 0
        term = np.array(ends)
        return {
            "env_ids": np.full(n, self.env_id),
            "obs": self.rng.normal(size=(n, OBS)).astype(np.float32),
            "actions": self.rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32),
            "rewards": term.astype(np.float32),
            "terminated": term,
            "truncated": np.zeros(n, dtype=bool),
            "next_obs": self.rng.normal(size=(n, OBS)).astype(np.float32),
        }

    def run(self, stop: threading.Event, episode_len: int) -> None:
        while not stop.is_set():
            data = self.batch(3, episode_len)
            seq = self.agent.next_seq
            try:
                self.agent.push(**data)
            except Exception:  # the server died mid-push: no reply, maybe stored
                self.pending = (seq, data)
                return
            self.acked.append((seq, data))


def expected_counts(pushers: list[Pusher]) -> dict[str, int]:
    steps = episodes = finished = 0
    for p in pushers:
        env_steps = 0
        since_end = 0
        for _, b in p.acked:
            for t in b["terminated"]:
                env_steps += 1
                since_end += 1
                if t:
                    episodes += 1
                    finished += since_end
                    since_end = 0
        steps += env_steps
    return {
        "env_steps": steps,
        "episodes": episodes,
        "online": finished,
        "staged": steps - finished,
    }


def pretrained(address: str, demos: list[dice_rl.Episode], **kw: object) -> dice_rl.Agent:
    a = dice_rl.Agent.create(
        address, "builtin", {**SMALL, "learner.learning_starts": 0}, agent_id="durable", **kw
    )
    a.upload_demos(demos)
    a.pretrain(progress=False)
    return a


def snapshots(data: Path, agent: str = "durable") -> list[Path]:
    return sorted((data / "durable" / agent / "snapshots").glob("[0-9]*"))


def snapshot_grad_steps(data: Path) -> int:
    """Gradient steps in the newest complete snapshot (0 when there is none)."""
    for snap in reversed(snapshots(data)):
        try:
            return int(json.loads((snap / "manifest.json").read_text())["counters"]["grad_steps"])
        except (OSError, ValueError):  # replaced while we read it
            continue
    return 0


def test_kill_9_during_training_then_resume_stores_every_acked_push_exactly_once(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    data = tmp_path / "data"
    cfg = config(tmp_path, DURABLE.format(fsync="always", every=1))
    server = start_server(data, "--config", cfg)
    agent = pretrained(server.address, demos, background_training=True)
    pushers = [
        Pusher(dice_rl.Agent(server.address, "durable"), env_id=i, rng=np.random.default_rng(i))
        for i in range(3)
    ]
    stop = threading.Event()
    threads = [threading.Thread(target=p.run, args=(stop, 7)) for p in pushers]
    for t in threads:
        t.start()
    # Run until a periodic snapshot holds some training and more pushes are logged after it.
    deadline = time.monotonic() + 90
    saved = 0
    while time.monotonic() < deadline:
        saved = snapshot_grad_steps(data)
        if saved > 0 and sum(len(p.acked) for p in pushers) > 60:
            break
        time.sleep(0.2)
    assert saved > 0, "a periodic snapshot with training in it"
    # Kill once a push was acknowledged after the newest snapshot, so the resume must replay
    # log records (the rate limiter can hold pushes for a while when the learner lags).
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        newest, acked = snapshots(data)[-1], sum(len(p.acked) for p in pushers)
        time.sleep(0.3)
        if sum(len(p.acked) for p in pushers) > acked and snapshots(data)[-1] == newest:
            break
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=30)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    server.close()
    agent.close()
    assert sum(len(p.acked) for p in pushers) > 60

    resumed = start_server(data, "--config", cfg, resume=True, log=tmp_path / "resume.log")
    try:
        # The unanswered pushes are re-sent with their original numbers; the last acked
        # one is re-sent too and must come back as a duplicate.
        def resend(p: Pusher, seq: int, b: dict[str, np.ndarray]) -> dice_rl.PushResult:
            client = dice_rl.Agent(
                resumed.address, "durable", session=p.agent.session, next_seq=seq
            )
            try:
                return client.push(**b)
            finally:
                client.close()

        for p in pushers:
            if p.pending is not None:
                resend(p, *p.pending)
                p.acked.append(p.pending)
            assert resend(p, *p.acked[-1]).duplicate, "a re-sent acknowledged push is stored once"
        # The resume used a periodic snapshot plus the log records after it.
        line = next(x for x in (tmp_path / "resume.log").read_text().splitlines() if "resumed" in x)
        m = re.search(r"snapshot (\S+) \+ (\d+) log records", line)
        assert m and int(m.group(2)) > 0 and not m.group(1).endswith("00000000000000000001"), line
        print(line, [len(p.acked) for p in pushers], [p.pending is not None for p in pushers])
        after = dice_rl.Agent(resumed.address, "durable")
        stats = after.stats()
        want = expected_counts(pushers)
        assert stats.counters.env_steps == want["env_steps"]
        assert stats.pushed_steps == want["env_steps"]
        assert stats.counters.episodes == want["episodes"]
        assert stats.online_transitions == want["online"]
        assert stats.staged_steps == want["staged"]
        # Training continues from the saved counters.
        g0 = stats.counters.grad_steps
        assert g0 >= saved
        assert after.describe().background_training
        p = Pusher(after, env_id=9, rng=np.random.default_rng(9))
        for _ in range(20):
            after.push(**p.batch(4, 8))
        t0 = time.monotonic()
        while after.stats().counters.grad_steps <= g0 and time.monotonic() - t0 < 30:
            time.sleep(0.1)
        assert after.stats().counters.grad_steps > g0
        assert after.act(np.zeros((1, OBS), np.float32)).chunks.shape == (1, 4, ACT)
        after.close()
    finally:
        assert resumed.close() == 0


def test_sigterm_drains_in_flight_work_snapshots_and_exits_0(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    data = tmp_path / "data"
    cfg = config(
        tmp_path,
        DURABLE.format(fsync="interval", every=0) + "\n[shutdown]\ndrain_timeout_s = 300\n",
    )
    server = start_server(data, "--config", cfg)
    agent = pretrained(server.address, demos)
    result: dict[str, dict] = {}

    def train() -> None:
        result["train"] = agent.train(STEPS)

    worker = threading.Thread(target=train)
    worker.start()
    time.sleep(1.0)  # the Train call is in flight
    server.proc.send_signal(signal.SIGTERM)
    seen = set()
    refused = None
    with grpc.insecure_channel(server.address) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        t0 = time.monotonic()
        while worker.is_alive() and time.monotonic() - t0 < 60:
            try:
                seen.add(health.Check(health_pb2.HealthCheckRequest(), timeout=2).status)
                agent.describe()
            except dice_rl.DiceError as err:
                refused = err
            except grpc.RpcError:
                pass
            time.sleep(0.05)
    worker.join(timeout=60)
    assert server.proc.wait(timeout=60) == 0
    assert result["train"]["steps"] == STEPS, "the in-flight Train call finished"
    assert health_pb2.HealthCheckResponse.NOT_SERVING in seen
    assert refused is not None and refused.code == grpc.StatusCode.UNAVAILABLE
    assert "shutting down" in str(refused)
    final = snapshots(data)[-1]
    manifest = json.loads((final / "manifest.json").read_text())
    assert manifest["counters"]["grad_steps"] == result["train"]["grad_steps"]
    agent.close()
    server.close()
    # The final snapshot is what a resume starts from.
    with start_server(data, "--config", cfg, resume=True) as again:
        a = dice_rl.Agent(again.address, "durable")
        assert a.stats().counters.grad_steps == result["train"]["grad_steps"]
        a.close()


def wal_records(path: Path) -> list[tuple[int, int]]:
    """(offset, total length) of each record in a log segment."""
    raw = path.read_bytes()
    assert raw[:8] == b"DICEWAL1"
    out, at = [], 8
    while at < len(raw):
        (length,) = struct.unpack_from("<I", raw, at)
        out.append((at, 17 + length))
        at += 17 + length
    return out


def test_damaged_log_and_snapshot_are_reported_and_recovery_keeps_what_precedes(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    data = tmp_path / "data"
    cfg = config(tmp_path, DURABLE.format(fsync="never", every=0))
    server = start_server(data, "--config", cfg)
    agent = pretrained(server.address, demos)
    p = Pusher(agent, env_id=0, rng=np.random.default_rng(0))
    for _ in range(10):
        agent.push(**p.batch(2, 5))
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=30)
    server.close()
    agent.close()
    (segment,) = (data / "durable" / "durable" / "wal").glob("*.wal")
    records = wal_records(segment)
    assert len(records) == 11  # the demo upload, then ten pushes

    # A torn last record (a crash mid-write): the nine pushes before it are kept.
    off, length = records[-1]
    with segment.open("r+b") as f:
        f.truncate(off + length // 2)
    log = tmp_path / "resume1.log"
    with start_server(data, "--config", cfg, resume=True, log=log) as s:
        a = dice_rl.Agent(s.address, "durable")
        assert a.stats().counters.env_steps == 18
        a.close()
    text = log.read_text()
    assert str(segment) in text and "torn" in text, text[-2000:]
    assert segment.stat().st_size == off  # cut at the damage; appends continue cleanly

    # A flipped byte in push 5 (record 5): pushes 1-4 and the final snapshot survive?
    # The clean shutdown above wrote a snapshot covering everything, so damage the log
    # *and* that snapshot: recovery falls back to the pretraining snapshot and the log.
    final = snapshots(data)[-1]
    weights = final / "actor.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    weights.write_bytes(bytes(raw))
    off5, _ = wal_records(segment)[5]
    raw = bytearray(segment.read_bytes())
    raw[off5 + 20] ^= 0xFF
    segment.write_bytes(bytes(raw))
    log = tmp_path / "resume2.log"
    with start_server(data, "--config", cfg, resume=True, log=log) as s:
        a = dice_rl.Agent(s.address, "durable")
        assert a.stats().counters.env_steps == 8  # pushes 1-4
        a.close()
    text = log.read_text()
    assert str(weights) in text and "CRC-32" in text, text[-2000:]
    assert str(segment) in text and "checksum" in text, text[-2000:]


def test_resume_refuses_a_data_dir_in_use_and_deleted_agents_stay_deleted(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    data = tmp_path / "data"
    cfg = config(tmp_path, DURABLE.format(fsync="never", every=0))
    with start_server(data, "--config", cfg) as server:
        pretrained(server.address, demos).close()
        gone = dice_rl.Agent.create(server.address, "builtin", SMALL, agent_id="gone")
        assert (data / "durable" / "gone" / "agent.json").exists()
        gone.delete()
        assert not (data / "durable" / "gone").exists()
    cmd = [str(dice_binary()), "serve", "--addr", "127.0.0.1:0", "--data-dir", str(data)]
    proc = subprocess.run(
        [*cmd, "--config", cfg], capture_output=True, text=True, env=CHILD_ENV, timeout=60
    )
    assert proc.returncode != 0 and "--resume" in proc.stderr, proc.stderr
    with start_server(data, "--config", cfg, resume=True) as server:
        ids = [a.agent_id for a in _list_agents(server.address)]
        assert "durable" in ids and "gone" not in ids


def _list_agents(address: str) -> list:
    from dice_rl._proto.dice.v1 import agent_pb2, agent_pb2_grpc

    with grpc.insecure_channel(address) as ch:
        return list(agent_pb2_grpc.AgentStub(ch).ListAgents(agent_pb2.ListAgentsRequest()).agents)


# -- token and TLS from Python ----------------------------------------------------------


def make_pki(tmp: Path) -> dict[str, Path]:
    """A CA, a server certificate for localhost / 127.0.0.1 and a client certificate."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("dice test CA"))
        .issuer_name(name("dice test CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )

    def leaf(cn: str, sans: list[x509.GeneralName], usage: x509.ObjectIdentifier) -> tuple:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(name(cn))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        )
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        return cert.public_bytes(serialization.Encoding.PEM), key_pem(key)

    server = leaf(
        "localhost",
        [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))],
        ExtendedKeyUsageOID.SERVER_AUTH,
    )
    client = leaf("dice-client", [x509.DNSName("dice-client")], ExtendedKeyUsageOID.CLIENT_AUTH)
    files = {
        "ca": ca.public_bytes(serialization.Encoding.PEM),
        "server_cert": server[0],
        "server_key": server[1],
        "client_cert": client[0],
        "client_key": client[1],
    }
    out = {}
    for k, v in files.items():
        out[k] = tmp / f"{k}.pem"
        out[k].write_bytes(v)
    return out


def test_python_client_speaks_tls_and_sends_its_token(tmp_path: Path) -> None:
    pki = make_pki(tmp_path)
    admin, actor = "admin-secret-0123456789", "actor-secret-0123456789"
    cfg = config(
        tmp_path,
        f'[tls]\ncert = "{pki["server_cert"]}"\nkey = "{pki["server_key"]}"\n'
        f'client_ca = "{pki["ca"]}"\n\n'
        f'[[auth.tokens]]\nname = "ops"\nrole = "admin"\ntoken = "{admin}"\n\n'
        f'[[auth.tokens]]\nname = "sim"\nrole = "actor"\ntoken = "{actor}"\n',
    )
    tls = dice_rl.Credentials.from_files(
        ca=pki["ca"], cert=pki["client_cert"], key=pki["client_key"], server_name="localhost"
    )
    server = dice_rl.launch_server(
        tmp_path / "data",
        binary=dice_binary(),
        extra_args=["--config", cfg],
        global_args=GLOBAL_ARGS,
        env=CHILD_ENV,
        credentials=tls,
    )
    try:
        as_admin = dataclasses.replace(tls, token=admin)
        as_actor = dataclasses.replace(tls, token=actor)
        a = dice_rl.Agent.create(server.address, "builtin", SMALL, credentials=as_admin)
        assert not a.describe().ready
        sim = dice_rl.Agent(server.address, a.agent_id, credentials=as_actor)
        with pytest.raises(dice_rl.DiceError) as err:
            sim.train(1)
        assert err.value.code == grpc.StatusCode.PERMISSION_DENIED
        assert actor not in str(err.value) and "sim" in str(err.value)
        assert "<redacted>" in repr(as_actor) and actor not in repr(as_actor)
        with pytest.raises(dice_rl.DiceError) as err:
            dice_rl.server_info(server.address, credentials=tls)  # TLS but no token
        assert err.value.code == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(dice_rl.DiceError) as err:
            dice_rl.server_info(server.address, timeout=5)  # plaintext to a TLS server
        assert err.value.code == grpc.StatusCode.UNAVAILABLE
        sim.close()
        a.close()
    finally:
        assert server.close() == 0


def test_limits_refuse_with_resource_exhausted_and_name_the_limit(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    cfg = config(
        tmp_path,
        "[limits]\nmax_rows_per_request = 8\nmax_agents = 2\nmax_staged_steps = 10\n"
        "max_concurrent_requests = 1\n",
    )
    with start_server(tmp_path / "data", "--config", cfg) as server:
        a = dice_rl.Agent.create(server.address, "builtin", SMALL)
        a.upload_demos(demos)
        a.pretrain(progress=False)
        dice_rl.Agent.create(server.address, "builtin", SMALL).close()
        with pytest.raises(dice_rl.ResourceExhaustedError, match="max_agents"):
            dice_rl.Agent.create(server.address, "builtin", SMALL)
        with pytest.raises(dice_rl.ResourceExhaustedError, match="max_rows_per_request"):
            a.act(np.zeros((9, OBS), np.float32))
        assert a.act(np.zeros((8, OBS), np.float32)).chunks.shape[0] == 8
        p = Pusher(a, env_id=0, rng=np.random.default_rng(0))
        with pytest.raises(dice_rl.ResourceExhaustedError, match="max_rows_per_request"):
            a.push(**p.batch(9, 100))
        a.push(**p.batch(8, 100))
        with pytest.raises(dice_rl.ResourceExhaustedError, match="max_staged_steps"):
            a.push(**p.batch(3, 100))
        assert a.stats().staged_steps == 8, "a refused push stores nothing"
        ending = p.batch(3, 100)
        ending["terminated"][0] = True  # ends the open episode first: 2 steps stay open
        a.push(**ending)
        assert a.stats().staged_steps == 2
        # One request in flight per agent: a second concurrent Train is refused at once.
        errors: list[Exception] = []

        def train() -> None:
            try:
                a.train(300)
            except dice_rl.ResourceExhaustedError as err:
                errors.append(err)

        threads = [threading.Thread(target=train) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert len(errors) == 1 and "max_concurrent_requests" in str(errors[0])
        a.close()


def test_an_act_past_its_deadline_is_dropped_from_the_batch(
    tmp_path: Path, demos: list[dice_rl.Episode]
) -> None:
    # The batcher waits up to 300 ms for company: a 50 ms deadline expires in the queue.
    with start_server(tmp_path / "data", "--max-wait-us", "300000") as server:
        a = pretrained(server.address, demos)
        hasty = dice_rl.Agent(server.address, a.agent_id)
        # Only the act call is hasty (connecting under load can take longer than 50 ms).
        hasty.timeout = 0.05
        with pytest.raises(dice_rl.DiceError) as err:
            hasty.act(np.zeros((1, OBS), np.float32))
        assert err.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        t0 = time.monotonic()
        while a.stats().act_dropped == 0 and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert a.stats().act_dropped == 1, "dropped before the forward pass"
        assert a.act(np.zeros((1, OBS), np.float32)).chunks.shape == (1, 4, ACT)
        hasty.close()
        a.close()


# -- the Env service: the same tokens and TLS on both servers -------------------------------


def _env_refuses_and_admits(address: str, ok: dice_rl.Credentials, bad: list) -> None:
    """`ok` connects and steps; each of `bad` (credentials, expected code) is refused."""
    env = dice_rl.RemoteEnv(address, credentials=ok, timeout=10)
    obs, _ = env.reset(seed=0)
    assert env.step(env.action_space.sample())[0].shape == obs.shape
    env.close()
    for creds, code in bad:
        with pytest.raises(dice_rl.DiceError) as err:
            dice_rl.RemoteEnv(address, credentials=creds, timeout=10)
        assert err.value.code == code, (creds, err.value)


def test_dice_serve_env_takes_tokens_and_tls(tmp_path: Path) -> None:
    from dice_rl.server import read_listening_line

    pki = make_pki(tmp_path)
    token = "env-secret-0123456789"
    cfg = config(
        tmp_path,
        f'[tls]\ncert = "{pki["server_cert"]}"\nkey = "{pki["server_key"]}"\n\n'
        f'[[auth.tokens]]\nname = "sim"\nrole = "actor"\ntoken = "{token}"\n',
    )
    cmd = [str(dice_binary()), *GLOBAL_ARGS, "serve-env", "--task", "builtin"]
    cmd += ["--addr", "127.0.0.1:0", "--config", cfg]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        address, _ = read_listening_line(proc, 60, "dice serve-env")
        tls = dice_rl.Credentials.from_files(ca=pki["ca"], server_name="localhost")
        _env_refuses_and_admits(
            address,
            dataclasses.replace(tls, token=token),
            [
                (tls, grpc.StatusCode.UNAUTHENTICATED),
                (dataclasses.replace(tls, token="wrong-secret-0123456789"),
                 grpc.StatusCode.UNAUTHENTICATED),
                (dice_rl.Credentials(token=token), grpc.StatusCode.UNAVAILABLE),  # plaintext
            ],
        )  # fmt: skip
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) is not None


def test_python_serve_env_takes_tokens_and_tls(tmp_path: Path) -> None:
    import gymnasium as gym

    pki = make_pki(tmp_path)
    token = "env-secret-0123456789"
    with pytest.raises(ValueError, match=r"tokens\[0\]: expected at least 16 bytes"):
        dice_rl.serve_env(gym.make("Pendulum-v1"), tokens=["short"])
    tls = dice_rl.ServerTls(
        certificate_chain=pki["server_cert"].read_bytes(),
        private_key=pki["server_key"].read_bytes(),
        client_ca=pki["ca"].read_bytes(),
    )
    assert "BEGIN" not in repr(tls)
    with dice_rl.serve_env(gym.make("Pendulum-v1"), tokens=[token], tls=tls) as server:
        client = dice_rl.Credentials.from_files(
            ca=pki["ca"], cert=pki["client_cert"], key=pki["client_key"], server_name="localhost"
        )
        _env_refuses_and_admits(
            server.address,
            dataclasses.replace(client, token=token),
            [
                (client, grpc.StatusCode.UNAUTHENTICATED),
                # No client certificate: the TLS handshake fails.
                (dice_rl.Credentials.from_files(ca=pki["ca"], token=token,
                                                server_name="localhost"),
                 grpc.StatusCode.UNAVAILABLE),
            ],
        )  # fmt: skip
        # Health stays open to probes that hold no token (TLS still applies).
        channel = dice_rl.credentials.make_channel(server.address, credentials=client)
        status = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service="dice.v1.Env"), timeout=10
        )
        assert status.status == health_pb2.HealthCheckResponse.SERVING
        channel.close()
