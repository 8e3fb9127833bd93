"""The production-line simulator. Knows nothing of Gymnasium or Stable-Baselines3."""

from gantry_sb3.config.line import FailureConfig, LineConfig, LoaderConfig
from gantry_sb3.sim.controllers import FifoController, HeuristicController, RandomController
from gantry_sb3.sim.line import (
    ActionSpace,
    Completion,
    Controller,
    Kind,
    Line,
    LineSnapshot,
    LineStats,
    MachineState,
    RewardType,
)

__all__ = [
    "ActionSpace",
    "Completion",
    "Controller",
    "FailureConfig",
    "FifoController",
    "HeuristicController",
    "Kind",
    "Line",
    "LineConfig",
    "LineSnapshot",
    "LineStats",
    "LoaderConfig",
    "MachineState",
    "RandomController",
    "RewardType",
]
