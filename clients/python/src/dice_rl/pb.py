"""The generated protobuf messages and gRPC stubs of the dice.v1 contract.

Example:
    >>> from dice_rl import pb
    >>> pb.tensor_pb2.DTYPE_FLOAT32
    1
"""

from dice_rl._proto.dice.v1 import (
    agent_pb2,
    agent_pb2_grpc,
    env_pb2,
    env_pb2_grpc,
    tensor_pb2,
)

__all__ = ["agent_pb2", "agent_pb2_grpc", "env_pb2", "env_pb2_grpc", "tensor_pb2"]
