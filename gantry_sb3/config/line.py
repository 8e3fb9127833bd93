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

Two optional parts describe a line closer to a factory's (issue 16):

* **Products** (``products``, ``product_sequence``, ``accepts``): product types, each with its
  route (the work steps it visits, in order; it may skip steps) and processing times; Conveyor_In
  releases them by a seeded mix of shares or in a fixed cyclic order; machines may be dedicated
  to some products. Without ``products`` every workpiece is the one implicit product that visits
  every step, as in the study.
* **Kinematics** (``kinematics``): station positions in metres and the drives' maximum speed,
  acceleration and deceleration; a drive from rest to rest then follows the trapezoidal (or, if
  too short to reach full speed, the triangular) velocity profile, :meth:`KinematicsConfig.drive_time`.
  Without it a drive takes the sum of its segment times (``travel_times``).
"""

from __future__ import annotations

import math
from itertools import pairwise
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


class ProductConfig(_Strict):
    """A product type: the work steps it visits, in order, and its processing time at each."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.+-]+$")
    route: list[PositiveInt] | None = Field(
        default=None,
        min_length=1,
        description="work steps (1-based) the product visits, in increasing order; default every step",
    )
    processing_times: PositiveFloat | list[PositiveFloat] | None = Field(
        default=None,
        description="processing time per visited step (or one for all); default the line's",
    )
    share: float | None = Field(
        default=None,
        gt=0.0,
        le=1.0,
        description="its share of the seeded mix at Conveyor_In; default equal shares",
    )


class KinematicsConfig(_Strict):
    """A motion model: every drive, from rest to rest, follows a trapezoidal velocity profile.

    Accelerate at ``acceleration`` to ``max_speed``, cruise, brake at ``deceleration``; a drive
    too short to reach full speed is triangular (its peak speed is where the two ramps meet).
    A drive that stops on the way (in front of a neighbour) ends one profile there and starts
    another, so it pays the stop.
    """

    positions: list[NonNegativeFloat] | None = Field(
        default=None,
        description="each station's position in metres from Conveyor_In (increasing); default: "
        "the segment times at max_speed (so only the ramps add time)",
    )
    max_speed: PositiveFloat = Field(description="m/s")
    acceleration: PositiveFloat = Field(description="m/s^2")
    deceleration: PositiveFloat | None = Field(
        default=None, description="m/s^2; default the acceleration"
    )

    @property
    def braking(self) -> float:
        return self.acceleration if self.deceleration is None else self.deceleration

    def drive_time(self, distance: float) -> float:
        """Seconds of a drive from rest to rest over ``distance`` metres."""
        if distance <= 0.0:
            return 0.0
        v, a, b = self.max_speed, self.acceleration, self.braking
        if distance >= v * v / (2.0 * a) + v * v / (2.0 * b):  # trapezoidal: reaches v
            return distance / v + v / (2.0 * a) + v / (2.0 * b)
        return math.sqrt(2.0 * distance * (a + b) / (a * b))  # triangular

    def passing_time(self, distance: float, travelled: float) -> float:
        """Seconds after the start of a rest-to-rest drive over ``distance`` metres at which it
        has covered ``travelled`` metres (0 <= travelled <= distance)."""
        if travelled <= 0.0:
            return 0.0
        total = self.drive_time(distance)
        if travelled >= distance:
            return total
        v, a, b = self.max_speed, self.acceleration, self.braking
        up, down = v * v / (2.0 * a), v * v / (2.0 * b)
        if distance >= up + down:
            peak, end_up, start_down = v, up, distance - down
        else:
            peak = math.sqrt(2.0 * distance * a * b / (a + b))
            end_up = start_down = peak * peak / (2.0 * a)
        if travelled <= end_up:
            return math.sqrt(2.0 * travelled / a)
        if travelled <= start_down:
            return peak / a + (travelled - end_up) / peak
        return total - math.sqrt(2.0 * (distance - travelled) / b)


DEFAULT_PRODUCT = "workpiece"  # the one product of a line without ``products``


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
    products: list[ProductConfig] = Field(
        default_factory=list,
        description="product types with their routes; default one product visiting every step",
    )
    product_sequence: list[str] | None = Field(
        default=None,
        min_length=1,
        description="Conveyor_In releases the products in this cyclic order (names) instead "
        "of a seeded mix by share",
    )
    accepts: dict[str, list[str]] = Field(
        default_factory=dict,
        description="machine (station name) -> the products it takes; default every product",
    )
    kinematics: KinematicsConfig | None = Field(
        default=None,
        description="drives accelerate and brake (trapezoidal profile); default segment times",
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

    # ---- derived products and motion ------------------------------------------------------
    @property
    def product_names(self) -> list[str]:
        return [p.name for p in self.products] or [DEFAULT_PRODUCT]

    @property
    def product_routes(self) -> list[list[int]]:
        """Each product's work steps (0-based), in the order it visits them."""
        every = list(range(self.steps))
        return [[k - 1 for k in p.route] if p.route else every for p in self.products] or [every]

    @property
    def product_processing_times(self) -> list[list[float]]:
        """Per product, its processing time at each work step (0.0 where its route does not go)."""
        line = self.step_processing_times
        if not self.products:
            return [line]
        out = []
        for p, route in zip(self.products, self.product_routes, strict=True):
            times = [0.0] * self.steps
            given = p.processing_times
            for j, k in enumerate(route):
                if given is None:
                    times[k] = line[k]
                elif isinstance(given, list):
                    times[k] = float(given[j])
                else:
                    times[k] = float(given)
            out.append(times)
        return out

    @property
    def product_shares(self) -> list[float] | None:
        """Shares of the seeded mix (equal unless given); None with a ``product_sequence``."""
        if self.product_sequence is not None:
            return None
        if not self.products or all(p.share is None for p in self.products):
            n = max(1, len(self.products))
            return [1.0 / n] * n
        return [float(p.share or 0.0) for p in self.products]

    @property
    def product_cycle(self) -> list[int] | None:
        """The cyclic release order as product indices, or None (a seeded mix)."""
        if self.product_sequence is None:
            return None
        index = {name: j for j, name in enumerate(self.product_names)}
        return [index[name] for name in self.product_sequence]

    @property
    def product_mix(self) -> bool:
        """Whether products are released as a seeded mix: several, and no product_sequence."""
        return len(self.products) > 1 and self.product_sequence is None

    @property
    def seeded(self) -> bool:
        """Whether an episode draws anything from its seed: stochastic arrivals or processing,
        failures, or a seeded product mix. If not, every seed gives the same episode."""
        return (
            isinstance(self.arrival_interval, tuple)
            or self.processing_spread > 0
            or self.failures.enabled
            or self.product_mix
        )

    @property
    def product_accepts(self) -> list[list[bool]]:
        """``[p][s]``: whether station s takes product p (the conveyors take every product)."""
        names = self.station_names
        products = self.product_names
        out = [[True] * len(names) for _ in products]
        for station, allowed in self.accepts.items():
            s = names.index(station)
            for j, name in enumerate(products):
                out[j][s] = name in allowed
        return out

    @property
    def positions_m(self) -> list[float] | None:
        """Station positions in metres under the motion model; None without kinematics."""
        kin = self.kinematics
        if kin is None:
            return None
        if kin.positions is not None:
            return [float(x) for x in kin.positions]
        out = [0.0]
        for t in self.segment_times:
            out.append(out[-1] + t * kin.max_speed)
        return out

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
        if self.kinematics is not None:
            self._check_kinematics()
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

    def _check_kinematics(self) -> None:
        kin = self.kinematics
        assert kin is not None
        names = self.station_names
        if kin.positions is not None:
            if self.travel_times is not None:
                raise ValueError(
                    "kinematics.positions: give station positions or travel_times, not both "
                    "(without positions they are the travel times at max_speed)"
                )
            if len(kin.positions) != len(names):
                raise ValueError(
                    f"kinematics.positions: {len(kin.positions)} positions given, the line has "
                    f"{len(names)} stations"
                )
        x = self.positions_m
        assert x is not None
        for s in range(1, len(x)):
            if not x[s] > x[s - 1]:
                raise ValueError(
                    f"kinematics.positions: {names[s]} at {x[s]:g} m is not right of "
                    f"{names[s - 1]} at {x[s - 1]:g} m (positions must increase)"
                )
            if kin.drive_time(x[s] - x[s - 1]) < MIN_ACTION_SECONDS:
                raise ValueError(
                    f"kinematics: the drive {names[s - 1]} -> {names[s]} takes less than "
                    f"{MIN_ACTION_SECONDS:g} s"
                )

    @model_validator(mode="after")
    def _check_products(self) -> LineConfig:
        """Products, their release and the machines' dedication; errors name the field."""
        products = self.products
        if not products:
            for name, given in (("product_sequence", self.product_sequence is not None),
                                ("accepts", bool(self.accepts))):  # fmt: skip
                if given:
                    raise ValueError(f"{name}: needs line.products (the product types)")
            return self
        names = [p.name for p in products]
        for j, name in enumerate(names):
            if name in names[:j]:
                raise ValueError(f"products.{j}.name: duplicate product name {name!r}")
        K = self.steps
        for j, p in enumerate(products):
            route = p.route or list(range(1, K + 1))
            for k in route:
                if k > K:
                    raise ValueError(
                        f"products.{j}.route: unknown step {k} (the line has steps 1-{K})"
                    )
            for a, b in pairwise(route):
                if b <= a:
                    raise ValueError(
                        f"products.{j}.route: steps must increase along the line, got {route} "
                        "(a product may skip steps, not go back)"
                    )
            if isinstance(p.processing_times, list) and len(p.processing_times) != len(route):
                raise ValueError(
                    f"products.{j}.processing_times: {len(p.processing_times)} entries for a "
                    f"route of {len(route)} steps"
                )
        spread = self.processing_spread
        for j, times in enumerate(self.product_processing_times):
            if spread > 0 and any(0.0 < t <= spread for t in times):
                raise ValueError(
                    f"products.{j}.processing_times: processing_spread must be smaller than "
                    "every processing time"
                )
        if self.product_sequence is not None:
            for j, p in enumerate(products):
                if p.share is not None:
                    raise ValueError(
                        f"products.{j}.share: give shares or a product_sequence, not both"
                    )
            for name in self.product_sequence:
                if name not in names:
                    raise ValueError(
                        f"product_sequence: unknown product {name!r} (products: {', '.join(names)})"
                    )
            for name in names:
                if name not in self.product_sequence:
                    raise ValueError(f"product_sequence: product {name} never comes")
        else:
            given = [p.share is not None for p in products]
            if any(given) and not all(given):
                j = given.index(False)
                raise ValueError(
                    f"products.{j}.share: give every product's share, or none (equal shares)"
                )
            if all(given):
                total = sum(float(p.share or 0.0) for p in products)
                if abs(total - 1.0) > 1e-6:
                    raise ValueError(f"products: shares sum to {total:g}, they must sum to 1")
        stations = self.station_names
        steps = self.station_steps
        for station, allowed in self.accepts.items():
            if station not in stations:
                raise ValueError(f"accepts: unknown station {station!r}")
            if steps[stations.index(station)] < 0:
                raise ValueError(f"accepts: {station} is a conveyor, not a machine")
            for name in allowed:
                if name not in names:
                    raise ValueError(
                        f"accepts.{station}: unknown product {name!r} (products: {', '.join(names)})"
                    )
        accepts = self.product_accepts
        areas = self.areas
        last = len(stations) - 1
        for j, (p, route) in enumerate(zip(products, self.product_routes, strict=True)):
            layers = [[0]]
            for k in route:
                takers = [s for s in range(len(steps)) if steps[s] == k and accepts[j][s]]
                if not takers:
                    raise ValueError(
                        f"accepts: no machine of step {k + 1} accepts {p.name}, whose route "
                        "visits it"
                    )
                layers.append(takers)
            layers.append([last])
            for here, there in pairwise(layers):
                if not any(
                    lo <= a <= hi and lo <= b <= hi for lo, hi in areas for a in here for b in there
                ):
                    raise ValueError(
                        f"products.{j}.route: no loader can carry {p.name} from "
                        f"{_stage_name(stations, steps, here[0])} to "
                        f"{_stage_name(stations, steps, there[0])} (no work area holds a station "
                        "of both that takes it)"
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


def _stage_name(stations: list[str], steps: list[int], s: int) -> str:
    """``Conveyor_In``, ``step 2``, ``Conveyor_Out``: where a product is on its route."""
    return f"step {steps[s] + 1}" if steps[s] >= 0 else stations[s]
