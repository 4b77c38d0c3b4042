"""Server reflection as an outside client sees it: grpcio-reflection's descriptor database
(which speaks `grpc.reflection.v1alpha`) against `dice serve` and `dice serve-env`, with
no generated code: messages are built from what reflection returns and sent as bytes."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from google.protobuf import descriptor_pool, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

from conftest import serve_builtin_env

REFLECTION = ["grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection"]


def _services(address: str) -> list[str]:
    with grpc.insecure_channel(address) as channel:
        return sorted(ProtoReflectionDescriptorDatabase(channel).get_services())


def test_dice_serve_lists_only_what_it_serves(server):
    assert _services(server.address) == sorted(
        ["dice.v1.Agent", "grpc.health.v1.Health", *REFLECTION]
    )


def test_dice_serve_env_lists_only_what_it_serves():
    proc, address = serve_builtin_env()
    try:
        assert _services(address) == sorted(["dice.v1.Env", "grpc.health.v1.Health", *REFLECTION])
        with grpc.insecure_channel(address) as channel:
            pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
            assert pool.FindServiceByName("dice.v1.Env").FindMethodByName("Step")
            with pytest.raises(KeyError):
                pool.FindServiceByName("dice.v1.Agent")
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) is not None


def test_a_client_built_from_reflection_alone_acts(server, agent, demos):
    with grpc.insecure_channel(server.address) as channel:
        pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
        act = pool.FindServiceByName("dice.v1.Agent").FindMethodByName("Act")
        # ActRequest's fields use dice.v1.Tensor from tensor.proto: it resolves only if the
        # server sends the file's dependencies too.
        request_cls = message_factory.GetMessageClass(act.input_type)
        reply_cls = message_factory.GetMessageClass(act.output_type)
        tensor = pool.FindMessageTypeByName("dice.v1.Tensor")
        assert tensor.file.name == "dice/v1/tensor.proto"
        obs = np.asarray(demos[0].obs[:2], dtype=np.float32)
        req = request_cls(agent_id=agent.agent_id, seed=0)
        req.obs.dtype = (
            tensor.fields_by_name["dtype"].enum_type.values_by_name["DTYPE_FLOAT32"].number
        )
        req.obs.shape.extend(obs.shape)
        req.obs.data = obs.tobytes()
        req.mode = (
            act.input_type.fields_by_name["mode"]
            .enum_type.values_by_name["ACT_MODE_PRIOR_ONLY"]
            .number
        )
        call = channel.unary_unary(
            f"/{act.containing_service.full_name}/{act.name}",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=reply_cls.FromString,
        )
        reply = call(req, timeout=30)
        chunks = np.frombuffer(reply.chunks.data, dtype=np.float32).reshape(reply.chunks.shape)
        expected = agent.act(obs, mode="prior_only", seed=0).chunks
        np.testing.assert_array_equal(chunks, expected)


def test_unknown_symbols_are_errors_on_an_open_stream(server):
    with grpc.insecure_channel(server.address) as channel:
        db = ProtoReflectionDescriptorDatabase(channel)
        with pytest.raises(KeyError):
            db.FindFileContainingSymbol("dice.v1.NoSuchMessage")
        # The same database (and its stream) still answers.
        assert db.FindFileContainingSymbol("dice.v1.ActRequest").name == "dice/v1/agent.proto"
