"""Create, upload, pretrain, act in every mode, push, train, checkpoint, restore."""

from __future__ import annotations

import subprocess

import grpc
import numpy as np
import pytest
import tomllib

import dice_rl

from conftest import (
    CHILD_ENV,
    SMALL,
    dice_binary,
    new_agent,
    proposals,
    run_dice,
    start_server,
    with_proposals,
)

MODES = ("prior_only", "residual", "best_of_n")


def _obs(demos, n=5):
    return np.concatenate([ep.obs for ep in demos])[::7][:n].astype(np.float64)


def _reduce(q_heads, config_toml):
    reduction = tomllib.loads(config_toml)["learner"]["reduction"]
    assert reduction in ("min", "mean"), reduction
    return q_heads.min(axis=0) if reduction == "min" else q_heads.mean(axis=0)


def test_launch_server_is_healthy_and_stops_once(tmp_path):
    srv = start_server(tmp_path)
    info = dice_rl.server_info(srv.address)
    assert {"builtin", "cpu-small"} <= set(info.presets) and info.version
    assert info.max_message_bytes == 64 * 1024 * 1024 and info.device.startswith("cpu")
    assert srv.running
    assert srv.close() == 0  # SIGTERM is a clean shutdown
    assert not srv.running and srv.close() == 0
    with pytest.raises(ConnectionError) as exc:
        dice_rl.server_info(srv.address, timeout=5)
    assert isinstance(exc.value, dice_rl.UnavailableError)
    assert exc.value.code == grpc.StatusCode.UNAVAILABLE
    assert f"cannot reach {srv.address}" in exc.value.message
    assert "is `dice serve` running there?" in exc.value.message


def test_dice_demos_writes_a_file_python_reads(tmp_path):
    out = tmp_path / "builtin.pb"
    run_dice("demos", "--task", "builtin", "--episodes", "5", "--seed", "0", "--out", out)
    episodes = dice_rl.load_episodes(out)
    assert len(episodes) == 5
    for ep in episodes:
        t = len(ep)
        assert ep.obs.shape == (t + 1, 6) and ep.actions.shape == (t, 2)
        assert ep.rewards.shape == (t,)
        assert ep.terminated and ep.rewards.sum() == 1.0


def test_pretrain_streams_progress_and_ends_with_done(server, demos):
    agent = dice_rl.Agent.create(server.address, "builtin", SMALL)
    try:
        assert not agent.info.ready and agent.info.prior_kind == "flow"
        up = agent.upload_demos(demos)
        assert up.episodes == len(demos) and up.steps == sum(len(e) for e in demos)
        assert up.pending_demos == len(demos) and agent.describe().pending_demos == len(demos)
        progress = list(agent.pretrain_iter())
        assert len(progress) >= 2
        assert progress[-1].done and not any(p.done for p in progress[:-1])
        steps = [p.step for p in progress]
        assert steps == sorted(steps) and steps[-1] == progress[-1].total == 200
        assert np.isfinite(progress[-1].train_loss) and progress[-1].demo_transitions > 0
        info = agent.describe()
        assert info.ready and info.pending_demos == 0
        assert agent.stats().demo_transitions == progress[-1].demo_transitions
    finally:
        agent.delete()
    with pytest.raises(dice_rl.NotFoundError):
        dice_rl.Agent(server.address, agent.agent_id)


def test_pretrain_returns_the_final_progress(server, demos):
    agent = dice_rl.Agent.create(server.address, "builtin", {**SMALL, "pretrain.steps": 30})
    agent.upload_demos(demos[:5])
    final = agent.pretrain(progress=True)
    assert final.done and final.step == 30
    agent.delete()
    agent.close()  # idempotent after delete


@pytest.mark.parametrize("mode", ["prior_only", "residual"])
def test_single_latent_modes_return_one_chunk_per_state(agent, demos, mode):
    obs = _obs(demos)
    r = agent.act(obs, mode=mode, seed=1, request_id=f"req-{mode}")
    assert r.chunks.shape == (5, agent.horizon, agent.act_dim) == (5, 4, 2)
    assert r.chunks.dtype == np.float32 and np.all(np.isfinite(r.chunks))
    assert r.q.shape == (5,) and r.chosen.shape == (5,) and r.chosen.dtype == np.int64
    assert np.all(r.chosen == 0)
    assert r.candidates is None and r.q_heads is None
    assert r.request_id == f"req-{mode}" and r.timings.total_us > 0


def test_best_of_n_returns_candidates_and_picks_the_highest_reduced_q(agent, demos):
    obs = _obs(demos)
    k = 6
    r = agent.act(obs, mode="best_of_n", k=k, seed=2, return_candidates=True)
    heads = agent.info.critic_heads
    assert r.candidates.shape == (5, k, 4, 2)
    assert r.q_heads.shape == (heads, 5, k)
    assert np.all((r.chosen >= 0) & (r.chosen < k))
    np.testing.assert_allclose(r.chunks, r.candidates[np.arange(5), r.chosen], atol=1e-6)
    reduced = _reduce(r.q_heads, agent.info.config_toml)
    np.testing.assert_allclose(r.q, reduced.max(axis=1), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(r.chosen, reduced.argmax(axis=1))


def test_one_dimensional_obs_keeps_a_leading_state_axis(agent, demos):
    r = agent.act(demos[0].obs[0], mode="best_of_n", seed=4)
    assert r.chunks.shape == (1, 4, 2) and r.q.shape == (1,)


def test_same_seed_same_actions_and_other_seed_other_actions(agent, demos):
    obs = _obs(demos)
    for mode in MODES:
        a = agent.act(obs, mode=mode, seed=9)
        b = agent.act(obs, mode=mode, seed=9)
        np.testing.assert_allclose(a.chunks, b.chunks, atol=1e-5)
        np.testing.assert_allclose(a.q, b.q, atol=1e-5)
    c = agent.act(obs, mode="prior_only", seed=10)
    assert not np.allclose(agent.act(obs, mode="prior_only", seed=9).chunks, c.chunks)


def test_act_stream_answers_in_order(agent, demos):
    obs = _obs(demos)
    replies = list(
        agent.act_stream(
            [{"obs": obs[i : i + 1], "seed": i, "request_id": f"s{i}"} for i in range(5)]
        )
    )
    assert [r.request_id for r in replies] == [f"s{i}" for i in range(5)]
    for i, r in enumerate(replies):
        assert isinstance(r, dice_rl.ActResult)
        single = agent.act(obs[i : i + 1], seed=i)
        np.testing.assert_allclose(r.chunks, single.chunks, atol=1e-5)


def _push_episode(agent, demos, env_id=0, steps=12):
    ep = demos[1]
    obs = ep.obs[: steps + 1]
    return agent.push(
        env_ids=np.full(steps, env_id),
        obs=obs[:-1],
        actions=ep.actions[:steps],
        rewards=np.eye(steps)[-1],
        terminated=np.eye(steps, dtype=bool)[-1],
        truncated=np.zeros(steps, dtype=bool),
        next_obs=obs[1:],
    )


def test_push_train_checkpoint_and_restore(server, demos):
    a = new_agent(server, demos)
    b = c = None
    try:
        pushed = _push_episode(a, demos)
        assert pushed.accepted == 12 and not pushed.duplicate and pushed.env_steps == 12
        assert pushed.committed > 0
        stats = a.stats()
        assert stats.pushed_steps == 12 and stats.counters.env_steps == 12
        assert stats.online_transitions == pushed.committed and stats.counters.episodes == 1
        v0 = a.describe().policy_version
        trained = a.train(5)
        assert trained["steps"] == 5 and trained["grad_steps"] == 5
        assert "critic/loss" in trained["losses"], sorted(trained["losses"])
        assert all(np.isfinite(v) for v in trained["losses"].values())
        assert any(name.startswith("actor/") for name in trained["losses"])
        assert trained["policy_version"] > v0

        saved = a.save("rt-ckpt")
        assert saved.name == "rt-ckpt" and saved.bytes > 0 and saved.counters.grad_steps == 5
        names = {ck.name for ck in dice_rl.list_checkpoints(server.address)}
        assert "rt-ckpt" in names

        b = dice_rl.Agent.create(server.address, checkpoint="rt-ckpt")
        info = b.describe()
        assert info.ready and info.counters.grad_steps == 5 and info.counters.env_steps == 12
        obs = _obs(demos)
        for mode in MODES:
            ra = a.act(obs, mode=mode, seed=21)
            rb = b.act(obs, mode=mode, seed=21)
            np.testing.assert_allclose(ra.chunks, rb.chunks, atol=1e-5, err_msg=mode)
            np.testing.assert_allclose(ra.q, rb.q, atol=1e-5, err_msg=mode)

        c = new_agent(server, demos, seed=99)
        assert not np.allclose(
            c.act(obs, mode="best_of_n", seed=21).chunks,
            a.act(obs, mode="best_of_n", seed=21).chunks,
        )
        loaded = c.load("rt-ckpt")
        assert loaded.counters.grad_steps == 5
        np.testing.assert_allclose(
            c.act(obs, mode="best_of_n", seed=21).chunks,
            a.act(obs, mode="best_of_n", seed=21).chunks,
            atol=1e-5,
        )
        # The checkpoint carries the replay: the restored agent reports the same buffers.
        sa, sb = a.stats(), b.stats()
        assert (sb.demo_transitions, sb.online_transitions) == (
            sa.demo_transitions,
            sa.online_transitions,
        )
    finally:
        for x in (a, b, c):
            if x is not None:
                x.delete()


def test_background_training_runs_gradient_steps(server, demos):
    on = dice_rl.Agent.create(server.address, "builtin", SMALL, background_training=True)
    assert on.info.background_training and on.describe().background_training
    on.delete()
    a = new_agent(server, demos, **{"learner.learning_starts": 0})
    try:
        assert a.set_background_training(True).background_training
        for env_id in range(4):
            _push_episode(a, demos, env_id=env_id)
        import time

        deadline = time.monotonic() + 60
        while a.stats().counters.grad_steps == 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert a.stats().counters.grad_steps > 0
        # Pushes keep the learner busy while it is switched off.
        for env_id in range(4, 8):
            _push_episode(a, demos, env_id=env_id)
        assert not a.set_background_training(False).background_training
        # Once off, no step follows and acting uses the newest weights (the ones a
        # checkpoint saves), not a snapshot published some steps before.
        counters = a.stats().counters
        reply = a.act(demos[0].obs[:1], mode="best_of_n", seed=1)
        assert reply.policy_version == counters.policy_version
        time.sleep(0.5)
        assert a.stats().counters.grad_steps == counters.grad_steps
    finally:
        a.delete()


def test_external_prior_scores_the_clients_proposals_and_trains_on_them(server, demos):
    ext = {**SMALL, "prior.kind": "external", "replay.proposal_cache": 4}
    a = dice_rl.Agent.create(server.address, "builtin", ext)
    try:
        assert a.info.prior_kind == "external"
        rng = np.random.default_rng(0)
        with pytest.raises(dice_rl.InvalidArgumentError, match="proposal_noise"):
            a.upload_demos(demos[:1])
        a.upload_demos(with_proposals(demos))
        a.pretrain(progress=False)
        assert a.describe().ready
        assert a.stats().demo_transitions == sum(len(e) for e in demos)
        s, k = 3, 5
        obs = _obs(demos, s)
        noise, base = proposals(rng, s, m=k)
        r = a.act(obs, mode="best_of_n", k=k, base_chunks=base, noise=noise, return_candidates=True)
        assert r.candidates.shape == (s, k, 4, 2) and r.q_heads.shape[1:] == (s, k)
        assert np.all((r.chosen >= 0) & (r.chosen < k))
        reduced = _reduce(r.q_heads, a.info.config_toml)
        np.testing.assert_allclose(r.q, reduced.max(axis=1), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(r.chunks, r.candidates[np.arange(s), r.chosen], atol=1e-6)
        prior = a.act(obs, mode="prior_only", base_chunks=base[:, :1], noise=noise[:, :1])
        # The residual is zero-initialised: the prior-only chunk is the client's proposal.
        np.testing.assert_allclose(prior.chunks, base[:, 0], atol=1e-4)

        # Pushes carry the proposals; replay keeps them, so training never calls the prior.
        ep = demos[0]
        t = len(ep)
        done = np.zeros(t, bool)
        done[-1] = True
        steps = dict(
            env_ids=np.zeros(t, np.int64),
            obs=ep.obs[:-1],
            actions=ep.actions,
            rewards=ep.rewards,
            terminated=done,
            truncated=np.zeros(t, bool),
            next_obs=ep.obs[1:],
        )
        before = a.stats()
        with pytest.raises(dice_rl.InvalidArgumentError, match="proposal_noise"):
            a.push(**steps)
        noise, chunks = proposals(rng, t)
        with pytest.raises(dice_rl.InvalidArgumentError, match="final_proposal_noise"):
            a.push(**steps, proposal_noise=noise, proposal_chunks=chunks)
        assert a.stats().pushed_steps == before.pushed_steps
        fnoise, fchunks = proposals(rng, 1)
        ack = a.push(
            **steps,
            proposal_noise=noise,
            proposal_chunks=chunks,
            final_proposal_noise=fnoise,
            final_proposal_chunks=fchunks,
        )
        assert ack.accepted == t and ack.committed == t
        assert a.stats().online_transitions == t
        out = a.train(3)
        assert out["grad_steps"] == 3 and np.isfinite(out["losses"]["critic/loss"])
    finally:
        a.delete()


def test_serve_refuses_a_data_dir_it_cannot_write_before_listening(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for bad in ("/proc/dice-no-such-dir", str(blocker / "data")):
        proc = subprocess.run(
            [str(dice_binary()), "serve", "--data-dir", bad, "--addr", "127.0.0.1:0"],
            capture_output=True, text=True, timeout=60, env={**CHILD_ENV, "RUST_BACKTRACE": "0"},
        )  # fmt: skip
        assert proc.returncode != 0
        assert "listening on" not in proc.stdout
        assert "--data-dir" in proc.stderr and bad in proc.stderr, proc.stderr
