"""pi0 (`dice_rl.vla_pi0`) and openpi (`dice_rl.vla_openpi`) priors, from their own venv.

pi-zero-pytorch and openpi-client live in `.venv-vla` (`bash scripts/setup_vla.sh`: they
need numpy 2); these tests run `tests/python/vla_pi0_child.py` there and assert on what it
reports, against a real `dice serve` started here. Without that venv they skip, except the
one that checks what this venv says; scripts/test.sh builds it and sets DICE_REQUIRE_VLA=1,
which makes a missing venv a failure.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import re
import subprocess
from typing import Any

import pytest

import dice_rl

from conftest import CHILD_ENV, REPO

VLA_PY = REPO / ".venv-vla" / "bin" / "python"
CHILD = REPO / "tests" / "python" / "vla_pi0_child.py"
H, A, M = 4, 2, 4
# torch.jit.script's deprecation, from a dependency of pi-zero-pytorch at import.
QUIET = {"PYTHONWARNINGS": "ignore::FutureWarning"}
if os.environ.get("DICE_REQUIRE_VLA") == "1" and not VLA_PY.exists():
    raise RuntimeError(f"DICE_REQUIRE_VLA=1 but {VLA_PY} is missing")
needs_vla = pytest.mark.skipif(
    not VLA_PY.exists(),
    reason=f"no VLA venv at {VLA_PY.parent.parent} (run `bash scripts/setup_vla.sh`)",
)


def run_child(*args: str, timeout: float = 120) -> dict[str, Any]:
    """`vla_pi0_child.py ARGS` in the VLA venv; its RESULT line."""
    proc = subprocess.run(
        [str(VLA_PY), str(CHILD), *args],
        capture_output=True, text=True, timeout=timeout, env=CHILD_ENV | QUIET, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert len(lines) == 1, proc.stdout[-2000:]
    return json.loads(lines[0].removeprefix("RESULT "))


# -- this venv -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("module", "package"),
    [("dice_rl.vla_pi0", "pi_zero_pytorch"), ("dice_rl.vla_openpi", "openpi_client")],
)
def test_main_venv_names_the_setup_command(module: str, package: str) -> None:
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed in this venv")
    with pytest.raises(ModuleNotFoundError, match=r"`bash scripts/setup_vla\.sh`") as info:
        importlib.import_module(module)
    # The message names the module that is missing (openpi-client's websockets comes first).
    assert info.value.name and f"{info.value.name} is not installed" in str(info.value)


# -- .venv-vla -----------------------------------------------------------------------


@needs_vla
def test_pizero_policy_is_a_deterministic_function_of_the_noise() -> None:
    r = run_child("policy")
    assert r["doctests"][0] >= 5 and r["doctests"][1] == 0
    assert r["isinstance"]
    # 16x16 images after a 4-value state; latents: 64 pooled values then the state.
    assert r["dims"] == [64 + 4, H, A, 4 + 16 * 16 * 3] and r["env_space"] == [772]
    assert r["chunks"] == [[3, 5, H, A], "float32"] and r["latents"] == [[3, 68], "float32"]
    assert r["finite"]
    # Same observations and noise: the same chunks, to the bit (and the same seed's model).
    assert r["repeat"] == r["repeat_embed"] == r["same_seed"] == 0.0
    assert r["torch_rng_untouched"] and r["training_restored"]
    # Other noise, another proposal's noise, other weights: other chunks.
    assert r["other_noise"] > 0.05 and r["across_k"] > 0.05 and r["other_seed"] > 0.05
    assert r["row_alone"] < 1e-5  # a row's chunks depend on its own observation and noise
    assert r["state_moves_chunks"] > 1e-4  # the action expert sees the state
    # From the noise PiZero.sample_actions drew itself, the same chunks as it returned.
    assert r["package_sampler"] < 1e-5
    assert r["midpoint_by_hand"] < 1e-5  # the model's integrator: midpoint on linspace
    # The latent: mean of the prefix (4 patches + 20 instruction tokens; the full forward
    # has one more, its null reward token), then the state.
    assert r["prefix_tokens"] == [25, 24]
    assert r["embed_is_prefix_mean"] < 1e-5 and r["embed_state"] == 0.0
    assert r["image_moves_embed"] > 1e-3 and r["instruction_moves_embed"] > 1e-3
    assert r["state_moves_pooled"] == 0.0  # pi0's prefix has no state
    errors = r["errors"]
    assert errors["noise"].startswith("ValueError: noise: expected shape (3, K, 4, 2)")
    assert "got (3, 5, 3, 2)" in errors["noise"]
    assert errors["obs"].startswith("ValueError: obs: expected shape (S, 772)")
    assert "got (3, 10)" in errors["obs"]
    assert "image: required" in errors["image"]


@needs_vla
def test_pretrain_pi0_learns_the_demos_deterministically() -> None:
    r = run_child("pretrain")
    steps, first, last = r["losses"]
    assert steps == 120 and last < 0.25 * first, r["losses"]  # (a) the loss falls
    assert r["callback"] and r["torch_rng_untouched"] and r["training_restored"]
    # (b) The same seed from the same weights: the same losses and weights, to the bit.
    assert r["same_seed_losses"] and r["same_seed_weights"] == 0.0
    assert r["other_seed_losses"] and r["other_seed_weights"] > 1e-4
    assert r["weights_moved"] > 1e-4
    # (c) `sample` from fixed noise lands near the demo chunks after (on the training rows
    # and on held-out states), far nearer than before and than the best state-blind guess.
    for before, after, blind in zip(r["before"], r["after"], r["mean_guess"], strict=True):
        assert after < 0.1 * before and after < 0.4 * blind, (before, after, blind)
    # The objective is the field `sample` integrates (the package's loss from `velocity`).
    assert r["package_loss_vs_velocity"] < 1e-5
    # (d) Bad arguments are named.
    errors = r["errors"]
    for key in ("horizon", "rows"):
        assert errors[key].startswith("ValueError: action_chunks: expected shape (64, 4, 2)")
    assert "got (64, 3, 2)" in errors["horizon"] and "got (10, 4, 2)" in errors["rows"]
    assert errors["obs"].startswith("ValueError: obs: expected shape (S, 4)")
    assert "got (64, 3)" in errors["obs"]
    assert errors["empty"].startswith("ValueError: obs: expected at least one row")
    assert errors["nan"].startswith("ValueError: obs / action_chunks: expected finite")
    assert errors["steps"].startswith("ValueError: steps: expected an integer >= 0")
    assert errors["batch_size"].startswith("ValueError: batch_size: expected an integer >= 1")
    assert r["bad_untouched"] == 0.0  # a rejected call trains nothing


@needs_vla
def test_vla_runner_through_pizero_counts_match_the_server(server: dice_rl.Server) -> None:
    r = run_child("runner", server.address, timeout=180)
    agent = dice_rl.Agent(server.address, r["agent_id"])
    try:
        stats = agent.stats()
        assert r["prior_kind"] == agent.info.prior_kind == "external"
        assert r["obs_dim"] == r["latent_dim"] == agent.obs_dim == 68
        assert (agent.horizon, agent.act_dim) == (H, A) and r["proposals"] == M
        assert r["demo_episodes"] == 6 and r["demo_steps"] == r["demo_len"]
        assert stats.demo_transitions == r["demo_len"]

        # The server's counters are exactly what the client did.
        executed = r["executed"]
        assert executed == r["summary_env_steps"] == r["env_steps"] == 4 * H * 2
        assert stats.counters.env_steps == stats.pushed_steps == r["pushed_steps"] == executed
        assert stats.act_requests == r["act_calls"] == len(r["acts"]) >= 4
        assert stats.counters.episodes == len(r["episodes"]) >= 1  # env 0 is cut at 6 steps
        assert stats.staged_steps == executed - sum(e["l"] for e in r["episodes"])
        assert stats.counters.grad_steps == r["grad_steps"] == 3

        # Acts: latents of the packed image observations, K base chunks with their noise.
        modes = [a[0] for a in r["acts"]]
        assert modes[0] == "residual" and modes[-1] == "best_of_n", modes
        for mode, s, d, s2, k, h, a, *noise in r["acts"]:
            assert d == 68 and s2 == s and (h, a) == (H, A) and noise == [s, k, H, A]
            assert k == (1 if mode == "residual" else 6)
        assert r["first_noise"] == 0.0  # default_rng(noise_seed)'s first draw
        assert r["first_obs"] < 1e-5 and r["first_chunks"] < 1e-5

        # Pushes: one per step(), M proposals per state, M per ended episode's final state.
        assert len(r["pushes"]) == 4 and sum(p[0] for p in r["pushes"]) == executed
        for n, n2, d, n3, m, h, a, ends, finals in r["pushes"]:
            assert n2 == n3 == n and d == 68 and (m, h, a) == (M, H, A)
            assert finals == ends
        assert sum(p[7] for p in r["pushes"]) == len(r["episodes"])
    finally:
        agent.delete()


@needs_vla
def test_openpi_policy_against_the_standin_server() -> None:
    r = run_child("openpi")
    assert r["doctests"][0] >= 3 and r["doctests"][1] == 0
    assert r["isinstance"]
    assert r["metadata"] == {"horizon": H, "act_dim": A, "standin": True}  # sent first
    # The server's chunks are the TorchFlowPolicy's for the noise the client sent.
    assert r["chunks"] == [[3, 4, H, A], "float32"]
    assert r["vs_flow"] < 1e-6 and r["padded_vs_flow"] < 1e-6
    assert r["other_noise"] > 0.05  # the server used the noise, not its own
    assert r["embed"] == 0.0  # the default latent: the flat observation
    assert r["requests"] == [24, 24]  # one per (observation, proposal), twice
    # A wrong-shaped answer names the field, the expected and the actual shape.
    assert re.match(
        r"ValueError: actions: the server's answer for observation 0, proposal 0 has shape "
        r"\(4, 1\), expected \(4 or more, 2\)",
        r["wrong_shape"],
    ), r["wrong_shape"]
    assert "noise_shape: expected (rows >= horizon = 4" in r["bad_noise_shape"]
    # A failed request comes back as openpi's error frame with the server's traceback.
    assert r["server_error"].startswith("RuntimeError: Error in inference server")
    assert "the observation needs 'state' and 'noise'" in r["server_error"]


README_VLA = re.compile(r"```py\n(# Runs in \.venv-vla.*?)```", flags=re.S)


@needs_vla
def test_client_readme_vla_snippet_runs_in_the_vla_venv(tmp_path) -> None:
    blocks = README_VLA.findall((REPO / "clients" / "python" / "README.md").read_text())
    assert len(blocks) == 1
    env = {**CHILD_ENV, **QUIET, "DICE_BIN": str(dice_rl.find_binary())}
    proc = subprocess.run(
        [str(VLA_PY), "-c", blocks[0]],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "True True", proc.stdout[-2000:]
