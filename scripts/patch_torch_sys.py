#!/usr/bin/env python3
"""A copy of the `torch-sys` crate that compiles against another libtorch (issue #12).

`tch` / `torch-sys` generate one C++ wrapper per libtorch op for the libtorch they target
(2.15 here). Against an older libtorch some of those ops do not exist or take other
arguments, and the crate does not compile: against PyTorch 2.11, 28 wrappers and 57 errors
(`_philox_*`, `_scaled_addmm*`, `linalg_polar`, ...), none of which the engine calls. This
script copies the crate, asks the compiler which wrappers fail (one `g++ -fsyntax-only`
pass over `libtch/torch_api_generated.cpp` against the target's headers, repeated until
clean), and replaces the body of each failing wrapper with a `throw`: calling such an op
returns tch's usual error ("<wrapper>: not in this libtorch") instead of failing the build,
and every other op is untouched. The copy is then used through a cargo patch, without
touching `Cargo.toml` or `Cargo.lock` (`scripts/build_for_libtorch.sh` does that).

    python3 scripts/patch_torch_sys.py --libtorch /path/to/site-packages/torch \\
        --out target/torch-sys-patched

Prints the stubbed wrappers; the last line is JSON (`stubbed`, `passes`, `source`).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

GENERATED = Path("libtch/torch_api_generated.cpp")
ERROR = re.compile(r"torch_api_generated\.cpp:(\d+):\d+: error:")
FUNCTION = re.compile(r"^[A-Za-z_][\w\s\*]*\b(atg_\w+)\(")


def registry_source(version: str) -> Path:
    """The unpacked `torch-sys-<version>` of cargo's registry (fetched by a normal build)."""
    home = Path.home() / ".cargo" / "registry" / "src"
    found = sorted(home.glob(f"*/torch-sys-{version}"))
    if not found:
        raise SystemExit(
            f"--version {version}: no torch-sys-{version} under {home} (cargo fetch)"
        )
    return found[-1]


def failing_lines(crate: Path, libtorch: Path, cxx: str) -> set[int]:
    """The lines of the generated wrappers that do not compile against `libtorch`."""
    cmd = [
        cxx, "-fsyntax-only", "-fmax-errors=0", "-w", "-std=c++20",
        "-D_GLIBCXX_USE_CXX11_ABI=1", "-DGLOG_USE_GLOG_EXPORT",
        f"-I{crate / 'libtch'}", f"-I{libtorch / 'include'}",
        f"-I{libtorch / 'include' / 'torch' / 'csrc' / 'api' / 'include'}",
        str(crate / GENERATED),
    ]  # fmt: skip
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
    lines = {int(m.group(1)) for m in ERROR.finditer(proc.stderr)}
    if proc.returncode != 0 and not lines:
        raise SystemExit(
            f"{cxx} failed outside the generated wrappers:\n{proc.stderr[-4000:]}"
        )
    return lines


def stub(text: list[str], line: int) -> str:
    """Replaces the `PROTECT(...)` body of the wrapper holding 1-based `line` by a throw."""
    start = line - 1
    while start >= 0 and not FUNCTION.match(text[start]):
        start -= 1
    if start < 0:
        raise SystemExit(f"line {line}: not inside a generated wrapper")
    name = FUNCTION.match(text[start]).group(1)  # type: ignore[union-attr]
    end = start
    while text[end].rstrip() != "}":
        end += 1
    body = [i for i in range(start, end) if text[i].strip() == "PROTECT("]
    close = [i for i in range(start, end) if text[i].rstrip() == "  )"]
    if len(body) != 1 or len(close) != 1:
        raise SystemExit(f"{name}: expected one PROTECT( ... ) block")
    message = f"{name}: not in this libtorch (torch-sys patched by scripts/patch_torch_sys.py)"
    text[body[0] + 1 : close[0]] = [f'    throw std::runtime_error("{message}");\n'] + [
        "\n" for _ in range(close[0] - body[0] - 2)
    ]  # same number of lines: the compiler's line numbers stay valid
    return name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--libtorch", type=Path, required=True, help="libtorch (or torch/) dir"
    )
    parser.add_argument("--out", type=Path, required=True, help="where the copy goes")
    parser.add_argument(
        "--version", default="0.27.0", help="torch-sys version (Cargo.lock's)"
    )
    parser.add_argument(
        "--source",
        type=Path,
        default=None,
        help="the crate to copy (default: cargo's registry)",
    )
    parser.add_argument("--cxx", default="g++")
    parser.add_argument("--max-passes", type=int, default=4)
    args = parser.parse_args()
    if not (args.libtorch / "include" / "torch").is_dir():
        raise SystemExit(f"--libtorch {args.libtorch}: expected include/torch in it")
    source = args.source or registry_source(args.version)
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(source, args.out)
    stubbed: list[str] = []
    for passes in range(1, args.max_passes + 1):
        lines = failing_lines(args.out, args.libtorch, args.cxx)
        if not lines:
            break
        path = args.out / GENERATED
        text = path.read_text().splitlines(keepends=True)
        names = {stub(text, line) for line in sorted(lines)}
        path.write_text("".join(text))
        stubbed += sorted(names)
        print(
            f"pass {passes}: stubbed {len(names)} wrappers: {' '.join(sorted(names))}",
            flush=True,
        )
    else:
        raise SystemExit(f"still failing after {args.max_passes} passes")
    print(json.dumps({"stubbed": stubbed, "passes": passes, "source": str(source)}))


if __name__ == "__main__":
    sys.exit(main())
