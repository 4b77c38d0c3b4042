"""Priors trained in PyTorch (`dice_rl.priors`, `dice-rl priors import`) on the real server.

A `ResMlpFlow` with random weights (its zero-initialised output layer randomised too, so
the velocity is not zero) is imported both ways, as the server's safetensors weights and
as TorchScript; the agent's base chunks for given latents must equal PyTorch's own Euler
integration of the same network from the same latents, within 1e-5.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import dice_rl
from dice_rl import priors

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
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.tmp").exists()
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
