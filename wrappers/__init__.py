"""The env layer: per-agent Gymnasium views over a shared line (imported as ``gantry_sb3.wrappers``).

The env concepts live here too: restrictions, rewards, observations, the decision interface
(:mod:`.decision`) and the info keys a learner reads (:mod:`.info_keys`). Nothing here imports
a learner: model adapters (co-players) live in :mod:`gantry_sb3.learning.players`.

PettingZoo's AEC environment lives in :mod:`gantry_sb3.wrappers.pettingzoo_env` and is not
imported here, so this package works without the optional ``pettingzoo`` extra.
"""

from gantry_sb3.config.env import EnvConfig

from .agent_view import AgentView
from .decision import GlobalDecision, LoaderDecision
from .global_view import GlobalView
from .observation import (
    Observation,
    global_observation,
    local_observation,
    make_observation,
)
from .shared import SharedLine
from .turns import SharedLineAbortedError, run_threads

__all__ = [
    "AgentView",
    "EnvConfig",
    "GlobalDecision",
    "GlobalView",
    "LoaderDecision",
    "Observation",
    "SharedLine",
    "SharedLineAbortedError",
    "global_observation",
    "local_observation",
    "make_observation",
    "run_threads",
]
