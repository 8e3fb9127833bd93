"""Validation of trained agents: greedy, masked, over many long episodes.

Every loader is played by its agent's model through a :class:`~gantry_sb3.wrappers.ModelCoPlayer`
(greedy, masks applied), on the run's own line unless another is given. Episodes use seeds
``seed, seed+1, ...``, so controllers compared on the same seeds see the same arrivals,
processing times and failures.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from gantry_sb3.sim import Controller, Line, LineConfig, LineStats
from gantry_sb3.stats import Summary, summarize
from gantry_sb3.wrappers import EnvConfig, ModelCoPlayer


class PerLoader:
    """One controller per loader, as a single line controller."""

    def __init__(self, players: Sequence[Controller]) -> None:
        self.players = list(players)

    def reset(self, line: Line) -> None:
        for p in self.players:
            p.reset(line)

    def decide(self, line: Line, loader: int) -> int:
        return self.players[loader].decide(line, loader)


@dataclass(frozen=True)
class Evaluation:
    throughput_per_hour: Summary
    actions_per_hour: list[float]
    invalid_per_hour: list[float]
    blocked_fraction: list[float]
    destroyed_per_hour: float
    episodes: list[LineStats]

    def as_dict(self) -> dict[str, Any]:
        return {
            "throughput_per_hour": self.throughput_per_hour.as_dict(),
            "actions_per_hour": self.actions_per_hour,
            "invalid_per_hour": self.invalid_per_hour,
            "blocked_fraction": self.blocked_fraction,
            "destroyed_per_hour": self.destroyed_per_hour,
        }


def run_episodes(
    line_config: LineConfig, controller: Controller, episodes: int, hours: float, seed: int
) -> Evaluation:
    line = Line(line_config, seed)
    results = []
    for ep in range(episodes):
        line.reset(seed + ep)
        results.append(line.run(controller, until=hours * 3600.0))
    n = line.n_loaders
    total_h = sum(r.sim_time for r in results) / 3600.0
    return Evaluation(
        throughput_per_hour=summarize([r.throughput_per_hour for r in results]),
        actions_per_hour=[sum(sum(r.actions[i].values()) for r in results) / total_h for i in range(n)],
        invalid_per_hour=[sum(r.invalid[i] for r in results) / total_h for i in range(n)],
        blocked_fraction=[sum(r.blocked_time[i] for r in results) / (total_h * 3600.0) for i in range(n)],
        destroyed_per_hour=sum(r.destroyed for r in results) / total_h,
        episodes=results,
    )


def evaluate_models(
    models: Sequence[Any],
    line_config: LineConfig,
    env_config: EnvConfig,
    *,
    episodes: int = 100,
    hours: float = 2.0,
    seed: int = 0,
) -> Evaluation:
    """Greedy, masked play of one model per loader."""
    players = [ModelCoPlayer(m, i, env_config, deterministic=True) for i, m in enumerate(models)]
    return run_episodes(line_config, PerLoader(players), episodes, hours, seed)
