"""Generated protobuf and gRPC stubs (scripts/gen_stubs.py); do not edit."""
