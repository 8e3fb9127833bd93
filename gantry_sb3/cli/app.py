"""The ``gantry-sb3`` command line: the typer app, one command per module of this package.

Each command module translates its options into calls of the layers below and imports only
:mod:`gantry_sb3.cli.options` of the CLI; heavy modules (torch, SB3, matplotlib, Ray) are
imported inside the commands, so ``--help`` and ``simulate`` start quickly.
"""

from __future__ import annotations

import sys

import typer

from gantry_sb3.cli.bound import bound_command
from gantry_sb3.cli.evaluate import evaluate_command
from gantry_sb3.cli.export import export_command
from gantry_sb3.cli.generate import generate_command
from gantry_sb3.cli.guard import guard_command
from gantry_sb3.cli.plot import plot_command
from gantry_sb3.cli.presets import presets_command
from gantry_sb3.cli.replay import replay_command
from gantry_sb3.cli.serve import serve_command
from gantry_sb3.cli.simulate import simulate_command
from gantry_sb3.cli.sweep import sweep_command
from gantry_sb3.cli.train import train_command

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    help="Cooperative multi-agent RL for gantry loaders in production lines, on Stable-Baselines3.",
)
app.command("presets")(presets_command)
app.command("simulate")(simulate_command)
app.command("bound")(bound_command)
app.command("generate")(generate_command)
app.command("train")(train_command)
app.command("evaluate")(evaluate_command)
app.command("export")(export_command)
app.command("guard")(guard_command)
app.command("serve")(serve_command)
app.command(
    "plot",
    help="Write PNG figures of runs (training curve, deliveries, actions) or, with --gantt, "
    "a Gantt chart of event traces.",
)(plot_command)
app.command("replay")(replay_command)
app.command("sweep", help="Grid over seeds and config keys on Ray Tune; aggregated table.")(
    sweep_command
)


def main() -> None:  # pragma: no cover - console entry
    try:
        code = app(prog_name="gantry-sb3", standalone_mode=False)
    except typer.TyperException as exc:  # click's errors, as typer vendors them
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()  # the help text, as a bare `gantry-sb3` has always shown
        else:
            # A bad option or value: one line naming it, like every other refusal (click's
            # own message spans a usage line and a framed box).
            ctx = getattr(exc, "ctx", None)
            where = f"{ctx.command_path}: " if ctx is not None else ""
            typer.echo(f"error: {where}{' '.join(exc.format_message().split())}", err=True)
        sys.exit(exc.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)
