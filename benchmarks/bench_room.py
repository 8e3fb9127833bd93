"""How much room the rules leave on the generator's lines: the best rule against the expected ceiling.

For each of ``--lines`` lines drawn by ``gantry_sb3.sim.generator`` (seeds 0, 1, ..., the
generator's own mix of shapes), FIFO and the heuristic play the same ``--episodes`` seeded
episodes; the room is the expected ceiling (``gantry_sb3.sim.ceiling``: the lower of the mean
arrivals x survival and the sure bound) over the better rule's mean, minus one. A line with
little room is one where no controller, learned or not, can gain much on average; a line with
much room may or may not allow a gain (the ceiling does not see blocking between loaders).
Writes a Markdown table, rewritten after every line, so a stopped run keeps what it finished.

    python benchmarks/bench_room.py --lines 60 --episodes 20 --out docs/room.md
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

from gantry_sb3.sim import FifoController, HeuristicController, Line
from gantry_sb3.sim.ceiling import expected_ceiling
from gantry_sb3.sim.generator import describe, generate_line


def rule_mean(line: Line, make: type, episodes: int, seconds: float, seed: int) -> float:
    """Mean throughput/h of a rule over seeded episodes."""
    values = []
    for ep in range(episodes):
        line.reset(seed + ep)
        values.append(line.run(make(), until=seconds).throughput_per_hour)
    return statistics.mean(values)


def summary(rooms: list[float]) -> str:
    n = len(rooms)
    share = {cut: sum(r < cut for r in rooms) for cut in (1.0, 3.0, 10.0)}
    return (
        f"{n} lines: room below 1% on {share[1.0]}, below 3% on {share[3.0]}, below 10% on "
        f"{share[10.0]}; median {statistics.median(rooms):+.1f}%, mean {statistics.mean(rooms):+.1f}%."
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lines", type=int, default=60)
    p.add_argument("--first", type=int, default=0, help="generator seed of the first line")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--hours", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=10_000, help="first episode seed")
    p.add_argument("--out", type=Path, default=Path("docs/room.md"))
    args = p.parse_args()
    if args.lines < 1 or args.episodes < 1 or not args.hours > 0:
        p.error("--lines and --episodes at least 1, --hours > 0")
    seconds = args.hours * 3600.0
    started = time.perf_counter()
    rows, rooms = [], []
    head = (
        "| generator seed | line | FIFO /h | heuristic /h | expected ceiling /h (binding) "
        "| sure bound /h | room over the best rule |\n|---|---|---|---|---|---|---|\n"
    )
    for seed in range(args.first, args.first + args.lines):
        cfg = generate_line(seed)
        line = Line(cfg, seed=args.seed)
        fifo = rule_mean(line, FifoController, args.episodes, seconds, args.seed)
        heuristic = rule_mean(line, HeuristicController, args.episodes, seconds, args.seed)
        c = expected_ceiling(cfg, seconds)
        best = max(fifo, heuristic)
        room = 100.0 * (c.limit_per_hour / best - 1.0) if best > 0 else float("nan")
        rooms.append(room)
        rows.append(
            f"| {seed} | {describe(cfg)} | {fifo:.1f} | {heuristic:.1f} "
            f"| {c.limit_per_hour:.1f} ({c.binding}) | {c.sure_bound_per_hour:.1f} | {room:+.1f}% |"
        )
        text = (
            "# Room over the rules on generated lines\n\n"
            f"Produced by `python benchmarks/bench_room.py --lines {args.lines} --first {args.first} "
            f"--episodes {args.episodes} --hours {args.hours:g}` on {time.strftime('%Y-%m-%d')}: "
            f"{len(rows)} of {args.lines} lines, {(time.perf_counter() - started) / 60:.1f} min, "
            f"{platform.machine()} ({os.cpu_count()} cores), 1-min load {os.getloadavg()[0]:.1f} "
            "at the last write. FIFO and the heuristic play the same episodes (seeds "
            f"{args.seed}...). Room: the expected ceiling over the better rule's mean, minus one "
            "(negative: the rule's sample mean is above the ceiling by chance).\n\n"
            f"{summary(rooms)}\n\n" + head + "\n".join(rows) + "\n"
        )
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(rows[-1], flush=True)
    print(summary(rooms))


if __name__ == "__main__":
    main()
