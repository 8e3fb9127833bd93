"""Named line and experiment presets, shipped as YAML files beside this module."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file and field."""


def preset_names() -> list[str]:
    return sorted(
        p.name.removesuffix(".yaml")
        for p in resources.files(__package__).iterdir()
        if p.name.endswith(".yaml")
    )


def _read_yaml(text: str, origin: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        detail = " ".join(str(exc).split())  # PyYAML's message spans several lines
        raise ConfigError(f"{origin}: not valid YAML: {detail}") from exc
    if data is None:
        # An empty file is a mistake (a wrong or truncated file), not a wish for defaults: the
        # bare defaults are not even the default preset, and would be used silently.
        raise ConfigError(
            f"{origin}: the file is empty; give its sections (line, env, agent, training), "
            "or leave out --config for the default preset"
        )
    if not isinstance(data, dict):
        raise ConfigError(
            f"{origin}: expected a mapping at the top level, got {type(data).__name__}"
        )
    return data


def load_preset(name: str) -> dict[str, Any]:
    """The raw (unvalidated) mapping of a preset."""
    names = preset_names()
    if name not in names:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(names)}")
    text = resources.files(__package__).joinpath(f"{name}.yaml").read_text()
    return _read_yaml(text, f"preset {name}")


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The raw mapping of a YAML config file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {p} is a directory, not a YAML file")
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"config file {p} is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
            f"{exc.start})"
        ) from exc
    except OSError as exc:
        raise ConfigError(f"config file {p} cannot be read: {exc.strerror or exc}") from exc
    return _read_yaml(text, str(p))


def preset_description(name: str) -> str:
    return str(load_preset(name).get("description", ""))
