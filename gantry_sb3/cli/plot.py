"""``gantry-sb3 plot``: the study's figures of runs (see :mod:`gantry_sb3.cli.figures`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from gantry_sb3.cli.options import Which, fail
from gantry_sb3.config.files import ConfigError

if TYPE_CHECKING:
    from gantry_sb3.sim import LineConfig


def plot_command(
    runs: Annotated[
        list[Path],
        typer.Argument(help="run directories (several are overlaid)", show_default=False),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="output directory (default: the first run's plots/)"),
    ] = None,
    model: Annotated[Which, typer.Option(help="saved models to validate")] = Which.best,
    seed: Annotated[int, typer.Option(help="seed of the validation episodes")] = 0,
) -> None:
    """Plot training throughput, time between deliveries and action frequencies of runs."""
    from gantry_sb3.cli.figures import (
        MissingModelsError,
        TrainingRun,
        Validation,
        fifo_deliveries,
        load_training_run,
        plot_actions,
        plot_deliveries,
        plot_training,
        run_labels,
        validate,
    )

    try:
        loaded = [load_training_run(p, n) for p, n in zip(runs, run_labels(runs), strict=True)]
    except ConfigError as exc:
        fail(str(exc))
    out = out if out is not None else runs[0] / "plots"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"cannot create {out}: {exc.strerror or exc}")
    written = [out / "training_throughput.png"]
    plot_training(loaded, written[0])

    validated: list[tuple[TrainingRun, Validation]] = []
    for tr in loaded:
        try:
            validated.append((tr, validate(tr, model, seed)))
        except MissingModelsError as exc:
            typer.echo(f"warning: {exc}; skipping its delivery and action plots", err=True)
        except ConfigError as exc:
            fail(str(exc))
    if validated:
        lines: list[tuple[str, LineConfig]] = []
        for tr, _ in validated:
            if all(tr.config.line != line for _, line in lines):
                lines.append((tr.name, tr.config.line))
        references = [
            ("FIFO" if len(lines) == 1 else f"FIFO (line of {name})", fifo_deliveries(line, seed))
            for name, line in lines
        ]
        series = [(f"{tr.name} ({model.value})", v.deliveries) for tr, v in validated]
        written.append(out / "deliveries.png")
        plot_deliveries(series, references, written[-1], seed)
        for tr, v in validated:
            written.append(out / f"actions_{tr.name.replace('/', '_')}.png")
            plot_actions(tr.name, v.actions, written[-1])
    for p in written:
        typer.echo(f"wrote {p}")
