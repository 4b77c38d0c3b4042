"""Two sets of `dice-rl finetune` runs compared episode by episode, with an exact sign test.

Every evaluation of a run plays the same fixed episodes (seed 1,000,000 + i, the latents a
function of the episode), and each record of `metrics.jsonl` keeps its per-episode
outcomes, so two runs of the same seed meet the same episodes: a lever run against its
baseline counts the episodes each one alone solved. Runs pair by position (`--a` seed 0
with `--b` seed 0, ...) at the last evaluation point both reached; pooled over the pairs
at the end. Without `--a`, each `--b` run is compared with its own prior (its
`state.json`'s `prior_outcomes`).

    python bench/paired.py --a runs/lift-base-s0 runs/lift-base-s1 \\
        --b runs/lift-lever-s0 runs/lift-lever-s1 [--out paired.json]
    python bench/paired.py --b runs/lift-px-s0          # against the run's prior

A run is a `dice-rl finetune` folder or a records file (`bench/results/<name>.jsonl`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from dice_rl.evaluation import paired, sign_test


def records(run: Path) -> list[dict[str, Any]]:
    """The run's records that carry per-episode outcomes."""
    path = run / "metrics.jsonl" if run.is_dir() else run
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    kept = [r for r in rows if r.get("outcomes")]
    if not kept:
        raise SystemExit(f"paired: {path}: no record with per-episode outcomes")
    return kept


def prior_outcomes(run: Path) -> list[int]:
    """The prior's outcomes on the run's evaluation episodes (its `state.json`)."""
    path = run / "state.json"
    if not path.is_file():
        raise SystemExit(f"paired: {run}: without --a, each run needs its state.json")
    outcomes = json.loads(path.read_text()).get("prior_outcomes")
    if not outcomes:
        raise SystemExit(
            f"paired: {path}: no prior_outcomes (a run from before they were kept)"
        )
    return outcomes


def compare(a: Path | None, b: Path) -> dict[str, Any]:
    """`b`'s last evaluation against `a`'s at the same env steps (or against `b`'s prior)."""
    rb = records(b)
    if a is None:
        last, base, where = rb[-1], prior_outcomes(b), "prior"
    else:
        ra = {r["env_steps"]: r for r in records(a)}
        common = [r for r in rb if r["env_steps"] in ra]
        if not common:
            raise SystemExit(f"paired: {a} and {b} share no evaluation point")
        last = common[-1]
        base, where = ra[last["env_steps"]]["outcomes"], str(a)
    vs = paired(base, last["outcomes"])
    return {
        "a": where, "b": str(b), "env_steps": last["env_steps"], "episodes": vs.episodes,
        "success_a": vs.a, "success_b": vs.b, "won": vs.won, "lost": vs.lost, "p": vs.p,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument(
        "--a", nargs="+", type=Path, help="baseline runs (omit: each run's prior)"
    )
    p.add_argument(
        "--b", nargs="+", type=Path, required=True, help="runs compared with them"
    )
    p.add_argument("--out", type=Path, help="also write the rows as JSON")
    args = p.parse_args(argv)
    if args.a is not None and len(args.a) != len(args.b):
        p.error(
            f"--a has {len(args.a)} runs and --b {len(args.b)}: they pair by position"
        )
    rows = [compare(None if args.a is None else a, b) for a, b in
            zip(args.a or [None] * len(args.b), args.b)]  # fmt: skip
    won, lost = sum(r["won"] for r in rows), sum(r["lost"] for r in rows)
    pooled = {"pairs": len(rows), "won": won, "lost": lost, "p": sign_test(won, lost)}
    print("| b | a | env steps | episodes | a | b | won / lost | sign test p |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['b']} | {r['a']} | {r['env_steps']} | {r['episodes']} | "
            f"{r['success_a']:.3f} | {r['success_b']:.3f} | {r['won']} / {r['lost']} | "
            f"{r['p']:.2g} |"
        )
    if len(rows) > 1:
        print(f"| pooled | | | | | | {won} / {lost} | {pooled['p']:.2g} |")
    if args.out is not None:
        args.out.write_text(
            json.dumps({"rows": rows, "pooled": pooled}, indent=1) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
