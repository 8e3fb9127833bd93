"""The ``gantry-sb3`` command line."""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from gantry_sb3.presets import ConfigError

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="Cooperative multi-agent RL for gantry loaders in production lines, on Stable-Baselines3.",
)


def fail(message: str, code: int = 2) -> NoReturn:
    """A one-line error on stderr and a non-zero exit, instead of a traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


PresetOpt = Annotated[
    str | None, typer.Option("--preset", "-p", help="preset name (see `presets`)")
]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]


class Policy(str, Enum):
    fifo = "fifo"
    random = "random"


@app.command()
def presets() -> None:
    """List the shipped presets."""
    from gantry_sb3.presets import preset_description, preset_names

    for name in preset_names():
        typer.echo(f"{name:32s} {preset_description(name)}")


@app.command()
def simulate(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    policy: Annotated[Policy, typer.Option(help="controller for every loader")] = Policy.fifo,
    hours: Annotated[float, typer.Option(min=0.001, help="simulated hours per episode")] = 2.0,
    episodes: Annotated[int, typer.Option(min=1)] = 10,
    seed: int = 0,
    json_out: JsonOpt = False,
) -> None:
    """Run a hand-written controller on a line and report throughput."""
    from gantry_sb3.config import load_line_config
    from gantry_sb3.sim import FifoController, Line, RandomController
    from gantry_sb3.stats import summarize

    try:
        cfg = load_line_config(preset, config)
    except ConfigError as exc:
        fail(str(exc))
    line = Line(cfg, seed=seed)
    results = []
    for ep in range(episodes):
        line.reset(seed + ep)
        controller = FifoController() if policy is Policy.fifo else RandomController(seed + ep)
        results.append(line.run(controller, until=hours * 3600.0))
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


@app.command()
def bound(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    hours: Annotated[float, typer.Option(min=0.001, help="episode length the bound is for")] = 2.0,
    json_out: JsonOpt = False,
) -> None:
    """Upper bound on a line's throughput (arrivals, machines, loaders); see gantry_sb3.bound."""
    from gantry_sb3.bound import throughput_bound
    from gantry_sb3.config import load_line_config

    try:
        cfg = load_line_config(preset, config)
    except ConfigError as exc:
        fail(str(exc))
    b = throughput_bound(cfg, hours * 3600.0)
    if json_out:
        typer.echo(json.dumps(b.as_dict()))
        return
    typer.echo(f"upper bound: {b.per_hour:.1f} parts/h over {hours:g} h (binding: {b.binding})")
    for name, v in b.limits.items():
        typer.echo(f"  {name:32s} {v:8.1f} /h")


def main() -> None:  # pragma: no cover - console entry
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
