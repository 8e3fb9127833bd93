"""Per-agent Gymnasium views over the shared line (imported as ``gantry_sb3.wrappers``).

PettingZoo's AEC environment lives in :mod:`gantry_sb3.wrappers.pettingzoo_env` and is not
imported here, so this package works without the optional ``pettingzoo`` extra.
"""

from gantry_sb3.config.env import EnvConfig

from .agent_view import AgentView
from .global_view import GlobalView
from .observation import (
    Observation,
    global_observation,
    local_observation,
    make_observation,
)
from .shared import ModelCoPlayer, SharedLine, SharedLineAbortedError, run_threads

__all__ = [
    "AgentView",
    "EnvConfig",
    "GlobalView",
    "ModelCoPlayer",
    "Observation",
    "SharedLine",
    "SharedLineAbortedError",
    "global_observation",
    "local_observation",
    "make_observation",
    "run_threads",
]
