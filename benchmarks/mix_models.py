"""Which loader's late learning cost the throughput: every mix of a run's best and final models.

Each loader plays either its ``best.zip`` or its ``final.zip``; all 2^n mixes play the same
greedy, masked validation episodes. Where the final models lose throughput, the table shows
whether one loader's policy did it (its final alone costs the loss) or the loss lives only in
the joint policy (no single swap explains it: the independent learners' finals fit each other,
not the best models).

    python benchmarks/mix_models.py runs/NAME [--episodes 50] [--hours 2] [--seed 10000]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any

from gantry_sb3.config.run import run_config_from_file
from gantry_sb3.learning.evaluation import evaluate_models, load_agent
from gantry_sb3.learning.rundir import RunDirectory

WHICH = ("best", "final")


def mixes(
    run: RunDirectory, episodes: int, hours: float, seed: int
) -> list[tuple[tuple[str, ...], float]]:
    """(best/final per loader, mean validated throughput /h) for every mix, all-best first."""
    cfg = run_config_from_file(run.config_path)
    loaders = run.agent_indices()
    models: dict[tuple[int, str], Any] = {
        (i, w): load_agent(run.model_path(i, w)) for i in loaders for w in WHICH
    }
    out = []
    for mix in itertools.product(WHICH, repeat=len(loaders)):
        chosen = [models[(i, w)] for i, w in zip(loaders, mix, strict=True)]
        ev = evaluate_models(chosen, cfg.line, cfg.env, episodes=episodes, hours=hours, seed=seed)
        out.append((mix, ev.throughput_per_hour.mean))
    return out


def table(rows: list[tuple[tuple[str, ...], float]]) -> str:
    n = len(rows[0][0])
    head = "| " + " | ".join(f"loader {i}" for i in range(n)) + " | throughput /h |"
    lines = [head, "|" + "---|" * (n + 1)]
    lines += ["| " + " | ".join(mix) + f" | {tp:.1f} |" for mix, tp in rows]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a run directory written by `gantry-sb3 train`")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--hours", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=10_000)
    args = p.parse_args()
    run = RunDirectory(args.run)
    if not run.config_path.is_file() or not all(
        run.model_path(i, w).is_file() for i in run.agent_indices() for w in WHICH
    ):
        p.error(f"{args.run}: not a finished run (needs config.yaml and every best/final zip)")
    if args.episodes < 1 or args.hours <= 0:
        p.error("--episodes at least 1, --hours > 0")
    print(table(mixes(run, args.episodes, args.hours, args.seed)))


if __name__ == "__main__":
    main()
