"""Choosing the prior among pretraining checkpoints (`SelectPrior`), against `dice serve`."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

import dice_rl
from dice_rl.pb import agent_pb2, agent_pb2_grpc
from dice_rl.tensor import to_tensor

from conftest import SMALL

OBS = np.array([[0.2, 0.8, 0.1, 0.0, 0.1, 1.4], [-0.5, 0.7, 0.3, 0.0, -0.8, 1.3]], np.float32)


def prior_chunks(agent: dice_rl.Agent) -> np.ndarray:
    """The prior's chunks for `OBS` with fixed latents (seeded)."""
    return np.asarray(agent.act(OBS, mode="prior_only", seed=7).chunks)


def test_each_kept_checkpoint_can_become_the_prior(server, demos):
    cfg = {**SMALL, "pretrain.steps": 300, "pretrain.checkpoint_every": 100}
    agent = dice_rl.Agent.create(server.address, "builtin", cfg)
    try:
        assert tuple(agent.describe().prior_checkpoints) == ()  # nothing kept before pretraining
        agent.upload_demos(demos)
        done = agent.pretrain(progress=False)
        assert done.checkpoint_steps == (100, 200, 300)
        assert tuple(agent.describe().prior_checkpoints) == done.checkpoint_steps
        assert done.chosen_step == 300
        last = prior_chunks(agent)
        demo_rows = agent.stats().demo_transitions
        versions = [agent.describe().policy_version]
        by_step = {}
        for step in done.checkpoint_steps:
            info = agent.select_prior(step)
            versions.append(info.policy_version)
            by_step[step] = prior_chunks(agent)
            assert agent.stats().demo_transitions == demo_rows  # the demo buffer is rebuilt
        # Selecting the last checkpoint gives back exactly the prior pretraining chose.
        np.testing.assert_array_equal(by_step[300], last)
        assert not np.allclose(by_step[100], by_step[300])
        assert versions == sorted(set(versions)), versions  # each selection publishes
        with pytest.raises(dice_rl.DiceError) as err:
            agent.select_prior(150)
        assert err.value.code == grpc.StatusCode.NOT_FOUND
        assert "150" in err.value.message and "[100, 200, 300]" in err.value.message
        # The service keeps serving and the chosen prior stays in place.
        np.testing.assert_array_equal(prior_chunks(agent), by_step[300])
    finally:
        agent.delete()


def test_a_prior_cannot_change_once_online_data_arrived(server, demos):
    agent = dice_rl.Agent.create(server.address, "builtin", SMALL)
    try:
        with pytest.raises(dice_rl.DiceError) as err:
            agent.select_prior(200)
        assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION
        agent.upload_demos(demos)
        steps = agent.pretrain(progress=False).checkpoint_steps
        ep = demos[0]
        t = len(ep.rewards)
        agent.push(
            np.zeros(t, np.int64), ep.obs[:-1], ep.actions, ep.rewards,
            np.arange(t) == t - 1, np.zeros(t, bool), ep.obs[1:],
        )  # fmt: skip
        before = prior_chunks(agent)
        with pytest.raises(dice_rl.DiceError) as err:
            agent.select_prior(steps[0])
        assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION
        assert "env steps" in err.value.message
        np.testing.assert_array_equal(prior_chunks(agent), before)
    finally:
        agent.delete()


def test_a_loaded_checkpoint_brings_no_sessions_or_prior_checkpoints_of_the_replaced_state(
    server, demos
):
    cfg = {**SMALL, "pretrain.checkpoint_every": 100}
    agent = dice_rl.Agent.create(server.address, "builtin", cfg)
    name = f"load-{agent.agent_id}"
    channel = grpc.insecure_channel(server.address)
    stub = agent_pb2_grpc.AgentStub(channel)
    try:
        agent.upload_demos(demos)
        assert agent.pretrain(progress=False).checkpoint_steps == (100, 200)
        agent.save(name)
        ep = demos[0]
        req = agent_pb2.PushTransitionsRequest(
            agent_id=agent.agent_id, session="s", seq_no=0,
            env_ids=to_tensor(np.zeros(3), np.int64), obs=to_tensor(ep.obs[:3]),
            actions=to_tensor(ep.actions[:3]), rewards=to_tensor(np.zeros(3)),
            terminated=to_tensor(np.zeros(3), np.bool_),
            truncated=to_tensor(np.zeros(3), np.bool_), next_obs=to_tensor(ep.obs[1:4]),
        )  # fmt: skip
        first = stub.PushTransitions(req)
        assert (first.accepted, first.duplicate) == (3, False)
        assert stub.PushTransitions(req).duplicate  # held, so a retry stores nothing
        info = agent.load(name)
        # The checkpoint was saved before the push: the loaded state does not hold it.
        assert tuple(info.prior_checkpoints) == () and info.pending_demos == 0
        with pytest.raises(dice_rl.DiceError) as err:
            agent.select_prior(100)
        assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION
        assert "loaded" in err.value.message
        again = stub.PushTransitions(req)
        assert (again.accepted, again.duplicate) == (3, False)
        assert again.env_steps == first.env_steps
        assert stub.PushTransitions(req).duplicate
    finally:
        channel.close()
        agent.delete()
