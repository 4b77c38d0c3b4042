"""Regenerates the committed protobuf / gRPC stubs of `dice_rl` from `proto/`.

Run from anywhere: ``python clients/python/scripts/gen_stubs.py`` (needs grpcio-tools, the
version pinned in pyproject.toml, or the output differs from the committed stubs).
``tests/python/test_stubs.py`` regenerates into a temporary folder and compares.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[3]
PROTO_ROOT = REPO_ROOT / "proto"
PACKAGE_PROTO = Path(__file__).resolve().parents[1] / "src" / "dice_rl" / "_proto"
# Generated imports name the proto package (`from dice.v1 import tensor_pb2`); inside the
# installed package they must name `dice_rl._proto.dice.v1`.
_IMPORT = re.compile(r"^from dice\.v1 import ", re.MULTILINE)
_INIT = '"""Generated protobuf and gRPC stubs (scripts/gen_stubs.py); do not edit."""\n'


def proto_files(proto_root: Path = PROTO_ROOT) -> list[Path]:
    """The .proto files of the contract, sorted."""
    return sorted((proto_root / "dice" / "v1").glob("*.proto"))


def generate(out_dir: Path, proto_root: Path = PROTO_ROOT) -> list[Path]:
    """Writes the stubs under `out_dir` (the `_proto` folder); returns the files written."""
    from grpc_tools import protoc

    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{proto_root}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *[str(p.relative_to(proto_root)) for p in proto_files(proto_root)],
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed: {' '.join(args)}")
        written = []
        for src in sorted(Path(tmp).rglob("*.py*")):
            rel = src.relative_to(tmp)
            dst = out_dir / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(_IMPORT.sub("from dice_rl._proto.dice.v1 import ", src.read_text()))
            written.append(dst)
    for pkg in (out_dir, out_dir / "dice", out_dir / "dice" / "v1"):
        init = pkg / "__init__.py"
        init.write_text(_INIT)
        written.append(init)
    return sorted(written)


def main(argv: list[str] | None = None) -> int:
    """Regenerates into the package (or `--out`)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=PACKAGE_PROTO)
    args = parser.parse_args(argv)
    if args.out == PACKAGE_PROTO and PACKAGE_PROTO.exists():
        shutil.rmtree(PACKAGE_PROTO)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
