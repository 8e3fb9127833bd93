"""Resolving configurations: presets or YAML files into validated, typed objects."""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from gantry_sb3.presets import ConfigError, load_config_file, load_preset
from gantry_sb3.sim.config import LineConfig

SECTIONS = ("description", "line", "env", "agent", "training")
DEFAULT_PRESET = "exp2-restricted"  # without --preset and --config

M = TypeVar("M", bound=BaseModel)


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
