"""The ``gantry-sb3`` command line (typer): one thin command per task, on top of every layer."""

from gantry_sb3.cli.app import app, main
from gantry_sb3.cli.options import fail

__all__ = ["app", "fail", "main"]
