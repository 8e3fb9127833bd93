"""The ``gantry-sb3`` command line (typer): one thin command per task, on top of every layer."""

from gantry_sb3.cli.app import app, fail, main

__all__ = ["app", "fail", "main"]
