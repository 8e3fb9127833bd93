"""The look-ahead planner on every preset, next to FIFO, the heuristic and the bound.

For each preset: throughput per hour of FIFO, the heuristic and ``RolloutPlanner`` (same seeds,
``--episodes`` episodes of ``--hours``), the planner's decisions per second and CPU seconds per
episode (one process, one core), and the bound. Learned agents are added from run directories
given with ``--run PRESET=DIR`` (their best models, validated greedily on the same seeds).
Writes a Markdown table, rewritten after every preset, so a stopped run keeps what it finished.

    python benchmarks/bench_planner.py --episodes 3 --out docs/planner.md
    python benchmarks/bench_planner.py --presets exp2-restricted --horizon 60 120 240
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from gantry_sb3.config.files import load_line_config, preset_names
from gantry_sb3.sim import FifoController, HeuristicController, Line, run_episode
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.planner import RolloutPlanner


def _episodes(cfg, make, episodes: int, hours: float, seed: int) -> tuple[float, float, int]:
    """Mean throughput/h, CPU seconds per episode and decisions over ``episodes`` episodes."""
    line = Line(cfg, seed)
    tput, cpu, decisions = 0.0, 0.0, 0
    for ep in range(episodes):
        line.reset(seed + ep)
        controller = make()
        t0 = time.process_time()
        stats = run_episode(line, controller, hours * 3600.0)
        cpu += time.process_time() - t0
        tput += stats.throughput_per_hour
        decisions += sum(sum(a.values()) for a in stats.actions)
    return tput / episodes, cpu / episodes, decisions


def _learned(run_dir: str, episodes: int, hours: float, seed: int) -> float:
    from gantry_sb3.config.run import run_config_from_file
    from gantry_sb3.learning.evaluation import evaluate_agents, load_agent
    from gantry_sb3.learning.rundir import RunDirectory

    run = RunDirectory(run_dir)
    cfg = run_config_from_file(run.config_path)
    models = [load_agent(run.model_path(i, "best")) for i in run.agent_indices()]
    result = evaluate_agents(
        models, cfg.line, cfg.env, cfg.training.sarl, episodes=episodes, hours=hours, seed=seed
    )
    return result.throughput_per_hour.mean


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="*", default=None, help="default: every preset")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--hours", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--horizon", type=float, nargs="+", default=[RolloutPlanner().horizon])
    parser.add_argument("--samples", type=int, default=RolloutPlanner().samples)
    parser.add_argument("--run", action="append", default=[], help="PRESET=RUN_DIR (learned)")
    parser.add_argument("--out", type=Path, default=None, help="Markdown table to write")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # one core, as the target says
    runs = dict(item.split("=", 1) for item in args.run)
    presets = args.presets or preset_names()
    head = (
        f"Planner benchmark: {args.episodes} episode(s) of {args.hours:g} h per preset, seeds "
        f"{args.seed}.., K = {args.samples} sampled futures on stochastic lines; "
        f"{platform.machine()}, CPython {platform.python_version()}, one core; load average "
        f"{os.getloadavg()[0]:.2f} at the start.\n\n"
    )
    cols = "| preset | FIFO | heuristic | " + " | ".join(
        f"planner H={h:g} s | decisions/s | CPU s per episode" for h in args.horizon
    )
    rows = [
        cols + " | learned | bound | best % of bound |",
        "|---" * (6 + 3 * len(args.horizon)) + "|",
    ]
    for preset in presets:
        cfg = load_line_config(preset)
        kw = {"episodes": args.episodes, "hours": args.hours, "seed": args.seed}
        fifo, _, _ = _episodes(cfg, FifoController, **kw)
        heur, _, _ = _episodes(cfg, HeuristicController, **kw)
        cells = [f"{fifo:.1f}", f"{heur:.1f}"]
        best = max(fifo, heur)
        for h in args.horizon:
            plan, cpu, decisions = _episodes(
                cfg,
                lambda h=h: RolloutPlanner(horizon=h, samples=args.samples, seed=args.seed),
                **kw,
            )
            best = max(best, plan)
            rate = decisions / (cpu * args.episodes) if cpu > 0 else float("nan")
            cells += [f"{plan:.1f}", f"{rate:,.0f}", f"{cpu:.1f}"]
        learned = ""
        if preset in runs:
            value = _learned(runs[preset], **kw)
            best = max(best, value)
            learned = f"{value:.1f}"
        bound = throughput_bound(cfg, args.hours * 3600.0)
        cells += [learned, f"{bound.per_hour:.1f}", f"{bound.percent(best):.1f}"]
        rows.append(f"| {preset} | " + " | ".join(cells) + " |")
        print(rows[-1], flush=True)
        if args.out is not None:
            args.out.write_text(head + "\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
