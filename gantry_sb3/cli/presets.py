"""``gantry-sb3 presets``: the shipped lines and experiments."""

from __future__ import annotations

import typer


def presets_command() -> None:
    """List the shipped presets."""
    from gantry_sb3.config.files import preset_description, preset_names

    for name in preset_names():
        typer.echo(f"{name:32s} {preset_description(name)}")
