"""`dice_rl.analyze` / `dice-rl analyze`: coverage, bad-sample entropy, sharpening, sweeps,
contraction.

The pure helpers against hand computations, the critic metrics on a real agent over
loopback, the rollout sweep of pretraining checkpoints against `dice serve-env`, and the
contraction of nearby starts on robosuite Lift (a tiny lift agent, a few steps).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import dice_rl
from dice_rl import analyze as an
from dice_rl import finetune as ft
from dice_rl import tasks
from dice_rl._proto.dice.v1 import agent_pb2, agent_pb2_grpc
from dice_rl.cli import main
from dice_rl.client import open_channel
from dice_rl.expert_rollout import rollout

from conftest import builtin_expert, new_agent, serve_builtin_env

SMALL_RUN = {"k": 8, "max_anchors": 12, "anchor_every": 5, "progress": False}


def agent_ids(address: str) -> set[str]:
    """The ids of every agent on the server."""
    with open_channel(address) as channel:
        reply = agent_pb2_grpc.AgentStub(channel).ListAgents(agent_pb2.ListAgentsRequest())
    return {a.agent_id for a in reply.agents}


# -- pure helpers -------------------------------------------------------------------


def test_histogram_entropy_matches_a_hand_computation() -> None:
    # 4 bins over [-1, 1]: edges -1, -0.5, 0, 0.5, 1 (the last bin closed, as numpy's).
    col = np.array([-1.0, -0.99, 0.0, 0.5, 1.0, 5.0])  # 5.0 is clipped into the last bin
    counts = np.array([2, 0, 1, 3])
    p = counts[counts > 0] / 6
    hand = float(-(p * np.log(p)).sum())
    assert an.histogram_entropy(col, bins=4) == pytest.approx(hand, abs=1e-12)
    # Two columns: the second constant (entropy 0), the result is their mean.
    two = np.stack([col, np.full(6, 0.3)], axis=1)
    assert an.histogram_entropy(two, bins=4) == pytest.approx(hand / 2, abs=1e-12)
    # The same counts as numpy's histogram over the clipped values, at the default 50 bins.
    x = np.random.default_rng(0).uniform(-1.2, 1.2, size=(200, 3))
    ref = []
    for j in range(3):
        n, _ = np.histogram(np.clip(x[:, j], -1, 1), bins=50, range=(-1, 1))
        q = n[n > 0] / 200
        ref.append(-(q * np.log(q)).sum())
    assert an.histogram_entropy(x) == pytest.approx(float(np.mean(ref)), abs=1e-12)


def test_bad_entropy_of_identical_chunks_is_zero_and_of_uniform_ones_near_log_50() -> None:
    same = np.broadcast_to(np.array([0.1, -0.4, 0.7, 0.0]), (3, 16, 4))
    ent, per = an.bad_entropy(same, np.ones((3, 16), bool))
    assert ent == 0.0 and per == [0.0, 0.0, 0.0]
    uniform = np.random.default_rng(1).uniform(-1, 1, size=(2, 20000, 2, 3))
    ent, per = an.bad_entropy(uniform, np.ones((2, 20000), bool))
    assert ent == pytest.approx(math.log(50), abs=0.01)
    # Anchors with fewer than 2 bad samples are skipped (and say so).
    bad = np.zeros((3, 16), bool)
    bad[0, :5], bad[1, 0] = True, True
    ent, per = an.bad_entropy(same, bad)
    assert per == [0.0, None, None] and ent == 0.0
    assert an.bad_entropy(same, np.zeros((3, 16), bool)) == (None, [None, None, None])


def test_mc_returns_are_the_servers_chunk_discounted_returns() -> None:
    # server/src/replay/tests/episode.rs: h = 2, gamma = 0.5, rewards 1..5.
    assert an.chunk_rewards([1, 2, 3, 4, 5], 2).tolist() == [3, 5, 7, 9, 5]
    assert an.mc_returns([1, 2, 3, 4, 5], 2, 0.5).tolist() == [7.75, 9.5, 9.5, 9.0, 5.0]
    # A demo is cut at its first reward (`replay.demos_end_at_success`): 3 steps left.
    ep = dice_rl.Episode(np.arange(6.0)[:, None], np.zeros((5, 1)), [0, 0, 1, 0, 1], False)
    cut = an.select_anchors([ep], h=2, gamma=0.5, every=1, end_at_success=True)
    assert cut.t.tolist() == [0, 1, 2] and cut.g_hat.tolist() == [0.5, 1.0, 1.0]
    whole = an.select_anchors([ep], h=2, gamma=0.5, every=2, end_at_success=False)
    assert whole.t.tolist() == [0, 2, 4] and whole.g_hat.tolist() == [0.75, 1.5, 1.0]


def test_anchors_are_a_seeded_capped_subset() -> None:
    eps = [dice_rl.Episode(np.zeros((21, 2)), np.zeros((20, 1)), [0] * 19 + [1]) for _ in range(5)]
    a = an.select_anchors(eps, h=4, gamma=0.9, every=2, max_anchors=7, seed=3)
    b = an.select_anchors(eps, h=4, gamma=0.9, every=2, max_anchors=7, seed=3)
    assert len(a) == 7 and a.candidates == 50
    assert a.t.tolist() == b.t.tolist() and a.episode.tolist() == b.episode.tolist()
    assert list(zip(a.episode, a.t, strict=True)) == sorted(zip(a.episode, a.t, strict=True))
    assert all(t % 2 == 0 for t in a.t)


def test_good_indicator_and_head_reductions() -> None:
    q = np.array([[0.0, 0.2, 0.95], [0.5, 0.0, 0.1]])
    g = np.array([1.0, 0.5])
    assert an.good_indicator(q, g, 0.0).all()  # Q >= 0 everywhere: all good at alpha 0
    assert an.good_indicator(q, g, 0.9).tolist() == [[False, False, True], [True, False, False]]
    assert not an.good_indicator(q, g, 1e9).any()
    heads = np.array([[1.0, 2.0], [0.0, 5.0], [3.0, -1.0]])
    assert an.reduce_heads(heads, "min").tolist() == [0.0, -1.0]
    assert an.reduce_heads(heads, "mean").tolist() == [4 / 3, 2.0]
    assert an.reduce_heads(heads, "random_pair").tolist() == [0.0, 2.0]
    low, high = np.array([0.0, -2.0]), np.array([2.0, -2.0])  # the second constant
    norm = an.normalize_chunks(np.array([[[0.0, -2.0], [2.0, 7.0]]]), low, high)
    assert norm.tolist() == [[[-1.0, 0.0], [1.0, 0.0]]]


# -- a real agent -------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(server, demos) -> Iterator[dice_rl.Agent]:
    """A pretrained agent with a random (non-zero) residual and a critic trained on demos."""
    agent = new_agent(server, demos, **{"actor.zero_init": False})
    agent.train(30)
    yield agent
    agent.delete()


@pytest.fixture(scope="module")
def samples(trained, demos):
    """Anchors, latents, and the prior's and the policy's samples on them."""
    cfg = an.agent_config(trained)
    anchors = an.select_anchors(
        demos, h=cfg["task"]["horizon"], gamma=cfg["learner"]["gamma"], every=5, max_anchors=12
    )
    z = np.random.default_rng([0, 1]).standard_normal((len(anchors), 8, 4, 2)).astype(np.float32)
    prior = an.policy_samples(trained, anchors.obs, z, "prior_only", batch_rows=40)
    fine = an.policy_samples(trained, anchors.obs, z, "residual")
    return anchors, z, prior, fine


def test_samples_are_the_prior_from_the_given_latents_with_the_acting_reduction(
    trained, samples
) -> None:
    anchors, z, prior, fine = samples
    assert prior.chunks.shape == (12, 8, 4, 2) and prior.q.shape == (12, 8)
    assert prior.q_heads.shape == (5, 12, 8)  # the builtin preset's 5 critic heads
    # `q` is the min over heads (learner.reduction = "min"), as best-of-N scores.
    np.testing.assert_allclose(an.reduce_heads(prior.q_heads, "min"), prior.q, rtol=1e-6)
    # Batching does not change the samples (up to float rounding: a 1-row and a 96-row
    # GEMM may take different kernels, e.g. on AMD CPUs); the latents choose them.
    one = trained.act(anchors.obs[3], mode="prior_only", noise=z[3, 5][None, None])
    np.testing.assert_allclose(one.chunks[0], prior.chunks[3, 5], rtol=1e-5, atol=1e-6)
    assert not np.allclose(prior.chunks, fine.chunks)  # the residual is not zero


def test_coverage_adds_up_and_alpha_moves_it_from_all_to_none(trained, samples) -> None:
    anchors, _, prior, _ = samples
    low, high, source = an.action_bounds(trained.describe())
    assert source == "chunk_spec" and low.shape == (8,)
    m = an.critic_metrics(prior, anchors.g_hat, low, high, alpha=0.9)
    assert m["good_cov"] + m["bad_cov"] == pytest.approx(1.0)
    assert m["anchors"] == 12 and m["samples"] == 96
    zero = an.critic_metrics(prior, anchors.g_hat, low, high, alpha=0.0)
    # At alpha 0 a sample is good iff its Q >= 0 (G_hat > 0 on these successful demos).
    assert zero["good_cov"] == pytest.approx(float((prior.q >= 0).mean()))
    assert (anchors.g_hat > 0).all()
    shifted = an.PolicySamples(prior.chunks, prior.q - prior.q.min(), prior.q_heads)
    assert an.critic_metrics(shifted, anchors.g_hat, low, high, alpha=0.0)["good_cov"] == 1.0
    huge = an.critic_metrics(prior, anchors.g_hat, low, high, alpha=1e9)
    assert huge["good_cov"] == 0.0 and huge["bad_cov"] == 1.0
    assert huge["bad_ent_anchors"] == 12 and 0 < huge["bad_ent"] <= math.log(8) + 1e-9


def test_analysis_json_is_reproducible_and_sharpening_has_one_entry_per_anchor(
    trained, demos, tmp_path: Path
) -> None:
    a = an.analyze(trained, demos, out=tmp_path / "a", seed=5, **SMALL_RUN)
    an.analyze(trained, demos, out=tmp_path / "b", seed=5, **SMALL_RUN)
    other = an.analyze(trained, demos, seed=6, **SMALL_RUN)
    text = (tmp_path / "a" / "analysis.json").read_text()
    assert text == (tmp_path / "b" / "analysis.json").read_text()
    assert json.loads(text) == a
    assert other["critic"]["anchors_detail"] != a["critic"]["anchors_detail"]
    c = a["critic"]
    assert c["estimator"] == "critic" and c["anchors"] == 12
    assert c["good_cov"] + c["bad_cov"] == pytest.approx(1.0)
    sharp = c["sharpening"]
    assert len(sharp["anchors"]) == 12
    assert [(r["episode"], r["t"]) for r in sharp["anchors"]] == [
        (r["episode"], r["t"]) for r in c["anchors_detail"]
    ]
    for r in sharp["anchors"]:
        assert r["delta_v"] == pytest.approx(r["v_finetuned"] - r["v_prior"])
        assert r["delta_h"] == pytest.approx(r["h_finetuned"] - r["h_prior"])
    assert sharp["correlation"] is None or -1 <= sharp["correlation"] <= 1
    settings = a["settings"]
    assert (settings["alpha"], settings["k"], settings["gamma"], settings["horizon"]) == (
        0.9, 8, 0.99, 4,
    )  # fmt: skip
    assert settings["reduction"] == "min" and settings["demos_end_at_success"] is True
    assert (tmp_path / "a" / "sharpening.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_cli_writes_the_files(trained, demos, tmp_path: Path, capsys) -> None:
    path = tmp_path / "demos.pb"
    dice_rl.save_episodes(path, demos)
    out = tmp_path / "out"
    argv = ["analyze", "--server", trained.address, "--agent", trained.agent_id]
    argv += ["--demos", str(path), "--k", "4", "--anchors", "6", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["good_cov"] + summary["bad_cov"] == pytest.approx(1.0)
    result = json.loads((out / "analysis.json").read_text())
    assert result["settings"]["k"] == 4 and result["critic"]["anchors"] == 6
    assert (out / "sharpening.png").is_file()


def test_the_cli_loads_a_checkpoint_or_a_finetune_run(server, trained, demos, tmp_path, capsys):
    trained.save("analyze-ckpt")
    direct = an.analyze(trained, demos, k=4, max_anchors=6, progress=False)["critic"]
    path = tmp_path / "demos.pb"
    dice_rl.save_episodes(path, demos)
    before = agent_ids(server.address)
    argv = ["analyze", "--server", trained.address, "--checkpoint", "analyze-ckpt", "--quiet"]
    argv += ["--demos", str(path), "--k", "4", "--anchors", "6", "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    loaded = json.loads((tmp_path / "o" / "analysis.json").read_text())
    assert loaded["critic"] == direct  # the checkpoint's critic and prior
    assert agent_ids(server.address) == before  # the loaded agent is deleted again
    # A `dice-rl finetune` folder: state.json's checkpoint and demos.pb, served by a local
    # server that only reads the run's files.
    run = tmp_path / "run"
    shutil.copytree(server.data_dir / "checkpoints" / "analyze-ckpt",
                    run / "server" / "checkpoints" / "analyze-ckpt")  # fmt: skip
    (run / "state.json").write_text(json.dumps({"checkpoint": "analyze-ckpt"}))
    shutil.copy(path, run / "demos.pb")
    files = sorted(p.relative_to(run) for p in run.rglob("*"))
    stamps = [p.stat().st_mtime_ns for p in sorted(run.rglob("*"))]
    assert main(["analyze", "--run", str(run), "--k", "4", "--anchors", "6", "--quiet"]) == 0
    assert json.loads((run / "analysis" / "analysis.json").read_text())["critic"] == direct
    assert (run / "analysis" / "sharpening.png").is_file()
    shutil.rmtree(run / "analysis")
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == files
    assert [p.stat().st_mtime_ns for p in sorted(run.rglob("*"))] == stamps
    capsys.readouterr()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"alpha": -0.1}, "alpha"), ({"k": 0}, "k"), ({"alpha": float("nan")}, "alpha")],
)
def test_bad_arguments_name_themselves(trained, demos, kwargs, name) -> None:
    with pytest.raises(ValueError, match=rf"^{name}: expected"):
        an.analyze(trained, demos, **{**SMALL_RUN, **kwargs})


@pytest.mark.parametrize(("flag", "value"), [("--alpha", "-1"), ("--k", "0")])
def test_the_cli_names_a_bad_argument(trained, tmp_path, capsys, flag, value) -> None:
    argv = ["analyze", "--server", trained.address, "--agent", trained.agent_id]
    argv += ["--demos", "x.pb", "--out", str(tmp_path), flag, value]
    assert main(argv) == 2
    assert f"dice-rl: error: {flag}: expected" in capsys.readouterr().err


# -- the rollout sweep --------------------------------------------------------------


@pytest.fixture(scope="module")
def builtin_envs() -> Iterator[gym.vector.VectorEnv]:
    proc, address = serve_builtin_env()
    envs = gym.vector.SyncVectorEnv(
        [lambda: dice_rl.RemoteEnv(address)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    envs.address = address  # type: ignore[attr-defined]
    try:
        yield envs
    finally:
        envs.close()
        proc.terminate()
        proc.wait(timeout=20)


def test_the_sweep_scores_each_checkpoint_with_rollouts_and_restores_the_prior(
    server, demos, builtin_envs, tmp_path: Path, capsys
) -> None:
    fresh = new_agent(server, demos, **{"pretrain.checkpoint_every": 100})
    try:
        obs = demos[0].obs[:2]
        before = np.array(fresh.act(obs, mode="prior_only", seed=1).chunks)
        assert an.kept_steps(fresh) == [100, 200]  # asking changes nothing
        kw = {"reset_seeds": 2, "rollouts": 2, "progress": False}
        result = an.analyze(
            fresh, critic=False, checkpoints="all", envs=builtin_envs, out=tmp_path, **kw
        )
        sweep = result["sweep"]
        assert sweep["estimator"] == "rollouts" and "critic" not in result
        assert sweep["reset_seeds"] == [an.RESET_SEED, an.RESET_SEED + 1]
        assert [r["step"] for r in sweep["checkpoints"]] == [100, 200]
        for r in sweep["checkpoints"]:
            assert r["good_cov"] + r["bad_cov"] == pytest.approx(1.0)
            assert sum(r["per_seed_successes"]) == pytest.approx(4 * r["success_rate"])
            assert r["good_cov"] == np.mean([s > 0 for s in r["per_seed_successes"]])
            assert r["bad_ent_seeds"] == sum(2 - s >= 2 for s in r["per_seed_successes"])
        assert sweep["restored_step"] == 200  # pretraining kept the last step
        np.testing.assert_array_equal(fresh.act(obs, mode="prior_only", seed=1).chunks, before)
        assert (tmp_path / "sweep.png").is_file() and (tmp_path / "analysis.json").is_file()
        # An unknown step fails before anything changes, naming the argument.
        with pytest.raises(ValueError, match=r"^checkpoints: step 150 is not a kept") as err:
            an.sweep_checkpoints(fresh, builtin_envs, [100, 150], progress=False)
        assert "[100, 200]" in str(err.value)
        np.testing.assert_array_equal(fresh.act(obs, mode="prior_only", seed=1).chunks, before)
        # The command: one checkpoint, one reset seed, an Env service; same numbers.
        out = tmp_path / "cli"
        argv = ["analyze", "--server", fresh.address, "--agent", fresh.agent_id, "--no-critic"]
        argv += ["--checkpoints", "100", "--env-endpoint", builtin_envs.address]  # type: ignore[attr-defined]
        argv += ["--reset-seeds", "2", "--rollouts", "2", "--out", str(out), "--quiet"]
        assert main(argv) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["sweep"][0]["step"] == 100
        cli = json.loads((out / "analysis.json").read_text())["sweep"]["checkpoints"]
        assert cli == sweep["checkpoints"][:1]  # same seeds, same rollouts
        assert (out / "sweep.png").is_file() and not (out / "sharpening.png").exists()
        np.testing.assert_array_equal(fresh.act(obs, mode="prior_only", seed=1).chunks, before)
        argv[argv.index("--checkpoints") + 1] = "150"
        assert main(argv) == 2
        assert "dice-rl: error: --checkpoints: step 150 is not a kept" in capsys.readouterr().err
    finally:
        fresh.delete()


def test_a_trained_agent_cannot_be_swept(trained, builtin_envs) -> None:
    with pytest.raises(ValueError, match=r"^checkpoints: .* gradient steps; select_prior"):
        an.sweep_checkpoints(trained, builtin_envs, [200], progress=False)
    # The server refuses it too: the sweep's rollout estimator is the only way.
    with pytest.raises(dice_rl.FailedPreconditionError):
        trained.select_prior(200)


class PlanningExpert:
    """An `Agent` stand-in whose chunks are the builtin expert planned h steps ahead (the
    task moves by clip(a) * 0.1): it solves the task; with `still` it never moves."""

    horizon, act_dim, obs_dim = 4, 2, 6

    def __init__(self, still: bool = False) -> None:
        self.still = still

    def act(self, obs, **kwargs):
        rows = np.asarray(obs, np.float64).reshape(-1, 6)
        chunks = np.zeros((len(rows), 4, 2), np.float32)
        for i, o in enumerate(rows):
            o = o.copy()
            for t in range(4 if not self.still else 0):
                chunks[i, t] = a = builtin_expert(o)
                o[[0, 1]] += np.clip(a, -1, 1) * 0.1
                o[[4, 5]] += np.clip(a, -1, 1) * 0.1
        return SimpleNamespace(chunks=chunks, q=np.zeros(len(rows)))


def test_the_rollout_estimator_counts_successes_and_keeps_first_chunks(builtin_envs) -> None:
    from tqdm.auto import tqdm

    seeds = [an.RESET_SEED, an.RESET_SEED + 1, 7]
    with tqdm(disable=True) as bar:
        success, first = an._rollouts(PlanningExpert(), builtin_envs, seeds, 2, 0, bar)  # type: ignore[arg-type]
        assert success.all() and first.shape == (3, 2, 4, 2)
        obs = builtin_envs.reset(seed=7)[0]
        np.testing.assert_array_equal(first[2, 1], PlanningExpert().act(obs).chunks[0])
        success, first = an._rollouts(PlanningExpert(True), builtin_envs, seeds, 2, 0, bar)  # type: ignore[arg-type]
    assert not success.any()
    ent, per = an.bad_entropy(first, ~success)
    assert ent == 0.0 and per == [0.0, 0.0, 0.0]  # identical (zero) first chunks


# -- contraction --------------------------------------------------------------------

LIFT = "robosuite/lift"
# A tiny lift agent: the contraction needs a robosuite simulator (the builtin task's state
# lives in the Rust env service, which cannot be perturbed).
TINY_LIFT = {
    "seed": 0, "pretrain.steps": 10, "pretrain.batch_size": 32, "prior.width": 16,
    "prior.blocks": 1, "actor.hidden": [16, 16], "critic.hidden": [16, 16],
    "critic.ensemble_size": 2, "act.k": 4, "actor.zero_init": False,
}  # fmt: skip


def test_contraction_curve_matches_a_hand_computation() -> None:
    # |a_t - b_t|^2 = 1, 4, 0 (the longer trajectory is cut to the shorter one).
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [9.0, 9.0]])
    b = np.array([[1.0, 0.0], [1.0, 2.0], [0.0, 0.0]])
    assert an.squared_distances(a, b).tolist() == [1.0, 4.0, 0.0]
    assert an.contraction_curve(a, b).tolist() == [1.0, 4.0, 0.0]
    # Min-max normalised to [-1, 1]: x -> x - 1 and y -> y / 2 - 1 on these bounds, so the
    # y gap of 2 counts 1; a constant coordinate (range < 1e-6) maps to 0 and drops out.
    low, high = np.array([0.0, 0.0]), np.array([2.0, 4.0])
    assert an.contraction_curve(a[:2], b[:2], low, high).tolist() == [1.0, 1.0]
    flat = np.array([2.0, 0.0])
    assert an.contraction_curve(a[:2], b[:2], low, flat).tolist() == [1.0, 0.0]
    # c(0) is exactly 1 by construction.
    rng = np.random.default_rng(0)
    for _ in range(100):
        x, y = rng.normal(size=(2, 5, 19)) * rng.uniform(1e-6, 1e3)
        assert an.contraction_curve(x, y)[0] == 1.0
    # Identical starts: no division by zero, an error naming the field.
    with pytest.raises(ValueError, match=r"^starts: expected \|s_0 - s'_0\|\^2 > 0"):
        an.contraction_curve(a, a)
    with pytest.raises(ValueError, match=r"^starts: .* got 0.0"):
        an.contraction_curve(a[:2], [[0.0, 5.0], [1.0, 1.0]], low, np.array([2.0, 0.0]))
    # Per t over the pairs that reach it: counts, mean, median, interquartile range.
    s = an.summarize_curves([[1.0, 0.5, 0.25], [1.0, 2.0], [1.0]], 3)
    assert s["count"] == [3, 2, 1, 0]
    assert s["mean"][:3] == [1.0, 1.25, 0.25] and s["median"][:3] == [1.0, 1.25, 0.25]
    assert (s["q25"][1], s["q75"][1]) == (0.875, 1.625)  # numpy's linear percentiles
    assert all(math.isnan(s[k][3]) for k in ("mean", "median", "q25", "q75"))


def test_observation_bounds_are_the_agents_the_demos_or_none(trained, demos) -> None:
    info = trained.describe()
    assert not info.obs_spec.low  # the server reports no observation bounds (yet): raw
    assert an.observation_bounds(info, demos) == (None, None, "raw")
    low, high, source = an.observation_bounds(info, demos, "demos")
    every = np.concatenate([ep.obs for ep in demos])
    assert source == "demos"
    np.testing.assert_array_equal(low, every.min(0))
    np.testing.assert_array_equal(high, every.max(0))
    spec = agent_pb2.AgentInfo()
    spec.obs_spec.shape[:] = [-1, 2]
    spec.obs_spec.low[:], spec.obs_spec.high[:] = [0.0, 1.0], [2.0, 3.0]
    low, high, source = an.observation_bounds(spec, demos)
    assert source == "obs_spec" and low.tolist() == [0.0, 1.0] and high.tolist() == [2.0, 3.0]
    assert an.observation_bounds(spec, demos, "raw") == (None, None, "raw")
    with pytest.raises(ValueError, match=r"^bounds: 'demos' needs demonstrations, got none"):
        an.observation_bounds(info, [], "demos")
    with pytest.raises(ValueError, match=r"^bounds: expected one of \['agent', 'demos', 'raw'\]"):
        an.observation_bounds(info, demos, "obs")


@pytest.fixture(scope="module")
def lift_env() -> Iterator[gym.Env]:
    env = ft._quiet_env(LIFT)
    yield env
    env.close()


@pytest.fixture(scope="module")
def lift_agent(server, lift_env) -> Iterator[tuple[dice_rl.Agent, list[dice_rl.Episode]]]:
    """A tiny pretrained lift agent and its 2 clean expert demos."""
    expert = tasks.make_expert(LIFT, 0.0)
    lift_demos = [rollout(lift_env, expert, seed)[0] for seed in range(2)]
    agent = dice_rl.Agent.create(server.address, "lift", TINY_LIFT)
    agent.upload_demos(lift_demos)
    agent.pretrain(progress=False)
    yield agent, lift_demos
    agent.delete()


def test_a_perturbed_start_is_the_reset_moved_by_delta(lift_env, builtin_envs, trained) -> None:
    sim = lift_env.unwrapped._sim
    init = np.array(sim.robots[0].init_qpos)
    action = np.array([0.5, -0.3, 0.2, 0.0, 0.0, 0.1, -1.0], np.float32)

    def episode(obs0: np.ndarray) -> np.ndarray:
        return np.array([obs0, *[lift_env.step(action)[0] for _ in range(4)]])

    plain = episode(lift_env.reset(seed=7)[0])
    same = an.reset_perturbed(lift_env, seed=7, delta=0.0, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(episode(same), plain)  # delta 0: exactly the reset's episode
    moved = an.reset_perturbed(lift_env, seed=7, delta=0.01, rng=np.random.default_rng(1))
    again = an.reset_perturbed(lift_env, seed=7, delta=0.01, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(moved, again)
    diff = np.abs(moved - plain[0])
    assert diff[0:3].max() > 1e-4 and diff[9:11].min() > 0  # the arm (eef) and the cube x, y
    assert diff[7:9].max() == 0 and diff[11] == 0  # the fingers and the cube's height stay
    assert diff.max() < 0.1
    # Only that reset is changed: the robot's init_qpos and the env's reset are restored.
    np.testing.assert_array_equal(sim.robots[0].init_qpos, init)
    assert "_reset_internal" not in vars(sim)
    np.testing.assert_array_equal(lift_env.reset(seed=7)[0], plain[0])
    # An env whose simulator state cannot be set: refused, naming the task.
    with pytest.raises(ValueError, match=r"^task: 'builtin' cannot be perturbed"):
        an.contraction(None, "builtin", env=builtin_envs.envs[0], pairs=1, policies=["expert"])
    # An agent of another task.
    with pytest.raises(ValueError, match=r"^task: 'robosuite/lift' has obs_dim 19 and act_dim 7, "
                       r"expected the agent's 6 and 2"):  # fmt: skip
        an.contraction(trained, LIFT, env=lift_env, pairs=1)


def test_contraction_on_lift_has_one_curve_per_policy_from_c0_1(lift_agent, lift_env) -> None:
    agent, lift_demos = lift_agent
    kw = {"env": lift_env, "pairs": 2, "steps": 6, "demos": lift_demos, "bounds": "demos"}
    result = an.contraction(agent, LIFT, **kw)
    assert list(result["policies"]) == ["prior", "finetuned", "residual", "expert"]
    assert result["reset_seeds"] == [an.RESET_SEED, an.RESET_SEED + 1]
    assert (result["pairs"], result["steps"], result["delta"]) == (2, 6, an.CONTRACTION_DELTA)
    assert result["normalisation"] == "demos" and result["t"] == list(range(7))
    assert len(result["start_sq_distance"]) == 2 and min(result["start_sq_distance"]) > 0
    assert result["skipped_pairs"] == []
    modes = {name: rec["mode"] for name, rec in result["policies"].items()}
    assert modes == {
        "prior": "prior_only", "finetuned": "best_of_n", "residual": "residual",
        "expert": "scripted expert",
    }  # fmt: skip
    for rec in result["policies"].values():
        assert rec["count"] == [2] * 7  # no episode ends within 6 steps
        assert rec["mean"][0] == rec["median"][0] == rec["q25"][0] == rec["q75"][0] == 1.0
        assert all(v > 0 for v in rec["median"])
        assert [e["steps"] for e in rec["episodes"]] == [[6, 6], [6, 6]]
    # Same seeds, same latents: the same numbers.
    prior = an.contraction(agent, LIFT, policies=["prior"], **kw)["policies"]["prior"]
    assert prior == result["policies"]["prior"]
    # Bad arguments name themselves; identical starts (delta 0) are refused.
    with pytest.raises(ValueError, match=r"^delta: expected a finite number > 0, got 0"):
        an.contraction(agent, LIFT, **{**kw, "delta": 0.0})
    with pytest.raises(ValueError, match=r"^pairs: expected an integer >= 1, got 0"):
        an.contraction(agent, LIFT, **{**kw, "pairs": 0})
    with pytest.raises(ValueError, match=r"^policies: expected distinct names"):
        an.contraction(agent, LIFT, policies=["prior", "best"], **kw)


def test_the_cli_writes_the_contraction_of_a_finetune_run(
    server, lift_agent, tmp_path: Path, capsys
) -> None:
    agent, lift_demos = lift_agent
    agent.save("analyze-lift")
    run = tmp_path / "run"
    shutil.copytree(server.data_dir / "checkpoints" / "analyze-lift",
                    run / "server" / "checkpoints" / "analyze-lift")  # fmt: skip
    (run / "state.json").write_text(json.dumps({"checkpoint": "analyze-lift", "task": LIFT}))
    dice_rl.save_episodes(run / "demos.pb", lift_demos)
    argv = ["analyze", "--run", str(run), "--no-critic", "--contraction-pairs", "1"]
    argv += ["--contraction-steps", "4", "--contraction-policies", "prior,expert", "--quiet"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["contraction"]["prior"]["t"] == 4
    assert summary["contraction"]["expert"]["count"] == 1
    result = json.loads((run / "analysis" / "analysis.json").read_text())
    part = result["contraction"]
    assert "critic" not in result and part["task"] == LIFT  # the run's task
    # The agent reports no observation bounds: raw observations, and the JSON says so.
    assert (part["pairs"], part["steps"], part["normalisation"]) == (1, 4, "raw")
    assert "raw observations" in part["normalisation_definition"]
    assert list(part["policies"]) == ["prior", "expert"]
    assert part["policies"]["prior"]["median"][0] == 1.0
    png = (run / "analysis" / "contraction.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (run / "analysis" / "sharpening.png").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--task", LIFT, "--contraction-delta", "0"],
         "--contraction-delta: expected a finite number > 0, got 0.0"),
        (["--task", LIFT, "--contraction-policies", "prior,bogus"],
         "--contraction-policies: expected distinct names of ['prior', 'finetuned'"),
        ([], "--contraction-pairs: needs --task"),
        (["--task", LIFT, "--contraction-bounds", "demos"],
         "--contraction-bounds: 'demos' needs --demos (or --run's demos.pb)"),
    ],
)  # fmt: skip
def test_the_cli_names_a_bad_contraction_flag(trained, tmp_path, capsys, extra, message) -> None:
    argv = ["analyze", "--server", trained.address, "--agent", trained.agent_id, "--no-critic"]
    argv += ["--contraction-pairs", "1", "--out", str(tmp_path), "--quiet", *extra]
    assert main(argv) == 2
    assert f"dice-rl: error: {message}" in capsys.readouterr().err
