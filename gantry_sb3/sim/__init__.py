"""The production-line simulator behind the :class:`LineBackend` protocol.

Knows nothing of Gymnasium, Stable-Baselines3 or torch.
"""

from gantry_sb3.config.line import FailureConfig, LineConfig, LoaderConfig
from gantry_sb3.sim.backend import (
    ActionSpace,
    Completion,
    Controller,
    Kind,
    LineBackend,
    LineLayout,
    LineStats,
    MachineState,
    RewardType,
)
from gantry_sb3.sim.controllers import FifoController, HeuristicController, RandomController
from gantry_sb3.sim.episode import Episode, run_episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.sim.line import Line

__all__ = [
    "ActionSpace",
    "Completion",
    "Controller",
    "Episode",
    "FailureConfig",
    "FifoController",
    "HeuristicController",
    "Kind",
    "Line",
    "LineBackend",
    "LineConfig",
    "LineLayout",
    "LineStats",
    "LoaderConfig",
    "MachineState",
    "RandomController",
    "RewardType",
    "make_line",
    "run_episode",
]
