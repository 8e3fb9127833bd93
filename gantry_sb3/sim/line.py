"""Continuous-time, event-driven simulator of a gantry-loader production line.

:class:`Line` is the built-in :class:`~gantry_sb3.sim.backend.LineBackend`; the layers above
build it through :func:`~gantry_sb3.sim.factory.make_line` and read it only through that
protocol. The line is a straight track of stations ``0 .. n-1`` (its
:class:`~gantry_sb3.sim.backend.LineLayout`): 0 is Conveyor_In, ``n-1`` is Conveyor_Out, the
ones between are machines grouped into work steps. Loaders (I-loaders, one gripper) drive on the
track, load and unload workpieces and wait. Each loader asks for its next action when its
current one completes (a *request*); requests are asynchronous.

Actions are global integers: ``0 .. n-1`` drive to that station, ``n`` load, ``n+1`` unload,
``n+2`` wait (see :class:`~gantry_sb3.sim.backend.ActionSpace`).

Track safety (never co-located, never passing):
  Every loader *occupies* the stations it stands at or is entering: a standing loader its
  station; a moving loader the station it is entering and every station up to where its motion
  stops. A drive is planned only up to the station before the neighbour's; arriving there, the
  loader re-plans (the neighbour may have moved on) or stops in front and is *blocked* until the
  way is free. These station ranges are disjoint at all times, so loaders never share a station.
Deadlock rule:
  Two loaders blocked by each other (driving towards each other) would wait forever. The loader
  that becomes blocked second ends its drive where it is and requests a new decision; the first
  one stays blocked until the way clears. A drive that cannot move at all takes ``idle_time``.
Waits:
  A wait ends at the first passive change of the observable state (a machine finishes, fails or
  is repaired, Conveyor_In becomes available, another loader starts an action or is blocked or
  released) strictly after the wait began, or at ``wait_timeout``. In ``wait_wakes_on='area'``
  mode only changes inside the own work area count. Since every action so takes positive
  simulated time, an episode always reaches its end.
Products (``line.products``):
  Conveyor_In releases each arrival as one product, by a seeded mix of the shares (a random
  stream of its own) or in the fixed cyclic order. A loaded workpiece's next step (``gripper``)
  follows its product's route; an unload is valid only into an empty machine of that step that
  accepts the product (``line.accepts``). Without products every workpiece is the one product
  that visits every step, as in the study.
Motion:
  A drive from rest to rest over stations a..b takes the sum of the segment times, or under
  ``line.kinematics`` the time of its velocity profile (:meth:`LineLayout.leg`), and passes the
  stations between at the profile's times. A drive planned up to a neighbour ends at rest there:
  going on starts a new profile, so a drive that stops on the way pays the stop.
Requests at one instant:
  All events at time t are processed before any request at t is served; requests are then served
  left to right, each decision applied before the next request is issued.
The horizon:
  ``next_request(until)`` processes every event up to and including ``until`` but serves only
  requests strictly before it: the episode ends on a request that falls exactly on ``until``
  (no decision of length 0 after it). What such a loader's last action achieved is still
  reported, by :meth:`Line.pending_completion`, so the final transition keeps its reward.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import (
    FIRST_REQUEST,
    Completion,
    Controller,
    Kind,
    LayoutParts,
    LineLayout,
    LineStats,
    MachineState,
    RewardType,
    index_of,
)
from gantry_sb3.sim.episode import run_episode

if TYPE_CHECKING:
    from gantry_sb3.sim.trace import LineTracer

# Module-level aliases of the enum members: a global lookup is cheaper than an enum attribute.
EMPTY, PROCESSING, FINISHED, FAILED = MachineState
IDLE, DRIVE, LOAD, UNLOAD, WAIT = Kind
NO_REWARD, LOADED, UNLOADED, DELIVERED, WAITED_BLOCKING, INVALID = RewardType

_KIND_NAMES = tuple(kind.name.lower() for kind in (DRIVE, LOAD, UNLOAD, WAIT))  # stats() keys

_heappush = heapq.heappush
_heappop = heapq.heappop
_tuple_new = tuple.__new__  # builds a Completion without its Python-level __new__ (per request)


# Set in __init__ and never changed: a clone shares them.
_LAYOUT_ATTRIBUTES = frozenset(
    ("config", "layout", "station_names", "station_step", "step_stations", "_position", "areas",
     "actions", "_proc_time", "_travel", "_legs", "_next_step", "_accepts", "_proc_by_product",
     "_cycle", "_share_cum")
)  # fmt: skip


class _Loader:
    __slots__ = (
        "action",
        "area_hi",
        "area_lo",
        "blocked",
        "blocked_by",
        "blocked_since",
        "blocked_total",
        "blocking_wait",
        "dir",
        "grip_wp",
        "gripper",
        "index",
        "kind",
        "last_request",
        "leg",
        "moving",
        "pending",
        "pos",
        "product",
        "rstep",
        "rtype",
        "stop",
        "t_dep",
        "t_start",
        "target",
        "token",
        "valid",
        "was_blocked",
    )  # fmt: skip

    def copy(self) -> _Loader:
        new = object.__new__(_Loader)
        for name in _Loader.__slots__:
            setattr(new, name, getattr(self, name))
        return new

    def __init__(self, index: int, pos: int, area: tuple[int, int]) -> None:
        self.index = index
        self.area_lo, self.area_hi = area
        self.pos = pos  # station it stands at, or departed from in the current motion
        self.kind: Kind = IDLE
        self.action = -1
        self.target = pos
        self.t_start = 0.0
        self.moving = False
        self.t_dep = 0.0  # departure time from ``pos`` of the current motion
        self.stop = pos  # where the current motion ends (target or in front of a neighbour)
        self.dir = 0
        self.blocked = False
        self.blocked_by = -1
        self.blocked_since = 0.0
        self.blocked_total = 0.0
        self.was_blocked = False
        self.blocking_wait = False
        self.gripper = -1  # next work step of the held workpiece (steps = finished), -1 empty
        self.grip_wp = -1
        self.product = -1  # product of the held workpiece (kept on lines with products only)
        self.leg: list[float] = []  # passing times of the current motion (LineLayout.leg)
        self.token = 0  # bumped on every new action so stale events are ignored
        self.pending = False  # its action is complete, its request not served yet
        self.last_request = 0.0
        self.rtype: RewardType = NO_REWARD
        self.rstep = -1
        self.valid = True

    def report(self, now: float) -> Completion:
        """What the loader's completed action achieved, as handed over with its request."""
        return _tuple_new(Completion, (
            self.action, self.kind, now - self.t_start, self.was_blocked, self.rtype, self.rstep,
            now - self.last_request, self.valid,
        ))  # fmt: skip


# An event on the heap: (time, sequence number, handler, a, b). The handler is a plain function
# of the line, not a bound method, so the heap refers to no particular line (a copy of the state
# acts on the copy); the sequence number keeps same-time events in the order they were scheduled
# and is never equal, so tuples never compare handlers.
_Event = tuple[float, int, Callable[["Line", int, int], None], int, int]


class Line(LayoutParts):
    """The built-in event loop behind :class:`~gantry_sb3.sim.backend.LineBackend`.

    See the module docstring for the rules. The read API (``time``, ``finished``, ``machine``,
    ``ci_count``, ``ready_since``, ``expected_finish``, ``completion``, ``loader_*``, ``gripper``,
    ``occupied``, ``travel_time``, ``is_valid``, ...) is the protocol's; read it, never write it.
    """

    def __init__(self, config: LineConfig | None = None, seed: int | None = None) -> None:
        self.config = config if config is not None else LineConfig()
        self._take_layout(layout := LineLayout(self.config))
        self._position = layout.position  # the layout's own list, read by the motion code
        self._travel = layout.travel
        self._leg = layout.leg
        self._legs = layout._legs  # its cache: a known leg without the call
        self._proc_time = [
            self.config.step_processing_times[k] if k >= 0 else 0.0 for k in self.station_step
        ]
        # Products: only a line with ``products`` keeps them (the rest of the code tests this).
        cfg = self.config
        self._products = layout.has_products
        self._next_step = layout.next_step
        self._accepts = layout.accepts
        self._proc_by_product = [
            [times[k] if k >= 0 else 0.0 for k in self.station_step]
            for times in cfg.product_processing_times
        ]
        self._cycle = cfg.product_cycle
        shares = cfg.product_shares or [1.0]
        self._share_cum = [sum(shares[: j + 1]) for j in range(len(shares) - 1)]
        self._mixed = cfg.product_mix
        self._seed = seed
        # An observer of the episode's events (gantry_sb3.sim.trace); None costs one test per hook.
        self.trace: LineTracer | None = None
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Start a fresh episode: empty machines, empty grippers, loaders at their start."""
        if seed is None:
            seed = self._seed
        else:
            self._seed = seed
        self._seed_streams(seed)
        cfg = self.config
        n = self.n_stations
        self.time = 0.0
        self._heap: list[_Event] = []
        self._seq = 0
        self.machine: list[MachineState] = [EMPTY] * n
        self._machine_wp = [-1] * n
        self._machine_product = [-1] * n  # lines with products only
        self._machine_token = [0] * n
        # Since when a station's workpiece waits for pick-up (Conveyor_In: its queue head).
        self.ready_since: list[float] = [0.0] * n
        self.expected_finish: list[float] = [0.0] * n  # planned end of processing
        self._ttf = [math.inf] * n  # remaining processing time until the next failure
        if cfg.failures.enabled:
            for s in range(1, n - 1):
                self._ttf[s] = self._rng_fail.exponential(cfg.failures.mtbf)
        self._ci: deque[int] = deque()
        self._ci_products: deque[int] = deque()  # lines with products only
        self.ci_count = 0
        self._arrival_paused = False
        self._next_wp = 0
        self.arrived = self.finished = self.destroyed = 0
        n_products = self.layout.n_products
        self.arrived_by_product = [0] * n_products  # counted on lines with products only
        self.finished_by_product = [0] * n_products
        self.destroyed_by_product = [0] * n_products
        self.deliveries: list[float] = []
        self._loaders = [
            _Loader(i, s, a)
            for i, (s, a) in enumerate(zip(self.layout.start_stations, self.areas, strict=True))
        ]
        self.completion: list[Completion] = [FIRST_REQUEST] * self.n_loaders
        self._counts = [[0] * len(_KIND_NAMES) for _ in range(self.n_loaders)]  # by Kind
        self._invalid = [0] * self.n_loaders
        for ld in self._loaders:
            ld.pending = True
        self._n_pending = self.n_loaders  # loaders with an unserved request
        self._n_waiting = 0  # loaders in a wait that has not ended
        self._n_blocked = 0  # loaders blocked by a neighbour
        self._push(0.0, Line._on_arrival, 0, 0)

    def _seed_streams(self, seed: int | None) -> None:
        # Separate streams, so that one source's randomness does not shift another's when the
        # decisions differ (common random numbers across controllers).
        root = np.random.SeedSequence(seed)
        arr, proc, fail = root.spawn(3)
        self._rng_arrival = np.random.default_rng(arr)
        self._rng_proc = np.random.default_rng(proc)
        self._rng_fail = np.random.default_rng(fail)
        # The product mix: spawned after the others, so lines without one keep their streams.
        self._rng_product = np.random.default_rng(root.spawn(1)[0]) if self._mixed else None

    def clone(self, seed: int | None = None) -> Line:
        """An independent copy of the whole state, for looking ahead without touching this line.

        ``seed`` None copies the random streams too: the copy has exactly this line's future.
        With a seed the streams are drawn afresh from it: a sampled future, which cannot peek at
        the real one (what is already drawn, such as a running machine's end, stays).
        """
        new = object.__new__(Line)
        state = new.__dict__
        shared = _LAYOUT_ATTRIBUTES
        for name, value in self.__dict__.items():
            if name in shared:
                pass
            elif isinstance(value, list):
                first = value[0] if value else None
                if isinstance(first, list):
                    value = [list(v) for v in value]
                elif isinstance(first, _Loader):
                    value = [ld.copy() for ld in value]
                else:
                    value = list(value)
            elif isinstance(value, deque):
                value = deque(value)
            elif isinstance(value, np.random.Generator):
                bits = type(value.bit_generator)()
                bits.state = value.bit_generator.state  # 4x cheaper than deepcopy
                value = np.random.Generator(bits)
            state[name] = value
        new.trace = None  # a look-ahead fork is not the episode: its events stay out of the trace
        if seed is not None:
            new._seed_streams(seed)
        return new

    def next_request(self, until: float = math.inf) -> int:
        """Advance to the next request before ``until`` and return the requesting loader.

        -1 at the horizon: the line then stands at ``until`` with every event up to ``until``
        processed. A request that falls exactly on ``until`` is not served (see the module
        docstring); :meth:`pending_completion` reports that loader's completed action, and a
        later call with a larger ``until`` serves the request first.
        The returned loader must get its decision through :meth:`apply` before the next call.
        """
        heap = self._heap
        process = self._process
        while True:
            if self._n_pending:
                # Same-instant events first, so every request at t sees the whole state at t.
                now = self.time
                while heap and heap[0][0] <= now:
                    process(_heappop(heap))
                if now >= until:
                    return -1
                for ld in self._loaders:  # left to right
                    if ld.pending:
                        break
                ld.pending = False
                self._n_pending -= 1
                i = ld.index
                if ld.action >= 0:
                    self.completion[i] = ld.report(now)
                ld.kind = IDLE
                ld.last_request = now
                return i
            if not heap or heap[0][0] > until:
                if until < math.inf and until > self.time:
                    self.time = until
                return -1
            ev = _heappop(heap)
            self.time = ev[0]
            process(ev)

    def pending_completion(self, i: int) -> Completion | None:
        """Loader i's completed action whose request has not been served yet, else None.

        At the horizon (:meth:`next_request` returned -1) these are the loaders whose requests
        fell exactly on ``until``: the actions they completed there keep their rewards.
        """
        ld = self._loaders[index_of(i, self.n_loaders, "loader")]
        if not ld.pending or ld.action < 0:
            return None
        return ld.report(self.time)

    def apply(self, i: int, action: int) -> None:
        """Start ``action`` (a global id) for the requesting loader i.

        Both must be integers (numpy integers too) in range; anything else raises ValueError
        or TypeError naming the value, before the line changes.
        """
        n = self.n_stations
        # Cheap checks first (the hot path); the slow path converts numpy integers or raises.
        if type(i) is not int or not 0 <= i < self.n_loaders:
            i = index_of(i, self.n_loaders, "loader")
        if type(action) is not int or not 0 <= action < n + 3:
            action = index_of(action, n + 3, "action")
        ld = self._loaders[i]
        if ld.kind != IDLE or ld.pending:
            raise RuntimeError(f"loader {i} has no open request")
        now = self.time
        cfg = self.config
        valid = self.is_valid(i, action)
        if self.trace is not None:
            self.trace.start(now, i, action, ld.pos, valid)
        ld.action = action
        ld.t_start = now
        ld.valid = valid
        ld.was_blocked = False
        ld.rtype = NO_REWARD if valid else INVALID
        ld.rstep = -1
        ld.token += 1
        if action < n:
            ld.kind = DRIVE
            if valid:
                ld.target = action
                self._start_motion(ld, now, cfg.drive_overhead)
            else:
                self._invalid[i] += 1
                drive = cfg.drive_overhead + self.travel_time(ld.pos, action)
                self._push(now + max(drive, cfg.idle_time), Line._on_done, i, ld.token)
        elif action == n + 2:
            ld.kind = WAIT
            self._n_waiting += 1
            ld.blocking_wait = self.is_blocking(i)
            self._push(now + cfg.wait_timeout, Line._on_done, i, ld.token)
        else:
            is_load = action == n
            ld.kind = LOAD if is_load else UNLOAD
            if not valid:
                self._invalid[i] += 1
            seconds = cfg.load_time if is_load else cfg.unload_time
            self._push(now + seconds, Line._on_done, i, ld.token)
        self._counts[i][ld.kind] += 1
        if self._n_waiting or self._n_blocked:  # else no one to tell
            self._loader_changed(i)

    def run(self, controller: Controller, until: float) -> LineStats:
        """Run the current episode to ``until`` seconds with one controller for every loader.

        The same as :func:`~gantry_sb3.sim.episode.run_episode`; requests at ``until`` itself
        are not served (the episode ends on them).
        """
        return run_episode(self, controller, until)

    def stats(self) -> LineStats:
        now = self.time
        blocked = [
            ld.blocked_total + (now - ld.blocked_since if ld.blocked else 0.0)
            for ld in self._loaders
        ]
        if self._products:
            arrived = list(self.arrived_by_product)
            finished = list(self.finished_by_product)
            destroyed = list(self.destroyed_by_product)
        else:
            arrived, finished, destroyed = [self.arrived], [self.finished], [self.destroyed]
        return LineStats(
            sim_time=now,
            arrived=self.arrived,
            finished=self.finished,
            destroyed=self.destroyed,
            queued=self.ci_count,
            in_machines=sum(1 for wp in self._machine_wp if wp >= 0),
            in_grippers=sum(1 for ld in self._loaders if ld.gripper >= 0),
            actions=[dict(zip(_KIND_NAMES, c, strict=True)) for c in self._counts],
            invalid=list(self._invalid),
            blocked_time=blocked,
            deliveries=list(self.deliveries),
            arrived_by_product=arrived,
            finished_by_product=finished,
            destroyed_by_product=destroyed,
        )

    # ------------------------------------------------------------------ read access
    def loader_pos(self, i: int) -> int:
        return self._loaders[i].pos

    def loader_kind(self, i: int) -> Kind:
        return self._loaders[i].kind

    def loader_target(self, i: int) -> int:
        return self._loaders[i].target

    def loader_blocked(self, i: int) -> bool:
        return self._loaders[i].blocked

    def blocked_by(self, i: int) -> int:
        """The neighbour loader i is blocked by, or -1."""
        return self._loaders[i].blocked_by

    def gripper(self, i: int) -> int:
        """Next work step of the workpiece in loader i's gripper on its product's route;
        ``n_steps`` = its route is done; -1 empty."""
        return self._loaders[i].gripper

    def product(self, station: int) -> int:
        """Product of the workpiece at a station (Conveyor_In: its queue's head), -1 if none."""
        if self._products:
            if station == 0:
                return self._ci_products[0] if self._ci_products else -1
            return self._machine_product[station]
        if station == 0:
            return 0 if self.ci_count else -1
        return 0 if self._machine_wp[station] >= 0 else -1

    def gripper_product(self, i: int) -> int:
        """Product of the workpiece in loader i's gripper, -1 if empty."""
        ld = self._loaders[i]
        if self._products:
            return ld.product
        return 0 if ld.gripper >= 0 else -1

    def is_blocking(self, i: int) -> bool:
        """Whether a neighbour of loader i is blocked by it."""
        if not self._n_blocked:
            return False
        for j in (i - 1, i + 1):
            if 0 <= j < self.n_loaders and self._loaders[j].blocked_by == i:
                return True
        return False

    def occupied(self, i: int) -> tuple[int, int]:
        """Stations loader i occupies or will pass until its current motion stops."""
        return self._occupied(self._loaders[i], self.time)

    def action_end(self, i: int) -> float:
        """Planned end of loader i's current action if nothing intervenes; ``time`` if it has
        none (it is requesting, or its action is complete and its request not yet served).

        Load, unload and no-ops end when scheduled; a wait at its timeout (a change may end it
        sooner); a drive when it reaches its target through the stop it has planned (in front of
        a neighbour, which then moves on; with kinematics it starts again from rest there), a
        blocked one after the drive overhead from now (its neighbour may hold it longer).
        """
        ld = self._loaders[i]
        now = self.time
        if ld.pending or ld.kind == IDLE:
            return now
        cfg = self.config
        kind = ld.kind
        if kind == WAIT:
            return ld.t_start + cfg.wait_timeout
        if kind != DRIVE:
            return ld.t_start + (cfg.load_time if kind == LOAD else cfg.unload_time)
        if not ld.valid:  # the same duration apply() scheduled for the no-op
            drive = cfg.drive_overhead + self.travel_time(ld.pos, ld.action)
            return ld.t_start + max(drive, cfg.idle_time)
        if ld.moving:
            travel = self.travel_time
            return ld.t_dep + travel(ld.pos, ld.stop) + travel(ld.stop, ld.target)
        if ld.blocked:
            return now + cfg.drive_overhead + self.travel_time(ld.pos, ld.target)
        return ld.t_start + cfg.idle_time  # deadlock rule: it could not move at all

    def travel_time(self, a: int, b: int) -> float:
        """Driving time between stations a and b (rest to rest), without the drive overhead."""
        return self._travel[a][b]

    def is_valid(self, i: int, action: int) -> bool:
        """Whether ``action`` would do what it says for loader i now (else it is a no-op)."""
        ld = self._loaders[i]
        n = self.n_stations
        if action < n:
            return action != ld.pos and ld.area_lo <= action <= ld.area_hi
        if action == n:  # load
            if ld.gripper >= 0:
                return False
            s = ld.pos
            if s == 0:
                return self.ci_count > 0
            return s < n - 1 and self.machine[s] == FINISHED
        if action == n + 1:  # unload
            g = ld.gripper
            if g < 0:
                return False
            s = ld.pos
            if s == n - 1:
                return g == self.n_steps
            return (
                0 < s < n - 1
                and self.station_step[s] == g
                and self.machine[s] == EMPTY
                and (not self._products or self._accepts[ld.product][s])
            )
        return action == n + 2

    # ------------------------------------------------------------------ events
    def _push(self, t: float, handler: Callable[[Line, int, int], None], a: int, b: int) -> None:
        self._seq += 1
        _heappush(self._heap, (t, self._seq, handler, a, b))

    def _process(self, ev: _Event) -> None:
        ev[2](self, ev[3], ev[4])

    def _on_done(self, i: int, token: int) -> None:
        ld = self._loaders[i]
        if ld.token == token:
            self._finish(ld)

    def _on_stop(self, i: int, token: int) -> None:
        ld = self._loaders[i]
        if ld.token == token:
            self._arrive_at_stop(ld)

    def _on_release(self, i: int, token: int) -> None:
        ld = self._loaders[i]
        if ld.token == token and ld.blocked:
            self._retry(ld)

    def _on_processed(self, s: int, token: int) -> None:
        if self._machine_token[s] == token:
            self.machine[s] = FINISHED
            self.ready_since[s] = self.time
            if self.trace is not None:
                self.trace.machine(self.time, s, FINISHED)
            self._passive(s)

    def _on_failure(self, s: int, token: int) -> None:
        if self._machine_token[s] == token:
            self.machine[s] = FAILED
            if self.trace is not None:
                self.trace.machine(self.time, s, FAILED)
            f = self.config.failures
            repair = self._rng_fail.gamma(f.erlang_k, f.mttr / f.erlang_k)
            self._machine_token[s] += 1
            self._push(self.time + repair, Line._on_repair, s, self._machine_token[s])
            self._passive(s)

    def _on_repair(self, s: int, token: int) -> None:
        if self._machine_token[s] == token:
            # The repaired machine is empty: its workpiece is scrapped, and counted.
            self.machine[s] = EMPTY
            self._machine_wp[s] = -1
            self.destroyed += 1
            if self._products:
                self.destroyed_by_product[self._machine_product[s]] += 1
                self._machine_product[s] = -1
            if self.trace is not None:
                self.trace.machine(self.time, s, EMPTY)
            self._ttf[s] = self._rng_fail.exponential(self.config.failures.mtbf)
            self._passive(s)

    def _on_arrival(self, _a: int = 0, _b: int = 0) -> None:
        if self.ci_count >= self.config.conveyor_in_capacity:
            self._arrival_paused = True  # the source waits until Conveyor_In has room
            return
        if self._products:
            if self._cycle is not None:
                p = self._cycle[self._next_wp % len(self._cycle)]
            elif self._rng_product is not None:
                p = bisect_right(self._share_cum, self._rng_product.random())
            else:
                p = 0
            self._ci_products.append(p)
            self.arrived_by_product[p] += 1
        self._ci.append(self._next_wp)
        self._next_wp += 1
        self.arrived += 1
        self.ci_count += 1
        if self.trace is not None:
            self.trace.arrival(self.time, self._next_wp - 1)
        if self.ci_count == 1:
            self.ready_since[0] = self.time
            self._passive(0)
        iv = self.config.arrival_interval
        dt = iv if not isinstance(iv, tuple) else self._rng_arrival.uniform(iv[0], iv[1])
        self._push(self.time + dt, Line._on_arrival, 0, 0)

    def _finish(self, ld: _Loader) -> None:
        """The loader's action is complete: apply its effect and queue its request."""
        now = self.time
        kind = ld.kind
        if kind == LOAD:
            if ld.valid:
                s = ld.pos
                if s == 0:
                    ld.grip_wp = self._ci.popleft()
                    if self._products:
                        p = ld.product = self._ci_products.popleft()
                        ld.gripper = self._next_step[p][0]
                    else:
                        ld.gripper = 0
                    self.ci_count -= 1
                    self.ready_since[0] = now
                    if self._arrival_paused:
                        self._arrival_paused = False
                        self._on_arrival()
                else:
                    ld.grip_wp = self._machine_wp[s]
                    if self._products:
                        p = ld.product = self._machine_product[s]
                        ld.gripper = self._next_step[p][self.station_step[s] + 1]
                        self._machine_product[s] = -1
                    else:
                        ld.gripper = self.station_step[s] + 1
                    self.machine[s] = EMPTY
                    self._machine_wp[s] = -1
                ld.rtype = LOADED
        elif kind == UNLOAD:
            if ld.valid:
                s = ld.pos
                if s == self.n_stations - 1:
                    self.finished += 1
                    if self._products:
                        self.finished_by_product[ld.product] += 1
                    self.deliveries.append(now)
                    ld.rtype = DELIVERED
                else:
                    self._machine_wp[s] = ld.grip_wp
                    if self._products:
                        self._machine_product[s] = ld.product
                    self._start_processing(s)
                    ld.rtype = UNLOADED
                    ld.rstep = self.station_step[s]
                ld.gripper = -1
                ld.grip_wp = -1
                ld.product = -1  # (only read on lines with products)
        elif kind == WAIT:
            self._n_waiting -= 1
            if ld.blocking_wait or self.is_blocking(ld.index):
                ld.rtype = WAITED_BLOCKING
        elif kind == DRIVE:
            if ld.blocked:
                self._unblock(ld, now)
            ld.moving = False
            ld.dir = 0
            ld.stop = ld.pos
        ld.pending = True
        self._n_pending += 1
        if self.trace is not None:
            self.trace.end(now, ld.index, kind, ld.rtype, ld.pos, ld.grip_wp)

    def _start_processing(self, s: int) -> None:
        cfg = self.config
        if self._products:
            p = self._proc_by_product[self._machine_product[s]][s]
        else:
            p = self._proc_time[s]
        if cfg.processing_spread > 0:
            p = self._rng_proc.uniform(p - cfg.processing_spread, p + cfg.processing_spread)
        self.machine[s] = PROCESSING
        self._machine_token[s] += 1
        tok = self._machine_token[s]
        self.expected_finish[s] = self.time + p
        ttf = self._ttf[s]
        if ttf < p:  # fails after ttf seconds of processing
            self._ttf[s] = math.inf
            self._push(self.time + ttf, Line._on_failure, s, tok)
        else:
            self._ttf[s] = ttf - p
            self._push(self.time + p, Line._on_processed, s, tok)

    # ---- waking waits -------------------------------------------------------------------
    def _passive(self, station: int) -> None:
        """A passive change at ``station``: end the waits it concerns."""
        if not self._n_waiting:
            return
        area_only = self.config.wait_wakes_on == "area"
        now = self.time
        for ld in self._loaders:
            if ld.kind == WAIT and not ld.pending and ld.t_start < now:
                if area_only and not ld.area_lo <= station <= ld.area_hi:
                    continue
                self._end_wait(ld)

    def _loader_changed(self, i: int) -> None:
        """Loader i started an action, or was blocked or released: tell the others."""
        if self._n_waiting:
            now = self.time
            area_only = self.config.wait_wakes_on == "area"
            lo = hi = -1
            if area_only:
                lo, hi = self._occupied(self._loaders[i], now)
            for ld in self._loaders:
                if ld.index == i:
                    continue
                if ld.kind == WAIT and not ld.pending and ld.t_start < now:
                    if area_only and (hi < ld.area_lo or lo > ld.area_hi):
                        continue
                    self._end_wait(ld)
        if self._n_blocked:
            self._release_followers(i)

    def _release_followers(self, i: int) -> None:
        """Let the neighbours blocked by loader i try again."""
        for j in (i - 1, i + 1):
            if 0 <= j < self.n_loaders:
                nb = self._loaders[j]
                if nb.blocked and nb.blocked_by == i and not nb.pending:
                    self._retry(nb)

    def _end_wait(self, ld: _Loader) -> None:
        ld.token += 1  # cancels the timeout
        self._finish(ld)

    # ---- motion -------------------------------------------------------------------------
    def _occupied(self, ld: _Loader, t: float) -> tuple[int, int]:
        if not ld.moving or t < ld.t_dep:
            return (min(ld.pos, ld.stop), max(ld.pos, ld.stop)) if ld.moving else (ld.pos, ld.pos)
        leg = ld.leg
        t0 = ld.t_dep
        d = ld.dir
        x = ld.pos + d
        # The station being entered: the first one ahead not yet passed (strictly, so that the
        # moment a loader passes a station, that station is free for the loader behind).
        while x != ld.stop and t0 + leg[x] <= t:
            x += d
        return (x, ld.stop) if d > 0 else (ld.stop, x)

    def _limit(self, ld: _Loader, t: float) -> int:
        """Farthest station towards ``ld.target`` reachable without entering a neighbour's."""
        d = 1 if ld.target > ld.pos else -1
        j = ld.index + d
        if 0 <= j < self.n_loaders:
            lo, hi = self._occupied(self._loaders[j], t)
            if d > 0:
                return min(ld.target, lo - 1)
            return max(ld.target, hi + 1)
        return ld.target

    def _start_motion(self, ld: _Loader, t: float, overhead: float) -> None:
        stop = self._limit(ld, t)
        d = 1 if ld.target > ld.pos else -1
        if stop == ld.pos:
            self._block(ld, t, d, first_try=True)
            return
        ld.moving = True
        ld.dir = d
        ld.stop = stop
        ld.t_dep = t + overhead
        leg = ld.leg = self._legs[ld.pos][stop] or self._leg(ld.pos, stop)
        arrival = ld.t_dep + leg[stop]
        if self.trace is not None:
            self.trace.move(t, ld.index, ld.pos, stop, ld.t_dep, arrival)
        self._push(arrival, Line._on_stop, ld.index, ld.token)

    def _arrive_at_stop(self, ld: _Loader) -> None:
        now = self.time
        ld.pos = ld.stop
        ld.moving = False
        if ld.pos == ld.target:
            self._finish(ld)
            return
        # Planned stop in front of a neighbour: go on if it has moved, else be blocked there.
        stop = self._limit(ld, now)
        if stop != ld.pos:
            ld.moving = True
            ld.stop = stop
            ld.t_dep = now
            leg = ld.leg = self._legs[ld.pos][stop] or self._leg(ld.pos, stop)  # from rest
            arrival = now + leg[stop]
            if self.trace is not None:
                self.trace.move(now, ld.index, ld.pos, stop, now, arrival)
            self._push(arrival, Line._on_stop, ld.index, ld.token)
            # It leaves its stop station at once: a neighbour blocked by it may follow now.
            if self._n_blocked:
                self._release_followers(ld.index)
            return
        self._block(ld, now, ld.dir, first_try=False)

    def _block(self, ld: _Loader, t: float, d: int, first_try: bool) -> None:
        j = ld.index + d
        other = self._loaders[j]
        ld.moving = False
        ld.dir = d
        ld.stop = ld.pos
        ld.was_blocked = True
        if other.blocked and other.blocked_by == ld.index:
            # Deadlock rule: the loader blocked second ends its drive where it is.
            if first_try:  # it could not move at all: give the no-op its idle time
                self._push(t + self.config.idle_time, Line._on_done, ld.index, ld.token)
            else:
                self._finish(ld)
            return
        ld.blocked = True
        ld.blocked_by = j
        ld.blocked_since = t
        if self.trace is not None:
            self.trace.block(t, ld.index, ld.pos, j)
        self._n_blocked += 1
        self._schedule_release(ld, other)
        self._loader_changed(ld.index)

    def _schedule_release(self, ld: _Loader, other: _Loader) -> None:
        # A neighbour moving away frees the station in front at a known time.
        x = ld.pos + ld.dir
        if other.moving and other.dir == ld.dir and x != other.stop:
            t = other.t_dep + other.leg[x]
            if t > self.time:  # else the station is free already (same expression as _occupied)
                self._push(t, Line._on_release, ld.index, ld.token)

    def _retry(self, ld: _Loader) -> None:
        now = self.time
        stop = self._limit(ld, now)
        if stop == ld.pos:
            self._schedule_release(ld, self._loaders[ld.blocked_by])
            return
        self._unblock(ld, now)
        self._start_motion(ld, now, self.config.drive_overhead)
        self._loader_changed(ld.index)

    def _unblock(self, ld: _Loader, t: float) -> None:
        ld.blocked = False
        ld.blocked_total += t - ld.blocked_since
        ld.blocked_by = -1
        self._n_blocked -= 1
        if self.trace is not None:
            self.trace.unblock(t, ld.index)
