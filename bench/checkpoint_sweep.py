"""The pretraining-checkpoint sweep of a `dice-rl finetune` run, on the run's own prior.

`dice-rl analyze --checkpoints` needs a freshly pretrained agent in the server process that
pretrained it. This script makes that agent for a finished run folder: a local `dice
serve`, an agent of the run's preset with every scalar key of its `config.toml` as an
override (checked: the resolved config's hash must equal the run's `config_hash`), the
run's `demos.pb` uploaded and pretrained (same seed, demos and config, so the same
weights; the losses are printed to compare with the run's `log.txt`), then

    dice-rl analyze --server ADDR --agent ID --demos RUN/demos.pb --checkpoints STEPS
        --task TASK --reset-seeds N --rollouts R --no-critic --out OUT

so the rollout estimates of GoodCov / BadEnt per checkpoint sit beside the finetuned
success of runs started from those checkpoints.

    python bench/checkpoint_sweep.py runs/lift-ck1000-s1 --checkpoints 1000,2000,3000 \\
        --reset-seeds 40 --rollouts 8 --out bench/results/lift-s1-sweep
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from dice_rl import finetune as ft
from dice_rl.cli import main as main_cli
from dice_rl.client import Agent, format_overrides
from dice_rl.demos import load_episodes
from dice_rl.server import launch_server


def scalar_overrides(config: dict[str, Any]) -> list[str]:
    """`section.key=value` for every scalar or list key of a resolved config (tables of
    tables, the tagged enums such as `learner.lr_schedule`, are left to the preset)."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if not isinstance(value, dict):
            flat[key] = value
            continue
        for sub, v in value.items():
            if not isinstance(v, dict):
                flat[f"{key}.{sub}"] = v
    return format_overrides(flat)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="a finished `dice-rl finetune` folder")
    p.add_argument(
        "--checkpoints", required=True, help="pretraining steps, e.g. 1000,2000,3000"
    )
    p.add_argument("--reset-seeds", type=int, default=40)
    p.add_argument("--rollouts", type=int, default=8)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--server-threads", type=int, default=2)
    args = p.parse_args()

    state = json.loads((args.run / "state.json").read_text())
    overrides = scalar_overrides(tomllib.loads((args.run / "config.toml").read_text()))
    with (
        tempfile.TemporaryDirectory() as tmp,
        launch_server(Path(tmp), threads=args.server_threads) as server,
    ):
        agent = Agent.create(server.address, state["preset"], overrides)
        got, want = ft.config_hash(agent.describe().config_toml), state["config_hash"]
        if got != want:
            print(
                f"config hash {got}, the run's {want}: not the run's config",
                file=sys.stderr,
            )
            return 1
        agent.upload_demos(load_episodes(args.run / "demos.pb"))
        done = agent.pretrain(progress=True)
        print(
            f"pretrained {done.total} steps: train loss {done.train_loss:.4f}, val "
            f"{done.val_loss:.4f} (the run's: {args.run / 'log.txt'})",
            file=sys.stderr,
        )
        return main_cli([
            "analyze", "--server", server.address, "--agent", agent.agent_id,
            "--demos", str(args.run / "demos.pb"), "--checkpoints", args.checkpoints,
            "--task", state["task"], "--reset-seeds", str(args.reset_seeds),
            "--rollouts", str(args.rollouts), "--no-critic", "--out", str(args.out),
        ])  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
