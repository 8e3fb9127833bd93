"""Reading configurations: presets and YAML files into validated, typed sections.

Presets are YAML files shipped in :mod:`gantry_sb3.presets`; a config file has the same sections
(``description``, ``line``, ``env``, ``agent``, ``training``). Errors are :class:`ConfigError`, one
line naming the file and the field.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from gantry_sb3.config.line import LineConfig

_PRESETS = "gantry_sb3.presets"

SECTIONS = ("description", "line", "env", "agent", "training")
DEFAULT_PRESET = "exp2-restricted"  # without --preset and --config

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file and field."""


def preset_names() -> list[str]:
    return sorted(
        p.name.removesuffix(".yaml")
        for p in resources.files(_PRESETS).iterdir()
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
    text = resources.files(_PRESETS).joinpath(f"{name}.yaml").read_text()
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


def format_validation_error(exc: ValidationError, section: str, origin: str) -> str:
    """One line per problem, each naming the field: ``origin: line.loaders.1.area: ...``."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in (section, *err["loc"]))
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"{origin}: {loc}: {msg}")
    return "; ".join(parts)


def validate_section(model: type[M], data: dict[str, Any], section: str, origin: str) -> M:
    raw = data.get(section) or {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{origin}: {section}: expected a mapping, got {type(raw).__name__}")
    try:
        return model(**raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, section, origin)) from exc


def load_raw(
    preset: str | None = None, config: str | Path | None = None
) -> tuple[dict[str, Any], str]:
    """The raw mapping of a preset or config file (exactly one, or the default preset)."""
    if preset is not None and config is not None:
        raise ConfigError("give either --preset or --config, not both")
    if config is not None:
        data, origin = load_config_file(config), str(config)
    else:
        name = preset or DEFAULT_PRESET
        data, origin = load_preset(name), f"preset {name}"
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"{origin}: unknown top-level key(s) {', '.join(unknown)}; allowed: {', '.join(SECTIONS)}"
        )
    return data, origin


def load_line_config(preset: str | None = None, config: str | Path | None = None) -> LineConfig:
    data, origin = load_raw(preset, config)
    return validate_section(LineConfig, data, "line", origin)
