"""``gantry-sb3 plot``: the study's figures of runs (see :mod:`gantry_sb3.cli.figures`), or with
``--gantt`` a Gantt chart of event traces (see :mod:`gantry_sb3.cli.figures_gantt`)."""

from __future__ import annotations

import math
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
        typer.Argument(
            help="run directories (several are overlaid); with --gantt, trace files",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="output directory (default: the first run's plots/); with --gantt, the PNG "
            "file (default: the first trace's name with .gantt.png)",
        ),
    ] = None,
    model: Annotated[Which, typer.Option(help="saved models to validate")] = Which.best,
    seed: Annotated[int, typer.Option(help="seed of the validation episodes")] = 0,
    gantt: Annotated[
        bool,
        typer.Option(
            "--gantt",
            help="a Gantt chart of event traces (simulate/evaluate --trace), one above the other",
        ),
    ] = False,
    start: Annotated[
        float | None, typer.Option("--from", help="--gantt: window start, simulated seconds")
    ] = None,
    end: Annotated[
        float | None, typer.Option("--to", help="--gantt: window end, simulated seconds")
    ] = None,
) -> None:
    """Plot training throughput, time between deliveries and action frequencies of runs, or
    with --gantt a Gantt chart of traces."""
    if gantt:
        _plot_gantt(runs, out, start, end)
        return
    if start is not None or end is not None:
        fail("--from and --to set the window of a Gantt chart: give --gantt too")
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


def _plot_gantt(
    traces: list[Path], out: Path | None, start: float | None, end: float | None
) -> None:
    from gantry_sb3.cli.figures_gantt import plot_gantt
    from gantry_sb3.sim.trace import TraceError, read_timeline

    for name, value in (("--from", start), ("--to", end)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            fail(f"{name} must be a finite number of seconds >= 0, got {value}")
    if start is not None and end is not None and start >= end:
        fail(f"--from {start:g} must be before --to {end:g}")
    if out is None:
        out = traces[0].with_name(traces[0].name.removesuffix(".jsonl") + ".gantt.png")
    elif out.is_dir():
        out = out / "gantt.png"
    if out.suffix.lower() != ".png":
        fail(f"-o {out}: the Gantt chart is a PNG: name a .png file or a directory")
    if not out.parent.is_dir():
        fail(f"cannot write {out}: no directory {out.parent}")
    timelines = []
    for path in traces:
        try:
            tl = read_timeline(path, start or 0.0, end)
        except TraceError as exc:
            fail(str(exc))
        if start is not None and start >= tl.episode_end:
            fail(f"--from {start:g} is not before the end of {path} ({tl.episode_end:g} s)")
        timelines.append(tl)
    try:
        plot_gantt(timelines, out)
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {out}")
