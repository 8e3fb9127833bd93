"""Typed, validated configuration of a production line.

Plain pydantic models, loadable from YAML. Validation errors name the offending field, so a
typo in a config file reads as ``line.loaders.1.area: ...`` rather than a traceback deep in
the simulator.

Every number must be finite (an infinite travel time or arrival interval would stall the line
forever). The durations of a loader's actions (load, unload, travel segments, a wait's timeout,
``idle_time``) are at least :data:`MIN_ACTION_SECONDS`: a loader then decides at most a
thousand times per simulated second, so every episode ends after a bounded number of decisions
(a ``wait_timeout`` of 1e-9 s let FIFO take 2 million decisions to advance 0.002 s). Nothing
on a gantry line happens in less than a millisecond.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    PositiveFloat,
    PositiveInt,
    field_validator,
    model_validator,
)

CONVEYOR_IN = "Conveyor_In"
CONVEYOR_OUT = "Conveyor_Out"

# Default segment times of the study's line (seconds).
TRAVEL_AFTER_IN = 1.5
TRAVEL_INSIDE_STEP = 1.25
TRAVEL_BETWEEN_STEPS = 1.75
TRAVEL_BEFORE_OUT = 2.0

MIN_ACTION_SECONDS = 1e-3
ActionSeconds = Annotated[float, Field(ge=MIN_ACTION_SECONDS)]


def station_letter(index: int) -> str:
    """0 -> 'A', 25 -> 'Z', 26 -> 'AA' (spreadsheet style, for long lines)."""
    name = ""
    index += 1
    while index:
        index, rem = divmod(index - 1, 26)
        name = chr(ord("A") + rem) + name
    return name


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class FailureConfig(_Strict):
    """Machine failures: time to failure ~ Exp(mtbf) over processing time, repair ~ Erlang(k, mttr)."""

    enabled: bool = False
    mtbf: PositiveFloat = 270.0
    mttr: PositiveFloat = 30.0
    erlang_k: PositiveInt = 2


class LoaderConfig(_Strict):
    """One I-loader: its work area (first and last station, inclusive) and start station."""

    area: tuple[str, str]
    start: str | None = None


class LineConfig(_Strict):
    """A straight line: Conveyor_In, ``steps`` work steps of m machines each, Conveyor_Out."""

    steps: PositiveInt = 3
    machines_per_step: PositiveInt | list[PositiveInt] = 2
    travel_times: list[ActionSeconds] | None = Field(
        default=None,
        description="segment times between adjacent stations; default from the study's rule",
    )
    drive_overhead: NonNegativeFloat = Field(
        default=0.0, description="fixed start/stop time added to every drive (acceleration)"
    )
    load_time: ActionSeconds = 2.5
    unload_time: ActionSeconds = 2.5
    processing_times: PositiveFloat | list[PositiveFloat] = 10.0
    processing_spread: NonNegativeFloat = Field(
        default=0.0, description="processing time is uniform in [t - spread, t + spread]"
    )
    arrival_interval: PositiveFloat | tuple[PositiveFloat, PositiveFloat] = Field(
        default=10.0, description="fixed interval, or [lo, hi] for a uniform interval"
    )
    conveyor_in_capacity: PositiveInt = 4
    failures: FailureConfig = FailureConfig()
    loaders: list[LoaderConfig] = Field(
        default_factory=lambda: [
            LoaderConfig(area=(CONVEYOR_IN, "Station_D")),
            LoaderConfig(area=("Station_C", CONVEYOR_OUT)),
        ]
    )
    wait_timeout: ActionSeconds = 10.0
    wait_wakes_on: Literal["any", "area"] = Field(
        default="any",
        description="'any': every passive change ends a wait; 'area': only changes in the own work area",
    )
    idle_time: ActionSeconds = Field(
        default=1.0,
        description="duration of actions that would otherwise take no time "
        "(drive to the own station, a drive that cannot move at all)",
    )

    # ---- derived layout -------------------------------------------------------------------
    @property
    def machines(self) -> list[int]:
        if isinstance(self.machines_per_step, int):
            return [self.machines_per_step] * self.steps
        return list(self.machines_per_step)

    @property
    def station_names(self) -> list[str]:
        n_work = sum(self.machines)
        return [CONVEYOR_IN, *(f"Station_{station_letter(i)}" for i in range(n_work)), CONVEYOR_OUT]

    @property
    def station_steps(self) -> list[int]:
        """Work step (0-based) of each station; -1 for the conveyors."""
        steps = [-1]
        for k, m in enumerate(self.machines):
            steps += [k] * m
        return [*steps, -1]

    @property
    def segment_times(self) -> list[float]:
        if self.travel_times is not None:
            return list(self.travel_times)
        steps = self.station_steps
        n = len(steps)
        times = []
        for i in range(n - 1):
            if i == 0:
                times.append(TRAVEL_AFTER_IN)
            elif i == n - 2:
                times.append(TRAVEL_BEFORE_OUT)
            elif steps[i] == steps[i + 1]:
                times.append(TRAVEL_INSIDE_STEP)
            else:
                times.append(TRAVEL_BETWEEN_STEPS)
        return times

    @property
    def step_processing_times(self) -> list[float]:
        if isinstance(self.processing_times, (int, float)):
            return [float(self.processing_times)] * self.steps
        return list(self.processing_times)

    def station_index(self, name: str) -> int:
        return self.station_names.index(name)

    # ---- validation -----------------------------------------------------------------------
    @field_validator("arrival_interval")
    @classmethod
    def _interval_ordered(cls, v: float | tuple[float, float]) -> float | tuple[float, float]:
        if isinstance(v, tuple) and v[0] > v[1]:
            raise ValueError(f"arrival_interval [lo, hi] needs lo <= hi, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _check_layout(self) -> LineConfig:
        if isinstance(self.machines_per_step, list) and len(self.machines_per_step) != self.steps:
            raise ValueError(
                f"machines_per_step: {len(self.machines_per_step)} entries for {self.steps} steps"
            )
        if isinstance(self.processing_times, list) and len(self.processing_times) != self.steps:
            raise ValueError(
                f"processing_times: {len(self.processing_times)} entries for {self.steps} steps"
            )
        names = self.station_names
        n = len(names)
        if self.travel_times is not None and len(self.travel_times) != n - 1:
            raise ValueError(
                f"travel_times: {len(self.travel_times)} segments given, the line has {n - 1}"
            )
        if self.processing_spread >= min(self.step_processing_times):
            raise ValueError("processing_spread must be smaller than every processing time")
        n_loaders = len(self.loaders)
        if n_loaders == 0:
            raise ValueError("loaders: at least one loader is needed")
        if n_loaders > n:
            raise ValueError(f"loaders: {n_loaders} loaders for only {n} stations")
        index = {name: i for i, name in enumerate(names)}
        areas = []
        for i, loader in enumerate(self.loaders):
            for end in loader.area:
                if end not in index:
                    raise ValueError(
                        f"loaders.{i}.area: unknown station {end!r} (stations: {', '.join(names)})"
                    )
            lo, hi = index[loader.area[0]], index[loader.area[1]]
            if lo > hi:
                raise ValueError(
                    f"loaders.{i}.area: {loader.area[0]} lies right of {loader.area[1]}"
                )
            # Loaders never pass each other, so loader i can never reach the i leftmost stations
            # (nor the rightmost ones of the loaders to its right).
            if lo < i or hi > n - n_loaders + i:
                raise ValueError(
                    f"loaders.{i}.area: {loader.area[0]}..{loader.area[1]} includes stations that "
                    f"loader {i + 1} can never reach past its neighbours"
                )
            if loader.start is not None:
                if loader.start not in index:
                    raise ValueError(f"loaders.{i}.start: unknown station {loader.start!r}")
                if not lo <= index[loader.start] <= hi:
                    raise ValueError(f"loaders.{i}.start: {loader.start} is outside its work area")
            areas.append((lo, hi))
        for i in range(1, n_loaders):
            (plo, phi), (lo, hi) = areas[i - 1], areas[i]
            if lo < plo or hi < phi:
                raise ValueError(
                    f"loaders.{i}.area: work areas out of order (loader {i + 1}'s area must not "
                    f"start or end left of loader {i}'s)"
                )
            if lo > phi + 1:
                gap = names[phi + 1]
                raise ValueError(f"loaders: station {gap} lies in no loader's work area")
        if areas[0][0] != 0:
            raise ValueError(f"loaders.0.area: {CONVEYOR_IN} must be in the first loader's area")
        if areas[-1][1] != n - 1:
            raise ValueError(
                f"loaders.{n_loaders - 1}.area: {CONVEYOR_OUT} must be in the last loader's area"
            )
        starts = self.start_stations
        for i, (lo, hi) in enumerate(areas):
            if not lo <= starts[i] <= hi:  # a default start pushed past the area's end
                raise ValueError(
                    f"loaders.{i}.start: no start station left in its work area "
                    f"{names[lo]}..{names[hi]} (the loaders to its left stand up to "
                    f"{names[starts[i] - 1]})"
                )
        for i in range(1, n_loaders):
            if starts[i] <= starts[i - 1]:
                raise ValueError(
                    f"loaders.{i}.start: loader {i + 1} must start right of loader {i} "
                    f"({names[starts[i]]} vs {names[starts[i - 1]]})"
                )
        return self

    @property
    def areas(self) -> list[tuple[int, int]]:
        index = {name: i for i, name in enumerate(self.station_names)}
        return [(index[ld.area[0]], index[ld.area[1]]) for ld in self.loaders]

    @property
    def start_stations(self) -> list[int]:
        """Start station of each loader: given, else the first free station of its area."""
        index = {name: i for i, name in enumerate(self.station_names)}
        starts: list[int] = []
        for ld, (lo, _hi) in zip(self.loaders, self.areas, strict=True):
            if ld.start is not None:
                starts.append(index[ld.start])
            else:
                starts.append(max(lo, starts[-1] + 1) if starts else lo)
        return starts
