"""`scripts/patch_torch_sys.py` on a small stand-in crate, compiled by the real g++.

The stand-in has the shape of torch-sys's `libtch/torch_api_generated.cpp` (wrappers whose
body is one `PROTECT( ... )` block, void and value-returning) over a stand-in "libtorch"
header that lacks two of the ops the wrappers call, one of them called twice in its
wrapper. The script must stub exactly those wrappers, keep every line number, and leave a
file that compiles, with the stubs throwing tch's usual kind of error.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "patch_torch_sys.py"

HEADER = """#pragma once
namespace torch { inline int present(int x) { return x + 1; } }
"""
API = """#include <stdexcept>
#include <cstring>
#include "torch/lib.h"
#define PROTECT(x) try { x } catch (const std::exception& e) { last = strdup(e.what()); }
static char *last = nullptr;
"""
WRAPPERS = """
void atg_present(int *out__, int x) {
  PROTECT(
    out__[0] = torch::present(x);
  )
}

void atg_missing(int *out__, int x) {
  PROTECT(
    auto y = torch::missing(x);
    out__[0] = torch::missing(y);
  )
}

int64_t atg_missing_too(int x) {
  PROTECT(
    return torch::missing_too(x);
  )
  return 0;
}
"""


@pytest.fixture()
def crate(tmp_path: Path) -> tuple[Path, Path]:
    if shutil.which("g++") is None:
        pytest.skip("no g++")
    source = tmp_path / "torch-sys-0.0.0"
    (source / "libtch").mkdir(parents=True)
    (source / "Cargo.toml").write_text('[package]\nname = "torch-sys"\nversion = "0.0.0"\n')
    (source / "libtch" / "torch_api.h").write_text(API)
    generated = '#include <cstdint>\n#include "torch_api.h"\n' + WRAPPERS
    (source / "libtch" / "torch_api_generated.cpp").write_text(generated)
    libtorch = tmp_path / "libtorch"
    (libtorch / "include" / "torch").mkdir(parents=True)
    (libtorch / "include" / "torch" / "lib.h").write_text(HEADER)
    return source, libtorch


def test_the_failing_wrappers_and_only_they_become_errors(crate: tuple[Path, Path], tmp_path):
    source, libtorch = crate
    out = tmp_path / "patched"
    cmd = [sys.executable, str(SCRIPT), "--libtorch", str(libtorch), "--out", str(out),
           "--source", str(source)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["stubbed"] == ["atg_missing", "atg_missing_too"], proc.stdout
    before = (source / "libtch" / "torch_api_generated.cpp").read_text().splitlines()
    after = (out / "libtch" / "torch_api_generated.cpp").read_text().splitlines()
    assert len(after) == len(before)  # line numbers kept
    changed = [b for b, a in zip(before, after, strict=True) if a != b]
    assert all("torch::missing" in line for line in changed), changed
    assert sum("atg_missing: not in this libtorch" in line for line in after) == 1
    assert sum("atg_missing_too: not in this libtorch" in line for line in after) == 1
    assert "    out__[0] = torch::present(x);" in after and "  return 0;" in after
    assert (out / "Cargo.toml").read_text() == (source / "Cargo.toml").read_text()
    # The patched file compiles against the stand-in libtorch.
    cpp = out / "libtch" / "torch_api_generated.cpp"
    flags = [f"-I{out / 'libtch'}", f"-I{libtorch / 'include'}", "-std=c++20", "-fsyntax-only"]
    subprocess.run(["g++", *flags, str(cpp)], check=True)


def test_an_error_outside_the_wrappers_is_reported(crate: tuple[Path, Path], tmp_path):
    source, libtorch = crate
    (libtorch / "include" / "torch" / "lib.h").write_text("#error not a libtorch\n")
    cmd = [sys.executable, str(SCRIPT), "--libtorch", str(libtorch), "--out",
           str(tmp_path / "patched"), "--source", str(source)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert proc.returncode != 0
    assert "failed outside the generated wrappers" in proc.stderr
    assert "not a libtorch" in proc.stderr
