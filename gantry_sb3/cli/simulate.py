"""``gantry-sb3 simulate``: a hand-written controller on a line, its throughput."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated

import typer

from gantry_sb3.cli.options import (
    ConfigOpt,
    JsonOpt,
    PresetOpt,
    check_hours,
    check_seed,
    choice_enum,
    line_config,
)

if TYPE_CHECKING:
    from gantry_sb3.sim import Controller


# The controllers by name, each built from its episode's seed (imported when used: the CLI
# starts without the simulator).
def _fifo(seed: int) -> Controller:
    from gantry_sb3.sim import FifoController

    return FifoController()


def _heuristic(seed: int) -> Controller:
    from gantry_sb3.sim import HeuristicController

    return HeuristicController()


def _random(seed: int) -> Controller:
    from gantry_sb3.sim import RandomController

    return RandomController(seed)


CONTROLLERS: dict[str, Callable[[int], Controller]] = {
    "fifo": _fifo,
    "heuristic": _heuristic,
    "random": _random,
}
Policy = choice_enum("Policy", CONTROLLERS)


def simulate_command(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    policy: Annotated[Policy, typer.Option(help="controller for every loader")] = Policy.fifo,
    hours: Annotated[float, typer.Option(min=0.001, help="simulated hours per episode")] = 2.0,
    episodes: Annotated[int, typer.Option(min=1)] = 10,
    seed: int = 0,
    json_out: JsonOpt = False,
) -> None:
    """Run a hand-written controller on a line and report throughput."""
    from gantry_sb3.sim import Line
    from gantry_sb3.sim.stats import summarize

    check_hours(hours)
    check_seed(seed)
    cfg = line_config(preset, config)
    line = Line(cfg, seed=seed)
    results = []
    for ep in range(episodes):
        line.reset(seed + ep)
        results.append(line.run(CONTROLLERS[policy.value](seed + ep), until=hours * 3600.0))
    tput = summarize([r.throughput_per_hour for r in results])
    finished = summarize([float(r.finished) for r in results])
    per_loader = [
        summarize([r.actions_per_hour[i] for r in results]).mean for i in range(line.n_loaders)
    ]
    if json_out:
        out = {
            "policy": policy.value,
            "episodes": episodes,
            "hours": hours,
            "seed": seed,
            "throughput_per_hour": tput.as_dict(),
            "finished": finished.as_dict(),
            "actions_per_hour": per_loader,
            "destroyed": sum(r.destroyed for r in results) / episodes,
            "invalid_per_episode": [
                sum(r.invalid[i] for r in results) / episodes for i in range(line.n_loaders)
            ],
            "blocked_seconds_per_episode": [
                sum(r.blocked_time[i] for r in results) / episodes for i in range(line.n_loaders)
            ],
        }
        typer.echo(json.dumps(out))
        return
    typer.echo(
        f"policy {policy.value}, {episodes} episode(s) of {hours:g} h, seeds {seed}..{seed + episodes - 1}"
    )
    typer.echo(f"throughput/h   {tput}")
    typer.echo(f"finished parts {finished}")
    for i, a in enumerate(per_loader):
        typer.echo(f"loader {i + 1}: {a:.0f} actions/h")
