"""What the layers above need of a line simulator: the :class:`LineBackend` protocol.

The views, rules, observations, rewards and controllers see a line only through this protocol
and the domain types beside it, so a second backend (an external digital twin, say) can stand
in for the built-in event loop (:class:`~gantry_sb3.sim.line.Line`) without mimicking its
internals. A backend serves one episode at a time:

* ``reset(seed)`` starts an episode; every loader then requests a decision at time 0;
* ``next_request(until)`` advances to the next request and returns the requesting loader, or
  -1 when no request comes before ``until`` (the horizon);
* ``apply(loader, action)`` starts the requesting loader's action (a global action id);
* ``completion[loader]`` reports what the loader's previous action achieved, at its request;
* ``stats()`` summarises the episode so far.

Action ids are global: ``0 .. n-1`` drive to that station, ``n`` load, ``n+1`` unload, ``n+2``
wait (:class:`ActionSpace`). The read API is the state a loader's controller may look at.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple, Protocol

import numpy as np

from gantry_sb3.config.line import LineConfig


class Kind(IntEnum):
    """What a loader is doing. ``IDLE`` only while it is requesting a decision."""

    IDLE = -1
    DRIVE = 0
    LOAD = 1
    UNLOAD = 2
    WAIT = 3


class MachineState(IntEnum):
    EMPTY = 0
    PROCESSING = 1
    FINISHED = 2
    FAILED = 3


class RewardType(IntEnum):
    """What a completed action achieved; numbers are the reward calculator's business."""

    NONE = 0
    LOAD = 1  # correct load (Conveyor_In or a finished machine)
    UNLOAD = 2  # correct unload into a machine of the workpiece's next step (see ``step``)
    DELIVER = 3  # finished workpiece unloaded at Conveyor_Out
    WAIT_BLOCKING = 4  # waited while a neighbour was blocked by this loader
    INVALID = 5  # a no-op: the action was not possible in its state


@dataclass(frozen=True)
class ActionSpace:
    """Global action ids of a line with ``n_stations`` stations.

    The ids are plain attributes, not properties: controllers read them on every decision.
    """

    n_stations: int
    load: int = field(init=False)
    unload: int = field(init=False)
    wait: int = field(init=False)
    n: int = field(init=False)  # number of actions

    def __post_init__(self) -> None:
        n = self.n_stations
        for name, value in (("load", n), ("unload", n + 1), ("wait", n + 2), ("n", n + 3)):
            object.__setattr__(self, name, value)  # frozen: set once, here

    def kind(self, action: int) -> Kind:
        if 0 <= action < self.n_stations:
            return Kind.DRIVE
        return Kind(action - self.n_stations + 1)


class Completion(NamedTuple):
    """Report of a loader's completed action, handed over with its next request.

    ``action_seconds`` is how long the action itself ran; ``step_seconds`` the time between the
    loader's previous request and this one, the length of its decision step (the two differ
    only at the first request of an episode). Immutable; a NamedTuple because one is built on
    every request, and a frozen dataclass costs several times as much to build.
    """

    action: int  # global id, -1 before the first action of an episode
    kind: Kind
    action_seconds: float
    blocked: bool  # the loader was blocked at some point during the action
    reward_type: RewardType
    step: int  # work step (0-based) of a correct unload, else -1
    step_seconds: float
    valid: bool


FIRST_REQUEST = Completion(-1, Kind.IDLE, 0.0, False, RewardType.NONE, -1, 0.0, True)


def index_of(value: object, size: int, what: str) -> int:
    """``value`` as an index in ``0 .. size-1``, or ValueError/TypeError naming it.

    Takes Python and numpy integers and 0-d or one-element integer arrays (what SB3 hands an
    environment); a bool, a float or a negative number is refused, never rounded or wrapped.
    """
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{what} must be an integer, got the bool {value!r}")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iu":
            raise TypeError(f"{what} must be an integer, got an array of {value.dtype}: {value!r}")
        if value.size != 1:
            raise ValueError(f"{what} must be one integer, got an array of shape {value.shape}")
        value = value.reshape(()).item()
    elif isinstance(value, (int, np.integer)):
        value = int(value)
    else:
        raise TypeError(f"{what} must be an integer, got {type(value).__name__} {value!r}")
    if not 0 <= value < size:
        raise ValueError(f"{what} {value} out of range 0..{size - 1}")
    return value


@dataclass
class LineStats:
    """Statistics of one episode."""

    sim_time: float
    arrived: int
    finished: int
    destroyed: int
    queued: int
    in_machines: int
    in_grippers: int
    actions: list[dict[str, int]]  # per loader, count by kind
    invalid: list[int]
    blocked_time: list[float]
    deliveries: list[float] = field(default_factory=list)
    # Per product (in the order of ``LineLayout.product_names``): one entry (the totals) on a
    # line without products, empty from a backend that does not count them. A breakdown of the
    # totals, so left out of ``==`` (a summary rebuilt from a trace, which has no products,
    # equals the line's own).
    arrived_by_product: list[int] = field(default_factory=list, compare=False)
    finished_by_product: list[int] = field(default_factory=list, compare=False)
    destroyed_by_product: list[int] = field(default_factory=list, compare=False)

    @property
    def throughput_per_hour(self) -> float:
        return self.finished * 3600.0 / self.sim_time if self.sim_time > 0 else 0.0

    @property
    def throughput_per_hour_by_product(self) -> list[float]:
        scale = 3600.0 / self.sim_time if self.sim_time > 0 else 0.0
        return [f * scale for f in self.finished_by_product]

    @property
    def actions_per_hour(self) -> list[float]:
        scale = 3600.0 / self.sim_time if self.sim_time > 0 else 0.0
        return [sum(a.values()) * scale for a in self.actions]


class LineLayout:
    """The fixed shape of a line: stations, work steps, work areas, travel times, actions.

    Stations are ``0 .. n-1`` along the track: 0 is Conveyor_In, ``n-1`` Conveyor_Out, the ones
    between are machines of the work steps. Derived once from a :class:`LineConfig`.
    """

    def __init__(self, config: LineConfig) -> None:
        self.config = config
        self.station_names: list[str] = config.station_names
        self.n_stations = n = len(self.station_names)
        self.station_step: list[int] = config.station_steps  # -1 for the conveyors
        self.n_steps: int = config.steps
        self.step_stations: list[list[int]] = [
            [s for s in range(n) if self.station_step[s] == k] for k in range(config.steps)
        ]
        self.areas: list[tuple[int, int]] = config.areas  # first and last station, inclusive
        self.n_loaders = len(self.areas)
        self.start_stations: list[int] = config.start_stations
        self.actions = ActionSpace(n)
        self.failures = config.failures.enabled  # machines can fail
        # Travel time from Conveyor_In to each station: a drive takes the difference.
        self.position: list[float] = [0.0]
        for t in config.segment_times:
            self.position.append(self.position[-1] + t)
        # Products: routes and dedicated machines. A line without ``products`` has one product
        # that visits every step and every machine takes; the layers above use the product
        # tables only where ``has_products``, so a backend without products needs none of it.
        self.has_products: bool = bool(config.products)
        self.product_names: list[str] = config.product_names
        self.n_products = len(self.product_names)
        self.routes: list[list[int]] = config.product_routes  # work steps, 0-based, in order
        # next_step[p][k + 1]: the step product p visits after step k (k = -1: Conveyor_In);
        # ``n_steps`` once its route is done, -1 where step k is not on its route.
        self.next_step: list[list[int]] = []
        for route in self.routes:
            row = [-1] * (self.n_steps + 1)
            for k, nxt in zip([-1, *route], [*route, self.n_steps], strict=True):
                row[k + 1] = nxt
            self.next_step.append(row)
        self.accepts: list[list[bool]] = config.product_accepts  # [p][station]
        # Motion: station positions in metres and the velocity profile, or segment times.
        self.kinematics = config.kinematics
        self.positions_m: list[float] | None = config.positions_m
        # Rest-to-rest drive time between any two stations; the segment model's differences
        # are the same floats as ``abs(position[b] - position[a])``.
        self.travel: list[list[float]] = [[self._drive(a, b) for b in range(n)] for a in range(n)]
        self._legs: list[list[list[float] | None]] = [[None] * n for _ in range(n)]

    def _drive(self, a: int, b: int) -> float:
        if self.kinematics is None:
            return abs(self.position[b] - self.position[a])
        x = self.positions_m
        assert x is not None
        return self.kinematics.drive_time(abs(x[b] - x[a]))

    def travel_time(self, a: int, b: int) -> float:
        """Driving time between stations a and b (from rest to rest), without the drive overhead."""
        return self.travel[a][b]

    def leg(self, a: int, b: int) -> list[float]:
        """When a drive from rest at a to rest at b passes each station, in seconds after it
        departs (``leg(a, b)[b]`` is its length); entries of stations outside a..b unused.

        Segment times: the travel time to the station. Kinematics: the time along the drive's
        velocity profile, so a loader that stops on the way starts a new profile there.
        Computed once per pair, on first use.
        """
        leg = self._legs[a][b]
        if leg is None:
            if self.kinematics is None:
                base = self.position[a]
                leg = [abs(x - base) for x in self.position]
            else:
                x = self.positions_m
                assert x is not None
                dist = abs(x[b] - x[a])
                leg = [self.kinematics.passing_time(dist, min(abs(xs - x[a]), dist)) for xs in x]
            self._legs[a][b] = leg
        return leg


class LayoutParts:
    """A backend's own copies of the layout parts :class:`LineBackend` lists, read on every
    decision (an attribute of the backend is faster to reach than one of its layout)."""

    def _take_layout(self, layout: LineLayout) -> None:
        self.layout = layout
        self.station_names: list[str] = layout.station_names
        self.n_stations: int = layout.n_stations
        self.station_step: list[int] = layout.station_step
        self.n_steps: int = layout.n_steps
        self.step_stations: list[list[int]] = layout.step_stations
        self.areas: list[tuple[int, int]] = layout.areas
        self.n_loaders: int = layout.n_loaders
        self.actions: ActionSpace = layout.actions


class LineBackend(Protocol):
    """A line simulator serving one episode at a time (see the module docstring).

    Sequences are indexed by station (``machine``, ``ready_since``, ``expected_finish``) or by
    loader (``completion``); read them, never write them.
    """

    layout: LineLayout
    # the layout's most used parts, read on every decision
    n_loaders: int
    n_stations: int
    n_steps: int
    station_names: list[str]
    station_step: list[int]
    step_stations: list[list[int]]
    areas: list[tuple[int, int]]
    actions: ActionSpace

    # ---- episode
    def reset(self, seed: int | None = None) -> None: ...
    def next_request(self, until: float) -> int: ...
    def apply(self, loader: int, action: int) -> None: ...
    def stats(self) -> LineStats: ...
    def pending_completion(self, i: int) -> Completion | None:
        """At the horizon: loader i's action that completed exactly there (its request unserved)."""
        ...

    # ---- read API
    @property
    def time(self) -> float: ...
    @property
    def finished(self) -> int: ...
    @property
    def machine(self) -> Sequence[int]:
        """:class:`MachineState` per station (EMPTY for the conveyors)."""
        ...

    @property
    def ci_count(self) -> int:
        """Workpieces queued at Conveyor_In."""
        ...

    @property
    def ready_since(self) -> Sequence[float]:
        """Since when a station's workpiece waits for pick-up (Conveyor_In: its queue head)."""
        ...

    @property
    def expected_finish(self) -> Sequence[float]:
        """Planned end of a processing machine's work (failures aside)."""
        ...

    @property
    def completion(self) -> Sequence[Completion]: ...

    def loader_pos(self, i: int) -> int:
        """Station loader i stands at, or departed from in its current drive."""
        ...

    def loader_kind(self, i: int) -> int: ...
    def loader_target(self, i: int) -> int: ...
    def loader_blocked(self, i: int) -> bool: ...
    def blocked_by(self, i: int) -> int:
        """The neighbour loader i is blocked by, or -1."""
        ...

    def is_blocking(self, i: int) -> bool:
        """Whether a neighbour of loader i is blocked by it."""
        ...

    def gripper(self, i: int) -> int:
        """Next work step of the held workpiece on its product's route; ``n_steps`` = its route
        is done (for Conveyor_Out); -1 empty."""
        ...

    def product(self, station: int) -> int:
        """Product (index into ``layout.product_names``) of the workpiece at a station
        (Conveyor_In: the head of its queue), -1 where there is none.

        Read only on lines with products (``layout.has_products``). This default, for a backend
        without products (it subclasses the protocol), says 0: the one product.
        """
        return 0

    def gripper_product(self, i: int) -> int:
        """Product of the workpiece in loader i's gripper, -1 if empty (see :meth:`product`)."""
        return 0

    def occupied(self, i: int) -> tuple[int, int]:
        """Stations loader i occupies or will pass until its current motion stops."""
        ...

    def action_end(self, i: int) -> float:
        """Planned end of loader i's current action if nothing intervenes (a wait: its timeout;
        a drive: arrival at its target through the stop it has planned, a blocked one as if its
        way cleared now); ``time`` if it has none.

        Read only by the ``anticipating`` observation. This default, for a backend that cannot
        plan (it subclasses the protocol), says "ending now": the feature then reads 0.
        """
        return self.time

    def travel_time(self, a: int, b: int) -> float: ...
    def is_valid(self, i: int, action: int) -> bool:
        """Whether ``action`` would do what it says for loader i now (else it is a no-op)."""
        ...


class Controller(Protocol):
    """Decides for a requesting loader. ``reset`` is called at the start of every episode."""

    def reset(self, line: LineBackend) -> None: ...

    def decide(self, line: LineBackend, loader: int) -> int: ...
