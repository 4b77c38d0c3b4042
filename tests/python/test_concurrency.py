"""Many clients at once against one agent: batching, exact push counts, dedup."""

from __future__ import annotations

import threading

import numpy as np

import dice_rl
from dice_rl.pb import agent_pb2
from dice_rl.tensor import to_tensor

from conftest import new_agent

CLIENTS = 32
ACTS = 4
PUSHES = 3
STEPS = 4


def test_concurrent_clients_are_batched_and_counted_exactly(server, demos):
    owner = new_agent(server, demos)
    obs_pool = np.concatenate([ep.obs for ep in demos])
    barrier = threading.Barrier(CLIENTS)
    errors: list[BaseException] = []
    results: dict[int, dict] = {}

    def client(i: int) -> None:
        try:
            with dice_rl.Agent(server.address, owner.agent_id) as agent:
                barrier.wait(timeout=60)
                acts = [agent.act(obs_pool[(i * 7 + j) % len(obs_pool)]) for j in range(ACTS)]
                accepted, resent = 0, 0
                for p in range(PUSHES):
                    rows = obs_pool[(i * 13 + p * STEPS) % (len(obs_pool) - STEPS - 1) :][
                        : STEPS + 1
                    ]
                    last = p == PUSHES - 1
                    args = dict(
                        env_ids=np.full(STEPS, i),
                        obs=rows[:-1],
                        actions=np.stack([a.chunks[0, 0] for a in acts])[:STEPS],
                        rewards=np.eye(STEPS)[-1] * last,
                        terminated=np.eye(STEPS, dtype=bool)[-1] & last,
                        truncated=np.zeros(STEPS, dtype=bool),
                        next_obs=rows[1:],
                    )
                    res = agent.push(**args)
                    assert not res.duplicate and res.accepted == STEPS
                    accepted += res.accepted
                    if i % 4 == 0:  # a deliberate re-send of the same (session, seq_no)
                        req = agent_pb2.PushTransitionsRequest()
                        req.CopyFrom(_request(agent, res.seq_no, args))
                        dup = agent._push_request(req)
                        assert dup.duplicate and dup.accepted == 0
                        resent += 1
                results[i] = {"acts": acts, "accepted": accepted, "resent": resent}
        except BaseException as err:  # reported by the main thread
            errors.append(err)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors[:3]
    assert len(results) == CLIENTS
    for r in results.values():
        assert all(a.chunks.shape == (1, 4, 2) for a in r["acts"])
    stats = owner.stats()
    sent = sum(r["accepted"] for r in results.values())
    resent = sum(r["resent"] for r in results.values())
    assert sent == CLIENTS * PUSHES * STEPS
    assert stats.pushed_steps == sent and stats.counters.env_steps == sent
    assert stats.duplicate_pushes == resent == (CLIENTS // 4) * PUSHES
    assert stats.counters.episodes == CLIENTS
    assert stats.act_requests == CLIENTS * ACTS
    assert stats.act_batches < stats.act_requests or stats.max_batch_rows > 1, stats
    owner.delete()


def _request(agent, seq_no, args):
    dtypes = {"env_ids": np.int64, "terminated": np.bool_, "truncated": np.bool_}
    return agent_pb2.PushTransitionsRequest(
        agent_id=agent.agent_id,
        session=agent.session,
        seq_no=seq_no,
        **{k: to_tensor(v, dtypes.get(k, np.float32)) for k, v in args.items()},
    )
