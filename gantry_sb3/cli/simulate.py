"""``gantry-sb3 simulate``: a hand-written controller on a line, its throughput."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from gantry_sb3.cli.options import (
    ConfigOpt,
    JsonOpt,
    PresetOpt,
    check_hours,
    check_seed,
    check_trace_path,
    choice_enum,
    fail,
    line_config,
    line_source,
    of_bound,
    of_bound_text,
    write_trace,
)

if TYPE_CHECKING:
    from gantry_sb3.sim import Controller


# The controllers by name, each built from its episode's seed and the planner's options
# (imported when used: the CLI starts without the simulator).
def _fifo(seed: int, horizon: float, samples: int) -> Controller:
    from gantry_sb3.sim import FifoController

    return FifoController()


def _heuristic(seed: int, horizon: float, samples: int) -> Controller:
    from gantry_sb3.sim import HeuristicController

    return HeuristicController()


def _random(seed: int, horizon: float, samples: int) -> Controller:
    from gantry_sb3.sim import RandomController

    return RandomController(seed)


def _rollout(seed: int, horizon: float, samples: int) -> Controller:
    from gantry_sb3.sim.planner import RolloutPlanner

    return RolloutPlanner(horizon=horizon, samples=samples, seed=seed)


CONTROLLERS: dict[str, Callable[[int, float, int], Controller]] = {
    "fifo": _fifo,
    "heuristic": _heuristic,
    "random": _random,
    "rollout": _rollout,
}
# The planner's defaults (gantry_sb3.sim.planner.RolloutPlanner), without importing it here.
DEFAULT_HORIZON = 120.0
DEFAULT_SAMPLES = 2
Policy = choice_enum("Policy", CONTROLLERS)


def simulate_command(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    policy: Annotated[Policy, typer.Option(help="controller for every loader")] = Policy.fifo,
    hours: Annotated[float, typer.Option(min=0.001, help="simulated hours per episode")] = 2.0,
    episodes: Annotated[int, typer.Option(min=1)] = 10,
    seed: int = 0,
    horizon: Annotated[
        float, typer.Option(help="rollout: simulated seconds each look-ahead plays")
    ] = DEFAULT_HORIZON,
    samples: Annotated[
        int, typer.Option(min=1, help="rollout: sampled futures per action on a stochastic line")
    ] = DEFAULT_SAMPLES,
    json_out: JsonOpt = False,
    trace: Annotated[
        Path | None,
        typer.Option(
            help="write the first episode's event trace (JSON Lines, docs/trace.md) to this file"
        ),
    ] = None,
) -> None:
    """Run a hand-written controller or the look-ahead planner on a line and report throughput."""
    from gantry_sb3.sim import make_line, run_episode
    from gantry_sb3.sim.bound import throughput_bound
    from gantry_sb3.sim.ceiling import expected_ceiling
    from gantry_sb3.sim.stats import by_product, summarize

    check_hours(hours)
    check_seed(seed)
    if not 0 <= horizon < float("inf"):
        fail(f"--horizon must be a finite number of seconds >= 0, got {horizon}")
    if trace is not None:
        check_trace_path(trace)
    cfg = line_config(preset, config)
    line = make_line(cfg, seed=seed)
    results = []
    for ep in range(episodes):
        controller = CONTROLLERS[policy.value](seed + ep, horizon, samples)
        if ep == 0 and trace is not None:
            from gantry_sb3.sim.trace import record_episode

            results.append(
                write_trace(
                    trace, record_episode, line, controller, hours * 3600.0, trace, seed,
                    policy=policy.value, source=line_source(preset, config), hours=hours,
                )
            )  # fmt: skip
            continue
        line.reset(seed + ep)
        results.append(run_episode(line, controller, until=hours * 3600.0))
    tput = summarize([r.throughput_per_hour for r in results])
    finished = summarize([float(r.finished) for r in results])
    per_loader = [
        summarize([r.actions_per_hour[i] for r in results]).mean for i in range(line.n_loaders)
    ]
    bound = throughput_bound(cfg, hours * 3600.0)
    ceiling = expected_ceiling(cfg, hours * 3600.0, bound=bound)
    products = by_product(results, cfg.product_names) if cfg.products else None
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
            "bound_per_hour": bound.per_hour,
            "percent_of_bound": of_bound(bound, tput.mean),
            "expected_ceiling_per_hour": ceiling.limit_per_hour,
            "trace": str(trace) if trace is not None else None,
        }
        if policy.value == "rollout":
            out.update(horizon=horizon, samples=samples)
        if products is not None:  # only on lines with products: the others' output is unchanged
            out["products"] = products
        typer.echo(json.dumps(out))
        return
    typer.echo(
        f"policy {policy.value}, {episodes} episode(s) of {hours:g} h, seeds {seed}..{seed + episodes - 1}"
    )
    typer.echo(f"throughput/h   {tput}  {of_bound_text(bound, tput.mean)}")
    typer.echo(f"finished parts {finished}")
    typer.echo(
        f"expected ceiling {ceiling.limit_per_hour:.1f}/h: the most any controller can finish "
        f"on average ({ceiling.binding})"
    )
    for name, figures in (products or {}).items():
        typer.echo(f"  {name}: {_per_hour_text(figures)}")
    for i, a in enumerate(per_loader):
        typer.echo(f"loader {i + 1}: {a:.0f} actions/h")
    if trace is not None:
        typer.echo(f"trace of the episode of seed {seed}: {trace}")


def _per_hour_text(figures: dict) -> str:
    """One product's throughput/h (mean ± CI) and mean arrivals, for the text report."""
    tput = figures["throughput_per_hour"]
    return (
        f"{tput['mean']:.1f} ± {tput['ci95']:.1f}/h "
        f"({figures['finished']['mean']:.1f} finished of {figures['arrived']:.1f} arrived)"
    )
