"""Fails when a dependency points up between the project's layers.

Crates (normal dependencies; dev-dependencies may reach up, tests use the client):

    dice-proto  <- dice-server, dice-client  <- dice-cli

Modules of the engine library (`server/src/`), lowest first; a module may import
(`crate::NAME`) only the ones before it in `ENGINE_LAYERS`, its own, and `error` and
`config`:

    error, config, device, noise, schedule, optim, nets, replay, prior, agent, envs,
    train, bench, host, service

and nothing below `service` (the gRPC layer) names tonic: the hosting layer (`host`) and
the engine return `DiceError`, which only `service` turns into status codes.

    python3 scripts/check_layers.py        # prints each violation, exits 1 if any
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CRATES = {
    "dice-proto": ("proto", set()),
    "dice-server": ("server", {"dice-proto"}),
    "dice-client": ("clients/rust", {"dice-proto"}),
    "dice-cli": ("cli", {"dice-proto", "dice-server", "dice-client"}),
}
ENGINE_LAYERS = [
    "error",
    "config",
    "device",
    "noise",
    "schedule",
    "optim",
    "nets",
    "replay",
    "prior",
    "agent",
    "envs",
    "train",
    "bench",
    "host",
    "service",
]
TRANSPORT = "service"
TONIC = re.compile(r"\btonic::")
# Modules every layer may use: the error type and the config structs. `error.rs` gathers
# every module's error type into `DiceError`, so its own imports are not checked.
SHARED = {"error", "config"}
UNCHECKED = {"lib", "error"}
IMPORT = re.compile(r"\bcrate::([a-z_]+)")


def crate_violations() -> list[str]:
    out = []
    for name, (path, allowed) in CRATES.items():
        manifest = tomllib.loads((ROOT / path / "Cargo.toml").read_text())
        deps = set(manifest.get("dependencies", {})) & set(CRATES)
        out += [
            f"{path}/Cargo.toml: {name} depends on {dep} (allowed: {sorted(allowed) or 'none'})"
            for dep in sorted(deps - allowed)
        ]
    return out


def module_of(file: Path, src: Path) -> str:
    rel = file.relative_to(src)
    return rel.parts[0].removesuffix(".rs")


def module_violations() -> list[str]:
    src = ROOT / "server" / "src"
    rank = {m: i for i, m in enumerate(ENGINE_LAYERS)}
    out = []
    for file in sorted(src.rglob("*.rs")):
        own = module_of(file, src)
        if own in UNCHECKED:
            continue
        if own not in rank:
            out.append(
                f"{file.relative_to(ROOT)}: module {own!r} is not in ENGINE_LAYERS"
            )
            continue
        for n, line in enumerate(file.read_text().splitlines(), 1):
            if line.lstrip().startswith("//"):
                continue
            if own != TRANSPORT and TONIC.search(line):
                out.append(
                    f"{file.relative_to(ROOT)}:{n}: {own} names tonic (only {TRANSPORT} may)"
                )
            for dep in IMPORT.findall(line):
                if dep == own or dep in SHARED or dep not in rank:
                    continue
                if rank[dep] > rank[own]:
                    out.append(
                        f"{file.relative_to(ROOT)}:{n}: {own} imports crate::{dep}, a higher layer"
                    )
    return out


def main() -> int:
    problems = crate_violations() + module_violations()
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} upward dependencies (layers: scripts/check_layers.py)")
        return 1
    print(f"layers hold: {len(CRATES)} crates, {len(ENGINE_LAYERS)} engine modules")
    return 0


if __name__ == "__main__":
    sys.exit(main())
