"""What the commands share: the one-line error, the common options and their checks.

Every command module imports this one and nothing imports the command modules but
:mod:`gantry_sb3.cli.app`, so the CLI has no import cycle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar, get_args

import typer

from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import SavedModel

if TYPE_CHECKING:
    from gantry_sb3.config.line import LineConfig

T = TypeVar("T")


def fail(message: str, code: int = 2) -> NoReturn:
    """A one-line error on stderr and a non-zero exit, instead of a traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def choice_enum(name: str, values: Iterable[str]) -> type[Enum]:
    """A str enum for typer's choices, made from where the values are defined (a config
    ``Literal``, a table of controllers), so the two cannot drift apart; ``a-b`` is member ``a_b``."""
    return Enum(name, [(v.replace("-", "_"), v) for v in values], type=str)  # type: ignore[return-value]


Which = choice_enum("Which", get_args(SavedModel))  # a run's saved models: best, final

PresetOpt = Annotated[
    str | None, typer.Option("--preset", "-p", help="preset name (see `presets`)")
]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]
# A sweep's base, which its --grid values change.
BasePresetOpt = Annotated[
    str | None, typer.Option("--preset", "-p", help="base preset (see `presets`)")
]
BaseConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="base YAML config file")]


def line_config(preset: str | None, config: Path | None) -> LineConfig:
    """The line of a preset or file, validated with the file's other sections, as `train` does."""
    from gantry_sb3.config.run import load_run_config

    try:
        return load_run_config(preset, config).line
    except ConfigError as exc:
        fail(str(exc))


def check_hours(hours: float) -> None:
    if not (math.isfinite(hours) and hours > 0):
        fail(f"--hours must be a positive finite number of hours, got {hours}")


def check_seed(seed: int) -> None:
    if seed < 0:  # numpy's seed sequences take no negative entropy
        fail(f"--seed must be 0 or more, got {seed}")


def of_bound(bound: Any, throughput_per_hour: float) -> float | None:
    """A throughput as % of the bound for JSON: None where the bound is 0 (JSON has no nan)."""
    pct = bound.percent(throughput_per_hour)
    return pct if math.isfinite(pct) else None


def of_bound_text(bound: Any, throughput_per_hour: float) -> str:
    pct = of_bound(bound, throughput_per_hour)
    if pct is None:
        return "(no part can be finished in so short an episode: the bound is 0)"
    return f"({pct:.1f}% of the bound {bound.per_hour:.1f})"


def line_source(preset: str | None, config: Path | None) -> str:
    """How a command names its line: the config file, else the preset (the default one too)."""
    from gantry_sb3.config.files import DEFAULT_PRESET

    return str(config) if config is not None else (preset or DEFAULT_PRESET)


def check_trace_path(path: Path) -> None:
    """--trace FILE must be writable as a file, checked before any episode runs."""
    if path.is_dir():
        fail(f"--trace {path} is a directory: name the trace file")
    if not path.parent.is_dir():
        fail(f"--trace {path}: no directory {path.parent}")


def write_trace(path: Path, record: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``record(*args, **kwargs)``, an episode writing its trace to ``path``; a failed write
    is one line."""
    try:
        return record(*args, **kwargs)
    except OSError as exc:
        fail(f"cannot write trace {path}: {exc.strerror or exc}")


def listen_address(listen: str, token: str | None, what: str) -> tuple[str, int]:
    """The checked --listen address of ``what`` (before anything is written); needs [bridge]."""
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        fail(f"{what} needs the bridge extra ({exc.name} is missing): pip install -e '.[bridge]'")
    from gantry_sb3.bridge.server import ListenError, check_exposure, parse_listen

    try:
        host, port = parse_listen(listen)
        check_exposure(host, token)
    except ListenError as exc:
        fail(str(exc))
    return host, port
