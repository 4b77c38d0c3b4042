"""Every validation rule: the gRPC code, a message naming field / expected / actual,
nothing stored, and the server still serving afterwards."""

from __future__ import annotations

import re
import uuid

import grpc
import numpy as np
import pytest

import dice_rl
from dice_rl.client import act_request
from dice_rl.pb import agent_pb2, agent_pb2_grpc, tensor_pb2
from dice_rl.tensor import to_tensor

from conftest import SMALL, external_agent, new_agent, start_server

INVALID = grpc.StatusCode.INVALID_ARGUMENT


@pytest.fixture(scope="module")
def stub(server):
    with grpc.insecure_channel(server.address) as channel:
        yield agent_pb2_grpc.AgentStub(channel)


def _stored(agent):
    s = agent.stats()
    return (
        s.pushed_steps,
        s.counters.env_steps,
        s.staged_steps,
        s.online_transitions,
        s.demo_transitions,
        s.duplicate_pushes,
        s.counters.episodes,
        s.act_requests,
    )


def _refused(call, request, code, *words):
    with pytest.raises(grpc.RpcError) as exc:
        call(request)
    err = exc.value
    assert err.code() == code, (err.code(), err.details())
    text = err.details().lower()
    for w in words:
        assert w.lower() in text, f"{w!r} not in {err.details()!r}"
    return err.details()


def _still_serves(agent, obs):
    r = agent.act(obs, mode="prior_only", seed=0)
    assert r.chunks.shape == (len(obs), 4, 2)


def _rows(demos, n=3):
    ep = demos[2]
    return {
        "env_ids": np.arange(n),
        "obs": ep.obs[:n],
        "actions": ep.actions[:n],
        "rewards": np.zeros(n),
        "terminated": np.zeros(n, dtype=bool),
        "truncated": np.zeros(n, dtype=bool),
        "next_obs": ep.obs[1 : n + 1],
    }


def _push_req(agent_id, rows, session=None, seq_no=0, **raw):
    dtypes = {"env_ids": np.int64, "terminated": np.bool_, "truncated": np.bool_}
    fields = {k: to_tensor(v, dtypes.get(k, np.float32)) for k, v in rows.items()}
    fields.update(raw)
    return agent_pb2.PushTransitionsRequest(
        agent_id=agent_id, session=session or uuid.uuid4().hex, seq_no=seq_no, **fields
    )


# -- Act -------------------------------------------------------------------------------


def test_act_rejects_float64_obs(agent, stub, demos):
    obs = demos[0].obs[:2]
    before = _stored(agent)
    req = act_request(agent.agent_id, obs)
    req.obs.CopyFrom(to_tensor(obs, np.float64))
    msg = _refused(stub.Act, req, INVALID, "obs")
    assert re.search("float32", msg, re.I) and re.search("float64", msg, re.I), msg
    assert _stored(agent) == before
    _still_serves(agent, obs)


def test_act_rejects_wrong_obs_shape(agent, stub, demos):
    before = _stored(agent)
    req = act_request(agent.agent_id, np.zeros((2, 5)))
    _refused(stub.Act, req, INVALID, "obs", "6", "5")
    with pytest.raises(dice_rl.InvalidArgumentError, match="obs") as exc:
        agent.act(np.zeros((2, 5)))
    assert isinstance(exc.value, ValueError) and exc.value.code == INVALID
    assert _stored(agent) == before
    _still_serves(agent, demos[0].obs[:2])


def test_act_rejects_data_not_matching_shape(agent, stub, demos):
    before = _stored(agent)
    req = act_request(agent.agent_id, np.zeros((2, 6)))
    req.obs.data = b"\0" * 40
    _refused(stub.Act, req, INVALID, "obs", "48", "40")
    assert _stored(agent) == before
    _still_serves(agent, demos[0].obs[:2])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_act_rejects_non_finite_obs(agent, stub, demos, bad):
    obs = np.array(demos[0].obs[:2])
    obs[1, 3] = bad
    before = _stored(agent)
    msg = _refused(stub.Act, act_request(agent.agent_id, obs), INVALID, "obs[1][3]", "finite")
    assert str(bad).lower() in msg.lower(), msg  # the actual value: nan / inf / -inf
    assert _stored(agent) == before
    _still_serves(agent, demos[0].obs[:2])


def test_act_rejects_k_over_max_k(agent, demos):
    max_k = agent.info.max_k
    before = _stored(agent)
    with pytest.raises(dice_rl.InvalidArgumentError) as exc:
        agent.act(demos[0].obs[:1], mode="best_of_n", k=max_k + 1)
    assert "k" in exc.value.message and str(max_k) in exc.value.message
    assert str(max_k + 1) in exc.value.message
    assert _stored(agent) == before
    _still_serves(agent, demos[0].obs[:1])


@pytest.mark.parametrize(("field", "value"), [("k", -1), ("k", 0), ("k", 2.5), ("seed", -3)])
def test_act_arguments_out_of_range_are_named_before_sending(agent, demos, field, value):
    before = _stored(agent)
    with pytest.raises(ValueError, match=rf"^{field}: expected an integer .* got {value!r}$"):
        agent.act(demos[0].obs[:1], mode="best_of_n", **{field: value})
    assert _stored(agent) == before  # nothing reached the server


def test_act_before_pretraining_fails_precondition(server, demos):
    fresh = dice_rl.Agent.create(server.address, "builtin", SMALL)
    try:
        with pytest.raises(dice_rl.FailedPreconditionError) as exc:
            fresh.act(demos[0].obs[:1])
        assert isinstance(exc.value, RuntimeError) and exc.value.message
        assert fresh.stats().act_requests == 0
    finally:
        fresh.delete()


def test_external_prior_needs_a_proposal_cache(server):
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"replay\.proposal_cache") as exc:
        dice_rl.Agent.create(server.address, "builtin", {**SMALL, "prior.kind": "external"})
    assert "expected >= 1" in exc.value.message and "got 0" in exc.value.message


def test_external_prior_requires_base_chunks(server, demos):
    ext = external_agent(server, demos)
    try:
        with pytest.raises(dice_rl.DiceError) as exc:
            ext.act(demos[0].obs[:2], mode="best_of_n")
        assert exc.value.code in (INVALID, grpc.StatusCode.FAILED_PRECONDITION)
        assert "base_chunks" in exc.value.message
        base = np.zeros((2, 3, 4, 2))
        with pytest.raises(dice_rl.InvalidArgumentError, match="noise"):
            ext.act(demos[0].obs[:2], mode="best_of_n", k=3, base_chunks=base, noise=base[:, :2])
        with pytest.raises(dice_rl.InvalidArgumentError, match="base_chunks"):
            ext.act(demos[0].obs[:2], mode="best_of_n", k=4, base_chunks=base, noise=base)
        assert ext.stats().act_requests == 0
        ok = ext.act(demos[0].obs[:2], mode="best_of_n", k=3, base_chunks=base, noise=base)
        assert ok.chunks.shape == (2, 4, 2)
    finally:
        ext.delete()


def test_a_server_side_prior_takes_latents_of_the_right_shape_and_no_base_chunks(
    agent, stub, demos
):
    obs = demos[0].obs[:1]
    z = np.random.default_rng(0).normal(size=(1, 16, 4, 2)).astype(np.float32)
    # The latents choose the candidates: the same latents, the same reply, whatever the seed.
    r1 = agent.act(obs, mode="best_of_n", k=16, noise=z, seed=1, return_candidates=True)
    r2 = agent.act(obs, mode="best_of_n", k=16, noise=z, seed=2, return_candidates=True)
    np.testing.assert_array_equal(r1.candidates, r2.candidates)
    r3 = agent.act(obs, mode="best_of_n", k=16, seed=1, return_candidates=True)
    assert np.abs(r3.candidates - r1.candidates).max() > 1e-4
    before = _stored(agent)  # the refused requests below count nothing
    req = act_request(agent.agent_id, obs, mode="best_of_n", k=16, noise=z[:, :8])
    msg = _refused(stub.Act, req, INVALID, "`noise.shape`", "[N, 16, 4, 2]")
    assert "`base_chunks`" not in msg
    req = act_request(agent.agent_id, obs, mode="best_of_n", k=16, base_chunks=z)
    _refused(stub.Act, req, INVALID, "`base_chunks`", "server-side")
    req = act_request(agent.agent_id, obs, mode="best_of_n", k=16, base_chunks=z, noise=z)
    _refused(stub.Act, req, INVALID, "`base_chunks`", "server-side")
    assert _stored(agent) == before


def test_a_second_pretrain_while_one_runs_says_so(server, demos):
    fresh = dice_rl.Agent.create(server.address, "builtin", {**SMALL, "pretrain.steps": 3000})
    try:
        fresh.upload_demos(demos[:4])
        first = fresh.pretrain_iter()
        next(first)  # the first progress message: pretraining is running
        with pytest.raises(dice_rl.FailedPreconditionError) as exc:
            fresh.pretrain(progress=False)
        assert "is pretraining now" in exc.value.message, exc.value.message
        assert "no demonstrations" not in exc.value.message
        rest = list(first)
        assert rest and rest[-1].done
        fresh.act(demos[0].obs[:1], mode="prior_only", seed=0)  # the first one finished
    finally:
        fresh.delete()


def test_unknown_agent_is_not_found(stub, server):
    req = act_request("no-such-agent", np.zeros((1, 6)))
    _refused(stub.Act, req, grpc.StatusCode.NOT_FOUND, "no-such-agent")
    _refused(stub.GetStats, agent_pb2.AgentRef(agent_id="no-such-agent"), grpc.StatusCode.NOT_FOUND)
    with pytest.raises(dice_rl.NotFoundError) as exc:
        dice_rl.Agent(server.address, "no-such-agent")
    assert isinstance(exc.value, LookupError)


# -- PushTransitions -------------------------------------------------------------------


def test_push_rejects_batch_sizes_that_disagree(agent, stub, demos):
    rows = _rows(demos)
    rows["actions"] = rows["actions"][:2]
    before = _stored(agent)
    _refused(stub.PushTransitions, _push_req(agent.agent_id, rows), INVALID, "actions", "3", "2")
    assert _stored(agent) == before
    assert agent.push(**_rows(demos)).accepted == 3  # still serving, counts move


@pytest.mark.parametrize("field", ["obs", "next_obs", "rewards", "actions"])
def test_push_rejects_non_finite_values(agent, stub, demos, field):
    rows = _rows(demos)
    rows[field] = np.array(rows[field], dtype=np.float32)
    rows[field].reshape(-1)[1] = np.nan
    before = _stored(agent)
    _refused(stub.PushTransitions, _push_req(agent.agent_id, rows), INVALID, field, "finite", "nan")
    rows[field].reshape(-1)[1] = np.inf
    _refused(stub.PushTransitions, _push_req(agent.agent_id, rows), INVALID, field, "finite", "inf")
    assert _stored(agent) == before
    assert agent.push(**_rows(demos)).accepted == 3  # still serving, counts move


def test_push_rejects_wrong_dtypes(agent, stub, demos):
    rows = _rows(demos)
    before = _stored(agent)
    req = _push_req(agent.agent_id, rows, env_ids=to_tensor(rows["env_ids"], np.float32))
    msg = _refused(stub.PushTransitions, req, INVALID, "env_ids")
    assert re.search("int64", msg, re.I), msg
    req = _push_req(agent.agent_id, rows, terminated=to_tensor(rows["terminated"], np.float32))
    _refused(stub.PushTransitions, req, INVALID, "terminated")
    req = _push_req(agent.agent_id, rows, rewards=to_tensor(rows["rewards"], np.float64))
    _refused(stub.PushTransitions, req, INVALID, "rewards")
    assert _stored(agent) == before
    assert agent.push(**_rows(demos)).accepted == 3  # still serving, counts move


def test_push_seq_no_gap_fails_precondition(agent, stub, demos):
    rows = _rows(demos)
    session = uuid.uuid4().hex
    first = stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=10))
    assert first.accepted == 3 and not first.duplicate
    before = _stored(agent)
    msg = _refused(
        stub.PushTransitions,
        _push_req(agent.agent_id, rows, session, seq_no=12),
        grpc.StatusCode.FAILED_PRECONDITION,
        "11",
        "12",
    )
    assert "seq" in msg.lower()
    assert _stored(agent) == before
    nxt = stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=11))
    assert nxt.accepted == 3


def test_push_before_the_sessions_first_seq_no_is_refused_not_acknowledged(agent, stub, demos):
    # seq_no 9 was never stored on a session that began at 10: answering it as a duplicate
    # would tell the client its data is safe while it was dropped.
    rows = _rows(demos)
    session = uuid.uuid4().hex
    assert stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=10)).accepted
    assert stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=11)).accepted
    before = _stored(agent)
    msg = _refused(
        stub.PushTransitions,
        _push_req(agent.agent_id, rows, session, seq_no=9),
        grpc.StatusCode.FAILED_PRECONDITION,
        "seq_no",
        "10..=11",
        "got 9",
    )
    assert "12" in msg  # the next expected value
    assert _stored(agent) == before
    # Every stored value is still a duplicate, the next one is stored.
    for seq in (10, 11):
        dup = stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=seq))
        assert dup.duplicate and dup.accepted == 0
    assert stub.PushTransitions(_push_req(agent.agent_id, rows, session, seq_no=12)).accepted == 3


def _agent_ids(stub):
    return sorted(a.agent_id for a in stub.ListAgents(agent_pb2.ListAgentsRequest()).agents)


def test_duplicate_agent_id_is_already_exists(server, agent, stub):
    before = _agent_ids(stub)
    with pytest.raises(dice_rl.AlreadyExistsError) as exc:
        dice_rl.Agent.create(server.address, "builtin", SMALL, agent_id=agent.agent_id)
    assert exc.value.code == grpc.StatusCode.ALREADY_EXISTS
    assert agent.agent_id in exc.value.message and "agent_id" in exc.value.message
    assert isinstance(exc.value, ValueError)
    assert _agent_ids(stub) == before
    agent.stats()  # the existing agent is untouched


def test_missing_checkpoint_is_not_found_without_server_paths(server, agent, stub, demos):
    before = _stored(agent)
    for call, req, field in [
        (
            stub.CreateAgent,
            agent_pb2.CreateAgentRequest(agent_id="from-nothing", checkpoint="no-such-ckpt"),
            "checkpoint",
        ),
        (
            stub.LoadCheckpoint,
            agent_pb2.LoadCheckpointRequest(agent_id=agent.agent_id, name="no-such-ckpt"),
            "name",
        ),
    ]:
        msg = _refused(call, req, grpc.StatusCode.NOT_FOUND, field, "no-such-ckpt", "saved:")
        assert "/" not in msg, f"a server path leaked: {msg!r}"
    assert _stored(agent) == before
    assert "from-nothing" not in _agent_ids(stub)
    _still_serves(agent, demos[0].obs[:2])


def test_duplicate_push_is_acknowledged_and_not_stored(agent, demos):
    rows = _rows(demos)
    res = agent.push(**rows)
    assert res.accepted == 3 and not res.duplicate
    before = _stored(agent)
    req = _push_req(agent.agent_id, rows, agent.session, seq_no=res.seq_no)
    dup = agent._push_request(req)
    assert dup.duplicate and dup.accepted == 0 and dup.env_steps == res.env_steps
    after = _stored(agent)
    assert after[:5] == before[:5] and after[5] == before[5] + 1
    assert agent.push(**rows).seq_no == res.seq_no + 1


# -- UploadDemos and ActStream ---------------------------------------------------------


def test_malformed_demo_in_the_middle_stores_no_episode(server, demos):
    fresh = dice_rl.Agent.create(server.address, "builtin", SMALL)
    try:
        bad = demos[1].to_proto()
        bad.rewards.CopyFrom(to_tensor(demos[1].rewards[:-1]))  # T-1 rewards for T actions
        stream = [demos[0], demos[2], bad, demos[3]]
        with pytest.raises(dice_rl.InvalidArgumentError) as exc:
            fresh.upload_demos(stream)
        assert "episodes[2]" in exc.value.message and "rewards" in exc.value.message
        t = len(demos[1])
        assert str(t) in exc.value.message and str(t - 1) in exc.value.message
        assert fresh.describe().pending_demos == 0
        ok = fresh.upload_demos(demos[:2])
        assert ok.episodes == 2 and fresh.describe().pending_demos == 2
    finally:
        fresh.delete()


def test_act_stream_error_reply_keeps_the_stream_going(agent, demos):
    obs = demos[0].obs[:2]
    bad = act_request(agent.agent_id, np.zeros((2, 5)), request_id="bad")
    replies = list(
        agent.act_stream(
            [
                {"obs": obs, "request_id": "a", "seed": 1},
                bad,
                {"obs": obs, "request_id": "b", "seed": 2},
            ]
        )
    )
    assert [r.request_id for r in replies] == ["a", "bad", "b"]
    assert isinstance(replies[0], dice_rl.ActResult) and isinstance(replies[2], dice_rl.ActResult)
    err = replies[1]
    assert isinstance(err, dice_rl.InvalidArgumentError) and "obs" in err.message
    np.testing.assert_allclose(replies[2].chunks, agent.act(obs, seed=2).chunks, atol=1e-5)


# -- message size ----------------------------------------------------------------------


def test_oversize_message_is_resource_exhausted(tmp_path):
    limit = 64 * 1024
    with start_server(tmp_path, "--max-message-bytes", str(limit)) as small:
        info = dice_rl.server_info(small.address)
        assert info.max_message_bytes == limit
        big = np.zeros((limit // 24 + 100, 6))  # > limit bytes of float32
        req = act_request("x", big)
        assert req.ByteSize() > limit
        opts = [("grpc.max_send_message_length", 16 * limit)]
        with grpc.insecure_channel(small.address, options=opts) as channel:
            raw = agent_pb2_grpc.AgentStub(channel)
            _refused(raw.Act, req, grpc.StatusCode.RESOURCE_EXHAUSTED)
            assert raw.GetServerInfo(agent_pb2.GetServerInfoRequest()).max_message_bytes == limit
        agent = dice_rl.Agent.create(small.address, "builtin", SMALL)
        with pytest.raises(dice_rl.ResourceExhaustedError):
            agent.act(big)  # refused by the client channel at the advertised limit
        assert agent.describe().agent_id == agent.agent_id


def test_a_reply_over_the_limit_is_resource_exhausted_too(tmp_path, demos):
    limit = 64 * 1024
    with start_server(tmp_path, "--max-message-bytes", str(limit)) as small:
        agent = new_agent(small, demos)
        obs = demos[0].obs[:8]
        # 8 states x 256 candidates of [4, 2] float32 is 64 KiB of candidates alone.
        req = act_request(
            agent.agent_id, obs, mode="best_of_n", k=256, seed=1, return_candidates=True
        )
        assert req.ByteSize() < limit
        with grpc.insecure_channel(small.address) as channel:
            raw = agent_pb2_grpc.AgentStub(channel)
            text = _refused(raw.Act, req, grpc.StatusCode.RESOURCE_EXHAUSTED, "too large")
            assert str(limit) in text
            fits = act_request(
                agent.agent_id, obs[:2], mode="best_of_n", k=256, seed=1, return_candidates=True
            )
            assert list(raw.Act(fits).candidates.shape)[:2] == [2, 256]
        _still_serves(agent, obs)


def test_an_empty_agent_id_is_invalid_not_unknown(stub):
    for call, req in (
        (stub.DescribeAgent, agent_pb2.AgentRef(agent_id="")),
        (stub.Act, act_request("", np.zeros((1, 6)))),
        (stub.UploadDemos, iter([agent_pb2.UploadDemosRequest()])),
    ):
        _refused(call, req, INVALID, "agent_id")


def test_tensor_dtype_unspecified_is_refused(agent, stub):
    req = act_request(agent.agent_id, np.zeros((1, 6)))
    req.obs.dtype = tensor_pb2.DTYPE_UNSPECIFIED
    _refused(stub.Act, req, INVALID, "obs")
