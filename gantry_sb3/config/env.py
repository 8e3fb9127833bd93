"""How a line is presented to the agents: episode length, observation, penalty, rewards, rules.

The rule numbers (:class:`Restriction`) and the reward values are documented where they are
applied, in :mod:`gantry_sb3.wrappers.restrictions` and :mod:`gantry_sb3.wrappers.rewards`.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    PositiveFloat,
    field_validator,
    model_validator,
)


class Restriction(IntEnum):
    LOAD_FULL_GRIPPER = 1
    LOAD_EMPTY_STATION = 2
    LOAD_UNFINISHED_MACHINE = 3
    LOAD_AT_CONVEYOR_OUT = 4
    LOAD_NEXT_STEP_OCCUPIED = 5
    UNLOAD_EMPTY_GRIPPER = 6
    UNLOAD_AT_CONVEYOR_IN = 7
    UNLOAD_INTO_OCCUPIED = 8
    UNLOAD_WRONG_STEP = 9
    DRIVE_TO_OWN_STATION = 10
    DRIVE_BEHIND_NEIGHBOUR = 11
    LOAD_NEXT_STEP_OUTSIDE_AREA = 12
    DRIVE_INTO_BLOCKED_NEIGHBOUR = 13


# Every rule. Rule 12 bars a load the loader could never unload (its gripper would stay full for
# the rest of the episode: learned policies that did so stalled the line, docs/results-lines.md,
# 2026-12-21 sixth); the study added it with its restricted work areas, and the presets of its
# all-stations experiments pin the study's list without it.
DEFAULT_RESTRICTIONS: tuple[int, ...] = tuple(range(1, 14))


class RestrictionConfig(BaseModel):
    """Which restrictions are on (rule numbers 1-13, see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: tuple[int, ...] = DEFAULT_RESTRICTIONS
    prune_idle_wait: bool = True

    @field_validator("enabled")
    @classmethod
    def _known_rules(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        unknown = [r for r in v if r not in Restriction._value2member_map_]
        if unknown:
            raise ValueError(f"unknown restriction(s) {unknown}; rules are numbered 1-13")
        return tuple(sorted(set(v)))


class RewardConfig(BaseModel):
    """Values of the reward function; see the module docstring."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    function: Literal["default", "graduated"] = "default"
    deliver: float = 5.0
    unload: float = 2.0
    load: float = 1.0
    blocking_wait: float = -3.0
    invalid: float = 0.0
    other: float = 0.0
    drive_penalty: Literal["none", "consecutive", "every"] = "none"
    drive_penalty_value: float = -1.0
    line_share: float = Field(
        default=0.0,
        ge=0.0,
        le=1.0,
        description="share w of each loader's reward that is the line's output: (1 - w) * own "
        "reward + w * delivery reward * workpieces delivered during its step; 1: every loader "
        "earns the same (a common-payoff game); 0: the study's own rewards",
    )
    team_share: float = Field(
        default=0.0,
        ge=0.0,
        le=1.0,
        description="share w of each loader's reward that is the team's: (1 - w) * own reward "
        "+ w * the own rewards of every loader (its own included) that came in during its step; "
        "1: a common payoff as dense as the own rewards; needs every loader to have a view "
        "(threaded training); excludes line_share",
    )

    @model_validator(mode="after")
    def _check_shares(self) -> RewardConfig:
        if self.line_share > 0 and self.team_share > 0:
            raise ValueError("line_share and team_share exclude each other: set one")
        return self


class EnvConfig(BaseModel):
    """How a line is presented to the agents.

    ``observation``: ``local`` is the study's per-agent state (0/1 features), ``global`` the full
    line (ablation), ``anticipating`` the local state plus remaining processing and action times
    and Conveyor_In's queue length, scaled to [0, 1] (the single-agent view then adds them to its
    global state); see :mod:`gantry_sb3.wrappers.observation`.
    ``penalty``: P(s) of a restricted action (see :mod:`gantry_sb3.wrappers.restrictions`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    episode_minutes: PositiveFloat = 20.0
    observation: Literal["local", "global", "anticipating"] = "local"
    rule_hint: tuple[Literal["fifo", "heuristic"], ...] = Field(
        default=(),
        description="rules whose advised action (one-hot, per rule) follows the observation: "
        "the agent sees what FIFO or the heuristic would do now; (): the study's observation",
    )
    penalty: NonNegativeFloat = 100.0
    rewards: RewardConfig = RewardConfig()
    restrictions: RestrictionConfig = RestrictionConfig()

    @field_validator("rule_hint")
    @classmethod
    def _distinct_rules(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(v)) != len(v):
            raise ValueError(f"rule_hint names a rule twice: {list(v)}")
        return v

    @property
    def episode_seconds(self) -> float:
        return self.episode_minutes * 60.0
