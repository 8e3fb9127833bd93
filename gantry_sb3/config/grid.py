"""A sweep's grid: ``--grid KEY=V1,V2`` options, and the trials they make with the seeds.

Grid keys are dotted config keys (``agent.learning_rate``; ``rewards.function`` when only one
section has the field); values are YAML scalars. ``line.preset`` switches the base preset. Every
trial's config is built and validated here, before anything runs (:func:`build_trials`).
"""

from __future__ import annotations

import copy
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from gantry_sb3.config.files import DEFAULT_PRESET, ConfigError, load_raw
from gantry_sb3.config.run import SECTION_MODELS, RunConfig, load_run_config

SECTIONS = tuple(SECTION_MODELS)
PRESET_KEY = "line.preset"  # grid key that switches the base preset


# ---- the grid ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class GridAxis:
    """One ``--grid KEY=V1,V2`` option."""

    key: str  # as given, e.g. "rewards.function"
    path: tuple[str, ...]  # into the config, e.g. ("env", "rewards", "function")
    labels: tuple[str, ...]  # the values as typed, for names and tables
    values: tuple[Any, ...]  # the values parsed as YAML scalars


_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def parse_scalar(text: str) -> Any:
    """A YAML scalar; also ``1e-3`` as a float (PyYAML's YAML 1.1 reads it as a string)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"grid value {text!r} is not valid YAML") from exc
    if isinstance(value, str) and _FLOAT.match(value):
        return float(value)
    return value


def split_values(text: str) -> list[str]:
    """Split at commas outside brackets, so ``[64,64],[32,32]`` gives two lists."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    parts.append(text[start:].strip())
    return parts


def _section_fields() -> dict[str, set[str]]:
    return {name: set(model.model_fields) for name, model in SECTION_MODELS.items()}


def resolve_key(key: str) -> tuple[str, ...]:
    """``agent.learning_rate`` as is; ``rewards.function`` into the one section that has it."""
    parts = tuple(key.split("."))
    if not all(parts):
        raise ConfigError(f"grid key {key!r}: empty part")
    if parts[0] in SECTIONS:
        if len(parts) < 2:
            raise ConfigError(f"grid key {key!r}: name a field of the {parts[0]} section")
        return parts
    owners = [s for s, fields in _section_fields().items() if parts[0] in fields]
    if len(owners) != 1:
        why = f"in {' and '.join(owners)}" if owners else "in no section"
        raise ConfigError(
            f"grid key {key!r}: {parts[0]} is {why}; write it as SECTION.{key} "
            f"(sections {', '.join(SECTIONS)})"
        )
    return (owners[0], *parts)


def parse_axis(spec: str) -> GridAxis:
    key, sep, text = spec.partition("=")
    key = key.strip()
    if not sep or not key or not text.strip():
        raise ConfigError(f"--grid {spec!r}: expected KEY=VALUE[,VALUE...]")
    labels = split_values(text)
    if not all(labels):
        raise ConfigError(f"--grid {spec!r}: empty value")
    if len(set(labels)) != len(labels):
        raise ConfigError(f"--grid {spec!r}: a value is repeated")
    if key == PRESET_KEY:
        return GridAxis(key, (), tuple(labels), tuple(labels))
    path = resolve_key(key)
    if path == ("training", "seed"):
        raise ConfigError("--grid training.seed: the seeds come from --seeds")
    return GridAxis(key, path, tuple(labels), tuple(parse_scalar(v) for v in labels))


def parse_grid(specs: Sequence[str]) -> list[GridAxis]:
    axes = [parse_axis(s) for s in specs]
    paths = [a.path or ("preset",) for a in axes]
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if p[: len(q)] == q or q[: len(p)] == p:
                raise ConfigError(f"--grid {'.'.join(p)} overlaps another --grid key")
    return axes


# ---- the trials -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trial:
    name: str  # also its run directory's name
    point: tuple[tuple[str, str], ...]  # (key, value label) of every grid axis
    seed: int
    config: RunConfig


def _deep_set(section: dict[str, Any], path: Sequence[str], value: Any, key: str) -> None:
    node = section
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"grid key {key!r}: {part} is not a mapping in the base config")
        node = child
    node[path[-1]] = value


def trial_config(
    preset: str | None,
    config: Path | None,
    point: Sequence[tuple[GridAxis, int]],
    seed_offset: int,
    episodes: int | None,
) -> RunConfig:
    """The base config with one grid point's values (nested keys merged, not replaced)."""
    for axis, i in point:
        if axis.key == PRESET_KEY:
            preset, config = str(axis.values[i]), None
    raw, origin = load_raw(preset, config)
    sections: dict[str, dict[str, Any]] = {}
    for axis, i in point:
        if axis.key == PRESET_KEY:
            continue
        name = axis.path[0]
        if name not in sections:
            base = raw.get(name) or {}
            if not isinstance(base, dict):
                raise ConfigError(f"{origin}: {name}: expected a mapping")
            sections[name] = copy.deepcopy(base)
        _deep_set(sections[name], axis.path[1:], axis.values[i], axis.key)
    training = sections.setdefault("training", copy.deepcopy(raw.get("training") or {}))
    if episodes is not None:
        training["episodes"] = episodes
    cfg = load_run_config(preset, config, sections)
    seed = cfg.training.seed + seed_offset
    return cfg.model_copy(update={"training": cfg.training.model_copy(update={"seed": seed})})


def _safe(text: str) -> str:
    """A directory name: brackets and quotes dropped, other odd characters as '-'."""
    text = re.sub(r"[\[\]{}'\" ]", "", text)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-")


def build_trials(
    preset: str | None,
    config: Path | None,
    axes: Sequence[GridAxis],
    *,
    seeds: int,
    episodes: int | None = None,
) -> list[Trial]:
    """Every grid point times every seed, validated now: a bad value fails before any training."""
    if preset is not None and config is not None:
        raise ConfigError("give either --preset or --config, not both")
    if config is not None and any(a.key == PRESET_KEY for a in axes):
        raise ConfigError(f"--grid {PRESET_KEY} switches the base preset; use it with --preset")
    if episodes is not None and any(a.path == ("training", "episodes") for a in axes):
        raise ConfigError("give --episodes or --grid training.episodes, not both")
    points: list[list[tuple[GridAxis, int]]] = [[]]
    for axis in axes:
        points = [[*p, (axis, i)] for p in points for i in range(len(axis.values))]
    trials = []
    for point in points:
        varying = [f"{a.key}={a.labels[i]}" for a, i in point if len(a.values) > 1]
        base = trial_config(preset, config, point, 0, episodes)  # load and validate once
        for k in range(seeds):
            seed = base.training.seed + k
            cfg = base.model_copy(
                update={"training": base.training.model_copy(update={"seed": seed})}
            )
            name = _safe("_".join([*varying, f"s{cfg.training.seed}"]))
            labels = tuple((a.key, a.labels[i]) for a, i in point)
            trials.append(Trial(name, labels, cfg.training.seed, cfg))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ConfigError("two grid points give the same trial name; use plainer values")
    return trials


def sweep_name(preset: str | None, config: Path | None) -> str:
    """A sweep's directory name when ``--name`` is not given: ``<base>-sweep``."""
    base = preset or (config.stem if config is not None else DEFAULT_PRESET)
    return f"{base}-sweep"
