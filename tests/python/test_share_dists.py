"""`scripts/share_dists.py` on real venvs: distributions of the project venv linked into a
fresh one, their requirements (extras included) with them, and the target's own left alone.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "share_dists.py"


def fresh_venv(root: Path) -> tuple[Path, Path]:
    """A venv without pip (nothing installed): its interpreter and its site-packages."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    return python, Path(site)


def share(*dists: str, to: Path) -> str:
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *dists, "--to", str(to)],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout


def version_in(python: Path, dist: str) -> str:
    return subprocess.run(
        [python, "-c", f"import importlib.metadata as m; print(m.version('{dist}'))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()


def test_a_distribution_and_its_requirements_are_hard_links_the_target_imports(
    tmp_path: Path,
) -> None:
    import importlib.metadata as md

    import jinja2

    python, site = fresh_venv(tmp_path / "v")
    out = share("jinja2", to=tmp_path / "v")
    assert "distributions linked: 2 " in out, out
    assert version_in(python, "jinja2") == md.version("jinja2")
    assert version_in(python, "markupsafe") == md.version("markupsafe")
    source = Path(jinja2.__file__)
    linked = site / "jinja2" / "__init__.py"
    assert os.stat(linked).st_ino == os.stat(source).st_ino
    rendered = subprocess.run(
        [python, "-c", "import jinja2; print(jinja2.Template('{{ 6 * 7 }}').render())"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert rendered.stdout.strip() == "42"
    assert share("jinja2", to=tmp_path / "v").startswith("share_dists: distributions linked: 0 ")


def test_requirements_behind_extras_come_along(tmp_path: Path) -> None:
    # torch asks for cuda-toolkit[cudart, ...]: the CUDA runtime is one of those extras, and
    # torch does not import without it.
    torch = pytest.importorskip("torch")
    python, site = fresh_venv(tmp_path / "v")
    share("torch", to=tmp_path / "v")
    assert list(site.glob("nvidia_cuda_runtime-*.dist-info")), sorted(os.listdir(site))
    run = subprocess.run(
        [python, "-c", "import torch; print(torch.__version__, int(torch.ones(3).sum()))"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == [torch.__version__, "3"]


def test_a_distribution_the_target_has_is_left_alone(tmp_path: Path) -> None:
    python, site = fresh_venv(tmp_path / "v")
    own = site / "MarkupSafe-0.1.dist-info"
    own.mkdir()
    (own / "METADATA").write_text("Metadata-Version: 2.1\nName: MarkupSafe\nVersion: 0.1\n")
    out = share("jinja2", to=tmp_path / "v")
    assert "distributions linked: 1 " in out, out
    assert version_in(python, "markupsafe") == "0.1"
    assert not (site / "markupsafe").exists()


def test_a_distribution_the_source_lacks_is_refused(tmp_path: Path) -> None:
    fresh_venv(tmp_path / "v")
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "no-such-dist", "--to", str(tmp_path / "v")],
        capture_output=True,
        text=True,
    )
    assert run.returncode != 0
    assert "no-such-dist is not installed" in run.stderr
