"""`dice-rl --version` and every subcommand's `--help`: defaults and environment variables."""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import pytest

import dice_rl
from dice_rl.cli import build_parser, main

PACKAGE = Path(dice_rl.__file__).parent
DICE_RL = Path(sys.executable).parent / "dice-rl"  # the installed console script
CREDENTIAL_VARS = ("DICE_TOKEN", "DICE_TLS_CA", "DICE_TLS_CERT", "DICE_TLS_KEY")
SERVER_VARS = ("DICE_BIN", "CARGO_TARGET_DIR", "RUST_LOG")
SUBCOMMANDS = [
    ["demos", "generate"], ["demos", "upload"], ["demos", "convert"], ["demos", "info"],
    ["finetune"],
]  # fmt: skip


def help_text(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_version_prints_the_package_version() -> None:
    proc = subprocess.run(
        [str(DICE_RL), "--version"], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == f"dice-rl {dice_rl.__version__}"
    assert dice_rl.__version__ == importlib.metadata.version("dice-rl")


def test_finetune_help_lists_the_environment_variables_it_reads() -> None:
    proc = subprocess.run(
        [str(DICE_RL), "finetune", "--help"], capture_output=True, text=True, timeout=120,
        check=True,
    )  # fmt: skip
    epilog = proc.stdout.split("environment variables")[1]
    for var in (*CREDENTIAL_VARS, *SERVER_VARS):
        assert re.search(rf"^  {var} ", epilog, flags=re.M), var
    assert "(default: 20000)" in proc.stdout and "(default: cpu-small)" in proc.stdout


def test_every_variable_the_package_reads_is_in_the_help(capsys) -> None:
    # Every literal name next to os.environ / getenv / Credentials.from_env in dice_rl.
    read = set()
    for path in PACKAGE.rglob("*.py"):
        if "_proto" not in path.parts:
            read |= set(re.findall(r"\"((?:DICE|CARGO)_[A-Z_]+)\"", path.read_text()))
    assert read == {*CREDENTIAL_VARS, "DICE_BIN", "CARGO_TARGET_DIR"}, read
    top = help_text([], capsys)
    assert all(var in top for var in (*read, "RUST_LOG"))
    upload = help_text(["demos", "upload"], capsys)
    assert all(var in upload for var in CREDENTIAL_VARS) and "DICE_BIN" not in upload


def subparser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser of the subcommand `argv` (e.g. ["demos", "generate"])."""
    parser = build_parser()
    for name in argv:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


@pytest.mark.parametrize("argv", SUBCOMMANDS, ids=" ".join)
def test_every_subcommand_help_shows_defaults_and_an_environment_section(argv, capsys) -> None:
    text = help_text(argv, capsys)
    assert re.search(r"^environment variables", text, flags=re.M)
    options = text.split("\noptions:\n", 1)[1].split("\nenvironment variables")[0]
    # Each option's entry: from its flags to the next option's.
    entries = {
        m.group(1): m.group(0)
        for m in re.finditer(r"^  (-[^\s,]+).*?(?=^  -|\Z)", options, flags=re.M | re.S)
    }
    with_default = [
        a for a in subparser(argv)._actions
        if a.option_strings and a.default is not None and a.default is not False
        and a.default not in ([], argparse.SUPPRESS)  # 0 is a default to show: no `in`
    ]  # fmt: skip
    assert with_default or argv[-1] in ("info", "convert", "upload")
    for action in with_default:
        entry = " ".join(entries[action.option_strings[0]].split())
        assert f"{action.default})" in entry and entry.count("(default") == 1, entry
    assert "(default: None)" not in text and "(default: False)" not in text


def test_demos_generate_defaults_are_finetunes(capsys) -> None:
    parser = build_parser()
    generate = parser.parse_args(["demos", "generate", "--task", "t", "--out", "o.pb"])
    fine = parser.parse_args(["finetune", "--task", "t"])
    assert (generate.episodes, generate.noise) == (fine.demo_episodes, fine.demo_noise)
    assert (fine.demo_episodes, fine.demo_noise) == (25, 0.3)  # the measured runs' values
    text = " ".join(help_text(["demos", "generate"], capsys).split())
    assert "finetune's --demo-noise, 0.3" in text and "finetune's --demo-episodes, 25" in text


def test_priors_import_help_says_an_existing_out_is_never_overwritten(capsys) -> None:
    text = " ".join(help_text(["priors", "import"], capsys).split())
    assert "OUT must be new or empty: an existing folder with files in it is refused" in text
    assert "an existing one with files in it is refused, never overwritten" in text
