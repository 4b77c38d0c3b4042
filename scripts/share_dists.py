"""Seed a second venv with installed distributions of this one, as hard links.

The project keeps several venvs that all need the same `torch==2.15.0` (the project venv,
`.venv-vla`, the fresh venv of `scripts/test_wheel.sh`): about 5 GB each with its CUDA
wheels, plus a 3 GB download per install. Run with the source venv's interpreter, this
links every file that a distribution's RECORD lists (and the same for its requirements,
transitively) into the target site-packages, dist-info included, so that pip in the target
finds them installed at the same versions and fetches nothing. Hard links share the bytes;
pip never writes into an installed file (it unlinks and writes anew), so an upgrade or an
uninstall in one venv leaves the other intact. Across filesystems, files are copied.

    .venv/bin/python scripts/share_dists.py torch --to .venv-vla

A distribution the target already has (at any version) is left alone. Files outside
site-packages (console scripts under bin/) are not linked.
"""

from __future__ import annotations

import argparse
import errno
import importlib.metadata as md
import os
import shutil
import subprocess
import sys
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name as canonical


def requirements(dist: md.Distribution, extras: set[str]) -> list[tuple[str, set[str]]]:
    """What `dist` installed with `extras` requires here: (name, its extras) pairs."""
    out = []
    for line in dist.requires or []:
        req = Requirement(line)
        wanted = req.marker is None or any(
            req.marker.evaluate({"extra": extra}) for extra in {"", *extras}
        )
        if wanted:
            out.append((canonical(req.name), set(req.extras)))
    return out


def closure(roots: list[str]) -> list[md.Distribution]:
    """The installed distributions named by `roots` and everything they require, extras
    included (torch asks for `cuda-toolkit[cudart,...]`, whose libraries are its extras)."""
    seen: dict[str, md.Distribution] = {}
    done: set[tuple[str, str]] = set()
    todo: list[tuple[str, set[str]]] = [(canonical(r), set()) for r in roots]
    while todo:
        name, extras = todo.pop()
        new_extras = {e for e in {"", *extras} if (name, e) not in done}
        if not new_extras:
            continue
        try:
            dist = seen.get(name) or md.distribution(name)
        except md.PackageNotFoundError:
            if name in map(canonical, roots):
                raise SystemExit(
                    f"share_dists: {name} is not installed in {sys.prefix}"
                )
            continue  # an optional requirement this venv does not have
        seen[name] = dist
        done.update((name, e) for e in new_extras)
        todo.extend(requirements(dist, new_extras - {""}))
    return list(seen.values())


def site_packages(venv: Path) -> Path:
    """The site-packages directory of `venv`, as its own interpreter reports it."""
    python = venv / "bin" / "python"
    if not python.is_file():
        raise SystemExit(f"share_dists: --to {venv}: no venv there (no bin/python)")
    out = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return Path(out.stdout.strip())


def installed_names(site: Path) -> set[str]:
    """Canonical names of the distributions already installed in `site`."""
    return {canonical(d.metadata["Name"]) for d in md.distributions(path=[str(site)])}


def link_dist(dist: md.Distribution, dst_site: Path) -> tuple[int, int]:
    """Links (or copies) one distribution's files into `dst_site`; returns (files, bytes)."""
    files = bytes_ = 0
    for rel in dist.files or []:
        if rel.parts and rel.parts[0] == "..":
            continue  # bin/ scripts carry the source venv's interpreter in their shebang
        src = Path(str(dist.locate_file(rel)))
        if not src.is_file():
            continue  # __pycache__ entries that were never compiled
        dst = dst_site / rel
        if dst.exists():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)
        except OSError as err:
            if err.errno != errno.EXDEV:
                raise
            shutil.copy2(src, dst)
        files += 1
        bytes_ += src.stat().st_size
    return files, bytes_


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "dists", nargs="+", help="distributions to share, with their requirements"
    )
    parser.add_argument("--to", required=True, type=Path, help="the target venv")
    args = parser.parse_args()
    dst_site = site_packages(args.to)
    present = installed_names(dst_site)
    shared = total_files = total_bytes = 0
    for dist in closure(args.dists):
        if canonical(dist.metadata["Name"]) in present:
            continue
        files, bytes_ = link_dist(dist, dst_site)
        shared += 1
        total_files += files
        total_bytes += bytes_
    print(
        f"share_dists: distributions linked: {shared} ({total_files} files, "
        f"{total_bytes / 2**30:.1f} GiB) into {dst_site}"
    )


if __name__ == "__main__":
    main()
