"""``gantry-sb3 generate``: a line drawn from the seeded family, as a config file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gantry_sb3.cli.options import fail


def generate_command(
    seed: Annotated[int, typer.Option(help="the line is a function of the seed and the options")],
    loaders: Annotated[int | None, typer.Option(help="1-4 loaders (default: drawn)")] = None,
    steps: Annotated[int | None, typer.Option(help="2-5 work steps (default: drawn)")] = None,
    stochastic: Annotated[
        bool | None,
        typer.Option(
            "--stochastic/--deterministic", help="uniform arrivals and processing, or fixed"
        ),
    ] = None,
    failures: Annotated[bool | None, typer.Option("--failures/--no-failures")] = None,
    overlap: Annotated[
        bool | None,
        typer.Option("--overlap/--disjoint", help="neighbours share transfers, or only a step"),
    ] = None,
    overhead: Annotated[
        bool | None, typer.Option("--overhead/--no-overhead", help="a drive overhead or none")
    ] = None,
    arrival_load: Annotated[
        float | None,
        typer.Option(help="arrival rate / estimated capacity (default: drawn in 0.6-1.15)"),
    ] = None,
    products: Annotated[
        int, typer.Option(help="product types with their own routes (0: none, else 2-4)")
    ] = 0,
    kinematics: Annotated[
        bool, typer.Option("--kinematics", help="accelerating drives (a motion model)")
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="write the config file here")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace an existing --out")
    ] = False,
) -> None:
    """Draw a line from the seeded family and print (or write) it as a config file for `train -c`."""
    import yaml

    from gantry_sb3.sim.generator import describe, generate_line, line_file_mapping

    if seed < 0:
        fail(f"--seed must be 0 or more, got {seed}")
    if out is not None:
        if out.exists() and (out.is_dir() or not overwrite):
            fail(f"{out} exists; give another --out" + ("" if out.is_dir() else " or --overwrite"))
        if not out.parent.is_dir():
            fail(f"{out.parent} is not a directory")
    try:
        cfg = generate_line(
            seed,
            loaders=loaders,
            steps=steps,
            stochastic=stochastic,
            failures=failures,
            overlap=overlap,
            drive_overhead=overhead,
            arrival_load=arrival_load,
            products=products,
            kinematics=kinematics,
        )
    except ValueError as exc:
        fail(str(exc))
    text = yaml.safe_dump(
        line_file_mapping(cfg, f"generated line, seed {seed}: {describe(cfg)}"),
        sort_keys=False,
        default_flow_style=None,
        width=100,
    )
    if out is None:
        typer.echo(text, nl=False)
        return
    import os
    import tempfile

    tmp = None
    try:  # a temporary file renamed into place: a failed write leaves nothing behind
        fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, out)
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {out}: {describe(cfg)}")
