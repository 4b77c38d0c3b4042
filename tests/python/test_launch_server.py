"""`launch_server(threads=...)`: one libtorch thread by default, `global_args` wins."""

from __future__ import annotations

from pathlib import Path

import pytest

import dice_rl

from conftest import CHILD_ENV, dice_binary


def launch(data_dir: Path, **kwargs) -> dice_rl.Server:
    return dice_rl.launch_server(data_dir, binary=dice_binary(), env=CHILD_ENV, **kwargs)


def test_launch_server_sends_one_libtorch_thread_unless_told_otherwise(tmp_path: Path) -> None:
    with launch(tmp_path / "default") as server:
        assert server.proc.args[1:4] == ["--threads", "1", "serve"]
        assert dice_rl.server_info(server.address).presets  # it serves
    with launch(tmp_path / "two", threads=2) as server:
        assert server.proc.args[1:4] == ["--threads", "2", "serve"]
    # --threads in global_args wins (either spelling): no second flag.
    with launch(tmp_path / "global", global_args=["--threads=3"]) as server:
        assert server.proc.args[1:3] == ["--threads=3", "serve"]
        assert not any(a == "--threads" for a in server.proc.args)
    with launch(tmp_path / "none", threads=None) as server:  # the binary's default
        assert server.proc.args[1] == "serve"
        assert not any(str(a).startswith("--threads") for a in server.proc.args)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1"])
def test_launch_server_refuses_a_bad_thread_count(tmp_path: Path, bad: object) -> None:
    with pytest.raises(ValueError, match=r"^threads: expected an integer >= 0 .*or None, got "):
        launch(tmp_path, threads=bad)
    assert not tmp_path.joinpath("checkpoints").exists()
