"""What the study's restrictions cost the rules: FIFO and the heuristic as they are, and confined
to the agents' mask (their advice mapped into it as ``env.rule_hint`` does without allowing it:
a barred drive becomes the allowed drive on the way, else wait), on the generated lines of
``bench_lines.py`` and every multi-agent preset. A rule that loses much inside the mask shows a
line where the mask bars the coordination the rule relies on (a drive behind a neighbour, who
then gives way), so learners confined to it start behind.

    python benchmarks/bench_rules_in_mask.py [--episodes 5] [--hours 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_lines import GENERATED, multi_agent_presets

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.run import load_run_config
from gantry_sb3.sim import FifoController, HeuristicController, Line
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.wrappers.advice import RuleAdvisor, advised_local_action
from gantry_sb3.wrappers.decision import LoaderDecision


class RuleInMask:
    """A rule's decisions, each mapped into the loader's mask."""

    def __init__(self, env: EnvConfig, rule: str) -> None:
        self.env, self.rule = env, rule

    def reset(self, line: Line) -> None:
        self.decisions = [LoaderDecision(line, i, self.env) for i in range(line.n_loaders)]
        self.advisor = RuleAdvisor.named(self.rule)

    def decide(self, line: Line, i: int) -> int:
        d = self.decisions[i]
        d.observe()  # refreshes the mask
        chosen = self.advisor.decide(line, i)
        a = advised_local_action(chosen, line, i, d.actions.to_local, d.rules.mask)
        return d.actions.to_global[a if a >= 0 else d.actions.wait]


def throughput(config, controller, episodes: int, hours: float) -> float:
    out = []
    for seed in range(10_000, 10_000 + episodes):
        line = Line(config, seed=seed)
        line.reset(seed)
        out.append(len(line.run(controller, hours * 3600.0).deliveries) / hours)
    return float(np.mean(out))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--hours", type=float, default=2.0)
    args = p.parse_args()
    lines = {n: (generate_line(s, **kw), EnvConfig()) for n, (s, kw) in GENERATED.items()}
    for name in multi_agent_presets():
        cfg = load_run_config(preset=name)
        lines[name] = (cfg.line, cfg.env)
    print("| line | FIFO | FIFO within the mask | heuristic | heuristic within the mask |")
    print("|---|---|---|---|---|")
    for name, (line, env) in lines.items():
        row = [
            throughput(line, FifoController(), args.episodes, args.hours),
            throughput(line, RuleInMask(env, "fifo"), args.episodes, args.hours),
            throughput(line, HeuristicController(), args.episodes, args.hours),
            throughput(line, RuleInMask(env, "heuristic"), args.episodes, args.hours),
        ]
        print(f"| {name} | " + " | ".join(f"{x:.1f}" for x in row) + " |", flush=True)


if __name__ == "__main__":
    main()
