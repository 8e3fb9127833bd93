"""``gantry-sb3 bound``: the proven upper bound on the parts any controller can finish."""

from __future__ import annotations

import json
import math
from typing import Annotated

import typer

from gantry_sb3.cli.options import ConfigOpt, JsonOpt, PresetOpt, check_hours, line_config


def bound_command(
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    hours: Annotated[float, typer.Option(help="episode length the bound is for")] = 2.0,
    json_out: JsonOpt = False,
) -> None:
    """Upper bound on the parts any controller can finish in an episode; each term, see docs/bound.md.

    Also the expected ceiling: the most any controller can finish on average, from the mean
    arrival interval and the parts failures scrap (gantry_sb3/sim/ceiling.py)."""
    from gantry_sb3.sim.bound import throughput_bound
    from gantry_sb3.sim.ceiling import expected_ceiling

    check_hours(hours)
    cfg = line_config(preset, config)
    b = throughput_bound(cfg, hours * 3600.0)
    c = expected_ceiling(cfg, hours * 3600.0, bound=b)
    if json_out:
        typer.echo(json.dumps({"hours": hours, **b.as_dict(), "expected_ceiling": c.as_dict()}))
        return
    typer.echo(
        f"upper bound: {b.per_hour:.1f} parts/h, at most {b.max_finished} parts in {hours:g} h, "
        f"for every controller in every episode (binding: {b.binding})"
    )
    first = b.first_delivery_seconds
    typer.echo(
        f"no part can be finished before {first:.2f} s; long-run rate {b.long_run_per_hour:.1f}/h"
        if math.isfinite(first)
        else "no route from Conveyor_In to Conveyor_Out: nothing can be finished"
    )
    typer.echo(f"  {'term':32s} {'parts':>6s} {'/h':>8s}")
    for t in b.terms:
        mark = "*" if t.name == b.binding else " "
        typer.echo(f"{mark} {t.name:32s} {t.max_finished:6d} {t.per_hour:8.1f}  {t.note}")
    typer.echo(
        f"expected ceiling: {c.limit_per_hour:.1f} parts/h on average over episodes "
        f"(binding: {c.binding}; arrivals and scrap {c.per_hour:.1f}/h: at most "
        f"{c.expected_arrivals:.1f} arrivals in time to be finished, {100 * c.survival:.1f}% "
        "of them not scrapped by failures)"
    )
