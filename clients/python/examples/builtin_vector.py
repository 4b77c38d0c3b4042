"""Client-driven finetuning from Python: a Gymnasium vector env steps, the server learns.

Four `dice serve-env` simulators of the built-in task are wrapped as Gymnasium envs
(`RemoteEnv`) in a `SyncVectorEnv`; `VectorRunner` asks the agent for a fresh chunk for
every env whose chunk ran out or whose episode ended (one act call per env step at most)
and pushes every transition; the server's background learner trains at the
configured update-to-data ratio. Prior and finetuned policy are compared on the same
evaluation seeds.

    python clients/python/examples/builtin_vector.py        # about 12 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import gymnasium as gym

import dice_rl
from dice_rl.server import find_binary, read_listening_line


def success_rate(agent: dice_rl.Agent, envs: gym.vector.VectorEnv, mode: str, n: int) -> float:
    """Success rate of `n` episodes on fixed seeds, pushing nothing."""
    runner = dice_rl.VectorRunner(envs, agent, mode=mode, push=False, act_seed=0)
    return float(runner.run(num_episodes=n, seed=1_000_000)["success_rate"])


def main() -> None:
    """Runs the example."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument(
        "--chunks", type=int, default=1200, help="online act calls (one chunk in every env)"
    )
    ap.add_argument("--eval-episodes", type=int, default=40)
    args = ap.parse_args()

    dice = find_binary()
    with tempfile.TemporaryDirectory(prefix="dice-example-") as tmp:
        run(dice, Path(tmp), args)


def run(dice: Path, work: Path, args: argparse.Namespace) -> None:
    """The demos, the simulators and the server under `work`, then the finetune."""
    demos = work / "demos.pb"
    subprocess.run([dice, "demos", "--episodes", "30", "--out", demos], check=True)
    sims = [
        subprocess.Popen(
            [dice, "serve-env", "--addr", "127.0.0.1:0"], stdout=subprocess.PIPE, text=True
        )
        for _ in range(args.envs)
    ]
    try:
        addrs = [read_listening_line(p, timeout=30)[0] for p in sims]
        envs = gym.vector.SyncVectorEnv(
            [lambda a=a: dice_rl.RemoteEnv(a) for a in addrs],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        with dice_rl.launch_server(work / "data") as server:
            agent = dice_rl.Agent.create(
                server.address,
                "builtin",
                {"finetune.num_envs": args.envs, "learner.learning_starts": 500},
                background_training=True,
            )
            agent.upload_demos(dice_rl.load_episodes(demos))
            agent.pretrain()
            prior = success_rate(agent, envs, "prior_only", args.eval_episodes)
            stats = dice_rl.VectorRunner(envs, agent).run(args.chunks, seed=0)
            agent.set_background_training(False)
            tuned = success_rate(agent, envs, "best_of_n", args.eval_episodes)
            s = agent.stats()
            print(
                f"prior {prior:.0%} -> finetuned {tuned:.0%}; {stats['env_steps']} env steps, "
                f"{s.counters.grad_steps} grad steps, {s.mean_batch_rows:.1f} rows per act pass"
            )
        envs.close()
    finally:
        for p in sims:
            p.terminate()


if __name__ == "__main__":
    main()
