"""The contract's bodies as pydantic models: what ``/docs`` shows is what the server checks.

Field names are the contract's (issue 15); fields marked *added* are ours, all optional, for
twins that know more than the contract asks (``docs/bridge.md``). Unknown fields are refused,
so that a misspelt optional field is not silently ignored.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt

Seconds = Annotated[float, Field(ge=0, allow_inf_nan=False)]
LoaderAction = Literal["idle", "drive", "load", "unload", "wait"]
MachineStatus = Literal["empty", "processing", "finished", "failed"]
Outcome = Literal["none", "load", "unload", "deliver", "wait_blocking", "invalid"]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LoaderState(_Body):
    station: str = Field(description="station it stands at, or departed from in its drive")
    action: LoaderAction = Field(description="what it does; idle while it asks for a decision")
    target: str | None = Field(description="the drive's target station (null unless driving)")
    blocked: bool = Field(description="waiting in front of a neighbour that is in its way")
    gripper: Literal["finished"] | Annotated[StrictInt, Field(ge=1)] | None = Field(
        description="null: empty; the held workpiece's next work step (1-based); 'finished'"
    )
    action_end: Seconds | None = Field(
        default=None, description="added: planned end of its current action (simulator clock)"
    )


class ConveyorIn(_Body):
    queue: Annotated[StrictInt, Field(ge=0)] = Field(description="workpieces waiting")


class LineStateBody(_Body):
    loaders: list[LoaderState] = Field(description="every loader, left to right")
    machines: dict[str, MachineStatus] = Field(description="every machine by station name")
    conveyor_in: ConveyorIn
    expected_finish: dict[str, Seconds] | None = Field(
        default=None,
        description="added: planned end of processing of the processing machines",
    )


class SimStart(_Body):
    line: dict[str, Any] = Field(description="the YAML line section ({} for the defaults)")
    seed: StrictInt | None = Field(default=None, description="the simulator's episode seed")


class SimStarted(_Body):
    episode: str
    stations: list[str]
    actions: list[list[str]] = Field(
        description="per loader, the names of its actions (global ids: see docs/bridge.md)"
    )
    seed: int | None = Field(
        description="added: the episode's seed: the simulator's own, else the one the server "
        "offers (the in-process seed sequence); null if neither"
    )
    episode_seconds: float | None = Field(
        description="added: the episode length the server's config expects"
    )


class QueryAgent(_Body):
    episode: str
    loader: Annotated[StrictInt, Field(ge=0)]
    time: Seconds = Field(description="the simulator's clock in seconds")
    last_outcome: Outcome = Field(description="what the loader's previous action achieved")
    last_step: Annotated[StrictInt, Field(ge=1)] | None = Field(
        description="the work step (1-based) of a correct unload, else null"
    )
    state: LineStateBody
    was_blocked: bool | None = Field(
        default=None, description="added: the loader was blocked during its previous action"
    )


class AgentAnswer(_Body):
    action: int = Field(description="global action id")
    name: str


class FinalOutcome(_Body):
    loader: Annotated[StrictInt, Field(ge=0)]
    last_outcome: Outcome
    last_step: Annotated[StrictInt, Field(ge=1)] | None = None


class SimEnd(_Body):
    episode: str
    time: Seconds
    finished: Annotated[StrictInt, Field(ge=0)]
    final_outcomes: list[FinalOutcome] = Field(
        default_factory=list,
        description="added: outcomes of actions that completed exactly at the end time (their "
        "queries were not sent)",
    )
    destroyed: Annotated[StrictInt, Field(ge=0)] | None = Field(
        default=None, description="added: workpieces scrapped in the episode"
    )
    blocked_seconds: list[Seconds] | None = Field(
        default=None, description="added: per loader, the time it spent blocked"
    )
    state: LineStateBody | None = Field(
        default=None,
        description="added: STATE at the end time (else the last query's is the final state)",
    )


class SimEnded(_Body):
    episode: str
    throughput_per_hour: float
    next_episode: bool = Field(description="added: whether the server takes another episode")


class ErrorBody(_Body):
    error: str = Field(description="one line saying what was refused and why")
