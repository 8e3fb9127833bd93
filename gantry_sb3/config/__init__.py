"""Configuration, in one home: every section of a run as a typed, validated pydantic model.

``line`` (:class:`LineConfig`, the simulator's), ``env`` (:class:`EnvConfig`, the views'),
``agent`` and ``training`` (:class:`AgentConfig`, :class:`TrainingConfig`), together a
:class:`RunConfig`; read from presets or YAML files by :mod:`gantry_sb3.config.files`.
"""

from gantry_sb3.config.env import EnvConfig, RestrictionConfig, RewardConfig
from gantry_sb3.config.files import ConfigError, load_line_config, preset_names
from gantry_sb3.config.line import FailureConfig, LineConfig, LoaderConfig
from gantry_sb3.config.run import (
    AgentConfig,
    RunConfig,
    TrainingConfig,
    load_run_config,
    run_config_from_file,
)

__all__ = [
    "AgentConfig",
    "ConfigError",
    "EnvConfig",
    "FailureConfig",
    "LineConfig",
    "LoaderConfig",
    "RestrictionConfig",
    "RewardConfig",
    "RunConfig",
    "TrainingConfig",
    "load_line_config",
    "load_run_config",
    "preset_names",
    "run_config_from_file",
]
