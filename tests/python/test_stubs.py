"""The committed protobuf / gRPC stubs are what scripts/gen_stubs.py generates now."""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "clients" / "python" / "scripts" / "gen_stubs.py"
COMMITTED = REPO / "clients" / "python" / "src" / "dice_rl" / "_proto"


def _gen_stubs():
    spec = importlib.util.spec_from_file_location("gen_stubs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_stubs_are_fresh(tmp_path):
    written = _gen_stubs().generate(tmp_path)
    fresh = {p.relative_to(tmp_path): p.read_bytes() for p in written}
    committed = {
        p.relative_to(COMMITTED): p.read_bytes()
        for p in COMMITTED.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }
    assert sorted(fresh) == sorted(committed), "stub files differ: run scripts/gen_stubs.py"
    stale = [str(p) for p in fresh if fresh[p] != committed[p]]
    assert not stale, f"stale stubs {stale}: run python clients/python/scripts/gen_stubs.py"
    assert len(fresh) == 12  # 3 protos x (pb2, pyi, pb2_grpc) + 3 __init__


def test_stubs_import_inside_the_package():
    for path in COMMITTED.rglob("*.py"):
        text = path.read_text()
        assert "\nfrom dice.v1 import" not in text, path
        assert "\nimport dice.v1" not in text, path
    from dice_rl.pb import agent_pb2

    assert agent_pb2.DESCRIPTOR.name == "dice/v1/agent.proto"
