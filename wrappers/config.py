"""Configuration of the Gymnasium views: episode length, observation, penalty, rewards, rules."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, NonNegativeFloat, PositiveFloat

from gantry_sb3.restrictions import RestrictionConfig
from gantry_sb3.rewards import RewardConfig


class EnvConfig(BaseModel):
    """How a line is presented to the agents.

    ``observation``: ``local`` is the study's per-agent state, ``global`` the full line (ablation).
    ``penalty``: P(s) of a restricted action (see :mod:`gantry_sb3.restrictions`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    episode_minutes: PositiveFloat = 20.0
    observation: Literal["local", "global"] = "local"
    penalty: NonNegativeFloat = 100.0
    rewards: RewardConfig = RewardConfig()
    restrictions: RestrictionConfig = RestrictionConfig()

    @property
    def episode_seconds(self) -> float:
        return self.episode_minutes * 60.0
