"""Where a finetuned policy's success comes from: the prior, the residual, or the selection.

Loads the last checkpoint of a `dice-rl finetune` run folder into a local `dice serve` and
evaluates it on the run's fixed evaluation seeds (1,000,000 + i, the seeds of every
evaluation in the run) in each act mode:

- `prior_only`: the frozen prior, one latent (the run's prior, on the same seeds);
- `residual`: prior plus residual, one latent (what the residual adds on its own);
- `best_of_n` at each `--k`: K latents, the candidate with the highest min-over-heads Q
  (what choosing among candidates adds, and whether more candidates would add more);
- with `--select mean max ...`, best-of-N again at each `--k`, choosing among the same
  candidates by another reduction of the critic heads, computed here from the reply's
  candidates and per-head Q (`mean`: the heads' mean; `max`: their max; `ucb`: mean plus
  one standard deviation), which asks whether the agent's min ranks its candidates best.

Every mode sees the same episodes (seeded resets, seeded act calls), so the differences
are paired. Prints a table, writes JSON and a bar chart with binomial standard errors.

    python bench/act_modes.py runs/lift-40k-s2 --episodes 100 --k 1 4 16 64 \\
        --out bench/results/lift-40k-s2-act-modes.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from dice_rl import Agent, launch_server
from dice_rl.client import ActMode, ActResult
from dice_rl.finetune import EVAL_SEED, _make_envs, evaluate_episodes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("run", type=Path, help="a `dice-rl finetune` output folder")
    p.add_argument(
        "--episodes", type=int, default=100, help="evaluation episodes per mode"
    )
    p.add_argument(
        "--k", type=int, nargs="+", default=[1, 4, 16, 64], help="best-of-N sizes"
    )
    p.add_argument(
        "--modes",
        nargs="+",
        choices=("prior_only", "residual", "best_of_n"),
        default=["prior_only", "residual", "best_of_n"],
        help="act modes to evaluate (best_of_n at every --k)",
    )
    p.add_argument(
        "--select",
        nargs="*",
        choices=sorted(SELECTIONS),
        default=[],
        help="other head reductions to choose best-of-N candidates by (at every --k)",
    )
    p.add_argument("--num-envs", type=int, default=4, help="parallel evaluation envs")
    p.add_argument(
        "--checkpoint", default=None, help="checkpoint name (default: the run's last)"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="JSON path (a PNG is written beside)"
    )
    args = p.parse_args(argv)
    if args.episodes < 1 or min(args.k) < 1 or args.num_envs < 1:
        raise SystemExit("--episodes, --k and --num-envs must be >= 1")
    state = json.loads((args.run / "state.json").read_text())
    task, checkpoint = state["task"], args.checkpoint or state["checkpoint"]
    out = args.out or args.run / "act_modes.json"
    modes: list[tuple[str, ActMode, int | None, str | None]] = [
        (m, m, None, None) for m in ("prior_only", "residual") if m in args.modes
    ]
    if "best_of_n" in args.modes:
        modes += [(f"best_of_{k}", "best_of_n", k, None) for k in args.k]
    modes += [
        (f"best_of_{k}_{r}", "best_of_n", k, r) for r in args.select for k in args.k
    ]
    rows: list[dict[str, Any]] = []
    with (args.run / "act_modes.log").open("a") as log_file:
        server = launch_server(args.run / "server", threads=2, stderr=log_file)
    envs = _make_envs(task, min(args.num_envs, args.episodes), args.num_envs > 1)
    try:
        with Agent.create(server.address, checkpoint=checkpoint) as agent:
            for label, mode, k, select in modes:
                t0 = time.perf_counter()
                actor = agent if select is None else Reselect(agent, SELECTIONS[select])
                outcomes = evaluate_episodes(
                    actor,  # type: ignore[arg-type]
                    envs,
                    mode,
                    args.episodes,
                    EVAL_SEED,
                    k,
                )
                rate = float(outcomes.mean())
                se = float(np.sqrt(rate * (1 - rate) / len(outcomes)))
                rows.append({
                    "mode": label, "act_mode": mode, "k": k, "select": select or "min",
                    "success": rate, "se": se,
                    "episodes": len(outcomes), "outcomes": outcomes.tolist(),
                    "wall_s": round(time.perf_counter() - t0, 1),
                })  # fmt: skip
                print(
                    f"{label:<12} {rate:.3f} +- {se:.3f}  ({rows[-1]['wall_s']} s)",
                    flush=True,
                )
    finally:
        envs.close()
        server.close()
    base = rows[0]["outcomes"] if rows[0]["mode"] == "prior_only" else None
    for row in rows if base is not None else []:  # paired with the prior, same seeds
        row["won_vs_prior"] = int(sum(a > b for a, b in zip(row["outcomes"], base)))
        row["lost_vs_prior"] = int(sum(a < b for a, b in zip(row["outcomes"], base)))
    report = {
        "run": str(args.run), "task": task, "checkpoint": checkpoint,
        "eval_seed": EVAL_SEED, "rows": rows,
    }  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    _plot(out.with_suffix(".png"), report)
    print(json.dumps({r["mode"]: r["success"] for r in rows}))
    return 0


def _heads_mean(q: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    return q.mean(axis=0)


def _heads_max(q: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    return q.max(axis=0)


def _heads_ucb(q: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    return q.mean(axis=0) + q.std(axis=0)


SELECTIONS = {"mean": _heads_mean, "max": _heads_max, "ucb": _heads_ucb}
"""Reductions of the per-head Q [E, S, K] to a score [S, K] for `--select`."""


class Reselect:
    """An agent whose best-of-N acts choose among the reply's candidates by `score`.

    Each act asks the server for its candidates and per-head Q, then executes the
    candidate with the highest `score(q_heads)` in place of the server's min-over-heads
    choice: same candidates, same seeds, another ranking.
    """

    def __init__(self, agent: Agent, score: Any) -> None:
        self.agent, self.score = agent, score

    def __getattr__(self, name: str) -> Any:
        return getattr(self.agent, name)

    def act(self, obs: npt.ArrayLike, **kwargs: Any) -> ActResult:
        r = self.agent.act(obs, return_candidates=True, **kwargs)
        assert r.candidates is not None and r.q_heads is not None
        scores = self.score(r.q_heads)
        chosen = scores.argmax(axis=1)
        rows = np.arange(len(chosen))
        return dataclasses.replace(
            r,
            chunks=r.candidates[rows, chosen],
            q=scores[rows, chosen].astype(np.float32),
            chosen=chosen.astype(np.int64),
        )


def _plot(path: Path, report: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    fig, ax = plt.subplots(figsize=(1.2 * len(rows) + 2, 3.6))
    x = np.arange(len(rows))
    ax.bar(x, [r["success"] for r in rows], yerr=[r["se"] for r in rows], capsize=4)
    ax.set_xticks(x, [r["mode"] for r in rows])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(f"success ({rows[0]['episodes']} fixed seeds)")
    ax.set_title(f"{report['task']}: {report['checkpoint']}", fontsize=9)
    for i, r in enumerate(rows):
        ax.text(
            i,
            min(r["success"] + r["se"] + 0.02, 1.0),
            f"{r['success']:.2f}",
            ha="center",
        )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
