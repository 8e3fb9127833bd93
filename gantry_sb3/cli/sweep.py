"""``gantry-sb3 sweep``: a grid of configs x seeds trained and validated on Ray Tune.

The grid and its trials: :mod:`gantry_sb3.config.grid`; one trial and the sweep directory's
files: :mod:`gantry_sb3.cli.sweep_trial`; running them on Tune: :mod:`gantry_sb3.cli.sweep_tune`;
the tables: :mod:`gantry_sb3.cli.sweep_results`.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Annotated

import typer

from gantry_sb3.cli.options import BaseConfigOpt, BasePresetOpt, fail
from gantry_sb3.config.files import ConfigError


def sweep_command(
    preset: BasePresetOpt = None,
    config: BaseConfigOpt = None,
    seeds: Annotated[
        int, typer.Option(min=1, help="seeds per grid point: the config's seed, seed+1, ...")
    ] = 8,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,... (repeatable; values as YAML), e.g. agent.learning_rate=1e-3,5e-4 "
            "or line.preset=exp1-all-stations,exp2-restricted",
        ),
    ] = None,
    trials_parallel: Annotated[
        int | None, typer.Option(min=1, help="trials at once (default: as many as the CPUs allow)")
    ] = None,
    address: Annotated[
        str | None,
        typer.Option(
            help="join a Ray cluster: auto, HOST:6379 or ray://HOST:10001 (default: a local runtime)"
        ),
    ] = None,
    cpus_per_trial: Annotated[
        float, typer.Option(min=0.01, help="CPUs Ray reserves per trial")
    ] = 1.0,
    name: Annotated[
        str | None, typer.Option(help="sweep directory (default: <base>-sweep)")
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="training episodes per trial (default: the config's)")
    ] = None,
    val_episodes: Annotated[int, typer.Option(min=1, help="validation episodes per model")] = 20,
    val_hours: Annotated[float, typer.Option(min=0.001, help="hours per validation episode")] = 2.0,
    asha: Annotated[
        bool, typer.Option("--asha", help="stop poor trials early (ASHA on the moving average)")
    ] = False,
    resume: Annotated[
        bool, typer.Option("--resume", help="go on with an interrupted sweep of the same options")
    ] = False,
    out: Annotated[Path, typer.Option(help="parent directory of the sweep")] = Path("runs"),
) -> None:
    """Train and validate a grid of configs x seeds on Ray Tune; a table per grid point."""
    from gantry_sb3.cli.sweep_trial import Validation
    from gantry_sb3.cli.sweep_tune import Cluster, run_sweep
    from gantry_sb3.config.grid import build_trials, parse_grid, sweep_name

    if importlib.util.find_spec("ray") is None:
        fail("the sweep command needs Ray Tune: pip install 'gantry-sb3[ray]'")
    validation = Validation(episodes=val_episodes, hours=val_hours)
    cluster = Cluster(address, trials_parallel, cpus_per_trial, asha)
    try:
        trials = build_trials(
            preset, config, parse_grid(grid or []), seeds=seeds, episodes=episodes
        )
        root = out / (name or sweep_name(preset, config))
        records = run_sweep(trials, root, validation, cluster, resume=resume)
    except ConfigError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        typer.echo(
            "interrupted: rerun the same command with --resume (validated trials are kept, "
            "the others go on from their last checkpoint)",
            err=True,
        )
        raise typer.Exit(130) from None
    failed = sum(r.status == "failed" for r in records)
    if failed:
        fail(f"{failed} trial(s) failed (see {root / 'results.md'}); --resume reruns them", code=1)
