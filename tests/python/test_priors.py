"""Priors trained in PyTorch (`dice_rl.priors`, `dice-rl priors import`) on the real server.

A `ResMlpFlow` with random weights (its zero-initialised output layer randomised too, so
the velocity is not zero) is imported both ways, as the server's safetensors weights and
as TorchScript; the agent's base chunks for given latents must equal PyTorch's own Euler
integration of the same network from the same latents, within 1e-5.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import dice_rl
from dice_rl import priors
from dice_rl.cli import main

from conftest import CHILD_ENV, REPO, SMALL

OBS, H, A = 6, 4, 2
C = H * A
SIZES = {"width": 32, "blocks": 2, "ffn_mult": 2, "time_dim": 16}
STEPS = 10


def random_net(seed: int = 0) -> priors.ResMlpFlow:
    """A small ResMlpFlow with every weight random (the output layer too)."""
    torch.manual_seed(seed)
    net = priors.ResMlpFlow(OBS, C, **SIZES)
    torch.nn.init.normal_(net.out.weight, std=0.1)
    torch.nn.init.normal_(net.out.bias, std=0.1)
    return net.eval()


def normalizer(demos: list[dice_rl.Episode]) -> dict[str, dict[str, list[float]]]:
    """Bounds that differ from the demos' own (so the file's statistics must be the ones used)."""
    obs = np.concatenate([ep.obs for ep in demos])
    act = np.concatenate([ep.actions for ep in demos])
    assert len(act) > 0
    return {
        "obs": {"lo": (obs.min(0) - 0.5).tolist(), "hi": (obs.max(0) + 0.25).tolist()},
        "act": {"lo": [-1.5, -1.25], "hi": [1.0, 1.5]},
    }


def normalizer_of_size(obs: int = OBS, act: int = A) -> dict[str, dict[str, list[float]]]:
    return {
        "obs": {"lo": [-1.0] * obs, "hi": [1.0] * obs},
        "act": {"lo": [-1.0] * act, "hi": [1.0] * act},
    }


def normalise(x: np.ndarray, lo: list[float], hi: list[float]) -> np.ndarray:
    lo_, hi_ = np.asarray(lo), np.asarray(hi)
    return 2.0 * (x - lo_) / (hi_ - lo_) - 1.0


def denormalise(x: np.ndarray, lo: list[float], hi: list[float]) -> np.ndarray:
    lo_, hi_ = np.asarray(lo), np.asarray(hi)
    return (x + 1.0) * 0.5 * (hi_ - lo_) + lo_


def expected_chunks(net: torch.nn.Module, norm: dict, obs: np.ndarray, z: np.ndarray) -> np.ndarray:
    """PyTorch's Euler integration in the normaliser's space, back to raw actions."""
    o = torch.tensor(normalise(obs, **norm["obs"]), dtype=torch.float32)
    x = priors.euler_sample(net, o, torch.tensor(z.reshape(len(obs), C)), STEPS).numpy()
    return denormalise(x.reshape(len(obs), H, A), **norm["act"])


def ready_agent(server, demos, overrides: dict) -> dice_rl.Agent:
    a = dice_rl.Agent.create(
        server.address, "builtin", {**SMALL, "prior.sample_steps": STEPS, **overrides}
    )
    a.upload_demos(demos)
    report = a.pretrain(progress=False)
    assert report.total == 0, "an imported prior is not pretrained"
    return a


@pytest.mark.parametrize("fmt", ["state_dict", "torchscript"])
def test_imported_prior_gives_pytorchs_chunks_for_the_same_latents(
    server, demos, tmp_path: Path, fmt: str
) -> None:
    net, norm = random_net(), normalizer(demos)
    src = tmp_path / "prior.pt"
    if fmt == "torchscript":
        torch.jit.save(torch.jit.script(net), str(src))
    else:
        torch.save({"ema": net.state_dict(), "normalizer": norm}, src)
    # TorchScript carries no statistics: they come as a file (the CLI's --normalizer).
    given = norm if fmt == "torchscript" else None
    overrides = priors.import_prior(src, tmp_path / "imported", normalizer=given)
    assert overrides == priors.prior_overrides(tmp_path / "imported")
    assert overrides["prior.net"] == ("torchscript" if fmt == "torchscript" else "res_mlp")
    a = ready_agent(server, demos, {**overrides, "actor.zero_init": True})
    try:
        rng = np.random.default_rng(1)
        obs = np.concatenate([demos[0].obs[:3], demos[1].obs[-2:]])
        z = rng.normal(size=(len(obs), 1, H, A)).astype(np.float32)
        r = a.act(obs, mode="prior_only", noise=z)
        want = expected_chunks(net, norm, obs, z)
        np.testing.assert_allclose(r.chunks, want, atol=1e-5, rtol=0)
        # Other latents, other chunks; the seed is not what decides them.
        r2 = a.act(obs, mode="prior_only", noise=z, seed=5)
        np.testing.assert_array_equal(r2.chunks, r.chunks)
        assert np.abs(a.act(obs, mode="prior_only", noise=-z).chunks - r.chunks).max() > 1e-3
        # Best-of-N scores K candidates from the given latents.
        zk = rng.normal(size=(len(obs), 4, H, A)).astype(np.float32)
        rk = a.act(obs, mode="best_of_n", k=4, noise=zk, return_candidates=True)
        cands = np.stack([expected_chunks(net, norm, obs, zk[:, i]) for i in range(4)], 1)
        # The residual starts at exactly zero (actor.zero_init): candidates are the prior's.
        assert rk.candidates.shape == (len(obs), 4, H, A)
        np.testing.assert_allclose(rk.candidates, cands, atol=1e-5, rtol=0)
        # Training runs on the imported prior (TD targets and the actor loss sample it).
        a.train(steps=2)
        assert a.stats().counters.grad_steps == 2
    finally:
        a.delete()


def test_pretrain_refuses_nothing_but_trains_nothing_and_checkpoints_keep_the_prior(
    server, demos, tmp_path: Path
) -> None:
    net, norm = random_net(2), normalizer(demos)
    torch.save(net.state_dict(), tmp_path / "sd.pt")
    (tmp_path / "norm.json").write_text(json.dumps(norm))
    overrides = priors.import_prior(
        tmp_path / "sd.pt", tmp_path / "imp", normalizer=tmp_path / "norm.json"
    )
    a = ready_agent(server, demos, overrides)
    try:
        obs = demos[2].obs[:4]
        z = np.random.default_rng(3).normal(size=(4, 1, H, A)).astype(np.float32)
        before = a.act(obs, mode="prior_only", noise=z).chunks
        info = a.save("imported")
        b = dice_rl.Agent.create(server.address, checkpoint="imported")
        try:
            np.testing.assert_array_equal(b.act(obs, mode="prior_only", noise=z).chunks, before)
        finally:
            b.delete()
        assert Path(info.path).is_dir()
    finally:
        a.delete()


def test_bad_imports_name_the_field_and_leave_nothing(server, demos, tmp_path: Path) -> None:
    net, norm = random_net(), normalizer(demos)

    # A TorchScript module with the wrong output width is refused at CreateAgent.
    class Wrong(torch.nn.Module):
        def forward(self, t: torch.Tensor, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            return x[:, :3] * t.unsqueeze(-1)

    torch.jit.save(torch.jit.script(Wrong()), str(tmp_path / "wrong.pt"))
    over = priors.import_prior(tmp_path / "wrong.pt", tmp_path / "w", normalizer=norm)
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"prior\.torchscript.*\[3, 8\]"):
        dice_rl.Agent.create(server.address, "builtin", {**SMALL, **over})
    # Weights of another size: the field, what the config expects, what the file holds.
    big = priors.ResMlpFlow(OBS, C, width=48, blocks=2, ffn_mult=2, time_dim=16)
    torch.save({"model": big.state_dict(), "normalizer": norm}, tmp_path / "big.pt")
    over = priors.import_prior(tmp_path / "big.pt", tmp_path / "b")
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"prior\.weights.*width = 32"):
        dice_rl.Agent.create(server.address, "builtin", {**SMALL, **over, "prior.width": 32})
    # A missing file.
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"prior\.weights.*existing"):
        dice_rl.Agent.create(
            server.address, "builtin", {**SMALL, "prior.weights": str(tmp_path / "nope")}
        )
    # Client side: no statistics, bad statistics, an unreadable file; no folder written.
    torch.save(net.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="no normalisation statistics"):
        priors.import_prior(tmp_path / "bare.pt", tmp_path / "x")
    bad = {"obs": norm["obs"], "act": {"lo": [1.0, 0.0], "hi": [0.0, 1.0]}}
    with pytest.raises(ValueError, match=r"normalizer act\[0\]: expected lo <= hi"):
        priors.import_prior(tmp_path / "bare.pt", tmp_path / "x", normalizer=bad)
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"expected a TorchScript module or a torch\.save"):
        priors.import_prior(tmp_path / "junk.pt", tmp_path / "x", normalizer=norm)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(("x", ".x"))]
    # A server-side agent refuses base chunks but takes latents of the right shape only.
    a = ready_agent(
        server, demos, priors.import_prior(tmp_path / "bare.pt", tmp_path / "ok", normalizer=norm)
    )
    try:
        obs = demos[0].obs[:2]
        with pytest.raises(dice_rl.InvalidArgumentError, match=r"noise"):
            a.act(obs, mode="prior_only", noise=np.zeros((2, 1, H, A + 1), np.float32))
        with pytest.raises(dice_rl.InvalidArgumentError, match=r"base_chunks"):
            a.act(
                obs, mode="prior_only", noise=np.zeros((2, 1, H, A), np.float32),
                base_chunks=np.zeros((2, 1, H, A), np.float32),
            )  # fmt: skip
        assert a.act(obs, mode="prior_only").chunks.shape == (2, H, A)
    finally:
        a.delete()


def test_cli_import_then_a_short_lift_finetune_runs_end_to_end(tmp_path: Path) -> None:
    lift_obs, lift_act = 19, 7
    torch.manual_seed(5)
    net = priors.ResMlpFlow(lift_obs, H * lift_act, **SIZES).eval()
    torch.jit.save(torch.jit.script(net), str(tmp_path / "ts.pt"))
    norm = {
        "obs": {"lo": [-3.0] * lift_obs, "hi": [3.0] * lift_obs},
        "act": {"lo": [-1.0] * lift_act, "hi": [1.0] * lift_act},
    }
    (tmp_path / "norm.json").write_text(json.dumps(norm))
    cli = [sys.executable, "-m", "dice_rl.cli"]
    proc = subprocess.run(
        [*cli, "priors", "import", tmp_path / "ts.pt", tmp_path / "imp",
         "--normalizer", tmp_path / "norm.json"],
        capture_output=True, text=True, env=CHILD_ENV, cwd=REPO, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert 'prior.net="torchscript"' in proc.stdout
    out = tmp_path / "run"
    proc = subprocess.run(
        [*cli, "finetune", "--task", "robosuite/lift", "--prior", tmp_path / "imp",
         "--out", out, "--demo-episodes", "3", "--demo-noise", "0", "--num-envs", "2",
         "--env-steps", "160", "--eval-every", "80", "--eval-episodes", "2",
         "--final-eval-episodes", "2", "--no-tensorboard", "--quiet",
         "-s", "learner.batch_size=32", "-s", "learner.learning_starts=64"],
        capture_output=True, text=True, env=CHILD_ENV, cwd=REPO, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads(proc.stdout.strip().splitlines()[-1])
    assert record["env_steps"] >= 160 and record["grad_steps"] > 0
    cfg = (out / "config.toml").read_text()
    assert 'net = "torchscript"' in cfg and "normalizer.json" in cfg
    assert "pretrained 0 steps" in (out / "log.txt").read_text()


def test_cli_import_never_overwrites_a_folder_and_writes_plain_file_modes(tmp_path, capsys):
    net, norm = random_net(), normalizer_of_size()
    torch.save({"model": net.state_dict(), "normalizer": norm}, tmp_path / "p.pt")
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "important.txt").write_text("keep")
    assert main(["priors", "import", str(tmp_path / "p.pt"), str(precious)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"dice-rl: error: {precious}: expected a new or empty folder"), err
    assert [p.name for p in precious.iterdir()] == ["important.txt"]
    assert (precious / "important.txt").read_text() == "keep"
    (tmp_path / "a_file").write_text("keep")
    assert main(["priors", "import", str(tmp_path / "p.pt"), str(tmp_path / "a_file")]) == 2
    assert "a_file: expected a new or empty folder, got a file" in capsys.readouterr().err
    assert (tmp_path / "a_file").read_text() == "keep"
    # A new folder, or an empty one, is written; its files get the modes of a plain open().
    empty = tmp_path / "empty"
    empty.mkdir()
    old = os.umask(0o022)
    try:
        for out in (tmp_path / "new", empty):
            assert main(["priors", "import", str(tmp_path / "p.pt"), str(out)]) == 0
            modes = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
            assert modes == dict.fromkeys(
                ["normalizer.json", "prior.safetensors", "prior.toml"], 0o644
            )
            assert out.stat().st_mode & 0o777 == 0o755
    finally:
        os.umask(old)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "a_file", "empty", "new", "p.pt", "precious",
    ]  # fmt: skip


def test_cli_import_checks_the_normalizer_file_and_names_the_field(tmp_path, capsys):
    torch.save(random_net().state_dict(), tmp_path / "bare.pt")
    cases = {
        '{"obs": {"lo": [0, 0, 0, 0, 0, 0]}, "act": {"lo": [0, 0], "hi": [1, 1]}}': (
            "normalizer obs.hi: expected a list of bounds, got none (keys lo)"
        ),
        '{"obs": {"lo": [0, 0, 0, 0, 0, 0], "hi": [1, 1, 1, 1, 1, 1]}}': (
            "normalizer act: expected {'lo': [...], 'hi': [...]}, got None"
        ),
        '{"obs": {"lo": [0, 0], "hi": [1, 1]}, "act": {"lo": [0, 0], "hi": [1, 1]}}': (
            "normalizer obs: expected 6 bounds (the network's obs_dim), got 2"
        ),
        # Act bounds: act_dim values, and act_dim divides the network's h * A = 8.
        json.dumps(normalizer_of_size(act=3)): (
            "normalizer act: expected act_dim bounds (a divisor of the network's chunk_dim 8 "
            "= task.horizon * task.act_dim), got 3"
        ),
        '{"obs": {"lo": ["a"], "hi": [1]}, "act": {"lo": [0, 0], "hi": [1, 1]}}': (
            "normalizer obs.lo: expected a non-empty 1-D list of finite numbers, got ['a']"
        ),
        "[1, 2]": "normalizer: expected {'obs': {'lo', 'hi'}",
        "{bad": "norm.json: expected a JSON object, got a file that is not JSON",
    }
    for text, message in cases.items():
        (tmp_path / "norm.json").write_text(text)
        argv = ["priors", "import", str(tmp_path / "bare.pt"), str(tmp_path / "out")]
        assert main([*argv, "--normalizer", str(tmp_path / "norm.json")]) == 2, text
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("dice-rl: error: "), err
        assert message in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["bare.pt", "norm.json"]
