"""Every Python snippet of the README and the client README runs as written (in a fresh
folder, against the real `dice` binary)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import CHILD_ENV, dice_binary

ROOT = Path(__file__).resolve().parents[2]
READMES = [ROOT / "README.md", ROOT / "clients" / "python" / "README.md"]


def snippets() -> list[tuple[str, str]]:
    out = []
    for readme in READMES:
        blocks = re.findall(r"```python\n(.*?)```", readme.read_text(), flags=re.S)
        out += [(f"{readme.relative_to(ROOT)}#{i}", code) for i, code in enumerate(blocks)]
    return out


def test_the_readmes_have_python_snippets():
    assert len(snippets()) >= 2


@pytest.mark.parametrize(("where", "code"), snippets(), ids=[w for w, _ in snippets()])
def test_readme_snippet_runs_as_written(where: str, code: str, tmp_path: Path) -> None:
    env = {**CHILD_ENV, "DICE_BIN": str(dice_binary())}
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, f"{where} failed:\n{proc.stderr[-3000:]}"
    assert os.listdir(tmp_path), "the snippet ran in its own folder"
