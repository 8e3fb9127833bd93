"""Continuous-time, event-driven simulator of a gantry-loader production line.

The line is a straight track of stations ``0 .. n-1``: 0 is Conveyor_In, ``n-1`` is
Conveyor_Out, the ones between are machines grouped into work steps. Loaders (I-loaders, one
gripper) drive on the track, load and unload workpieces and wait. Each loader asks for its next
action when its current one completes (a *request*); requests are asynchronous.

Actions are global integers: ``0 .. n-1`` drive to that station, ``n`` load, ``n+1`` unload,
``n+2`` wait (see :class:`ActionSpace`).

Track safety (never co-located, never passing):
  Every loader *claims* the stations it occupies or is entering: a standing loader its station;
  a moving loader the station it is entering and every station up to where its motion stops. A
  drive is planned only up to the station before the neighbour's claim; arriving there, the
  loader re-plans (the neighbour may have moved on) or stops in front and is *blocked* until the
  way is free. Claims are disjoint at all times, so loaders never share a station.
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
Requests at one instant:
  All events at time t are processed before any request at t is served; requests are then served
  left to right, each decision applied before the next request is issued.
The horizon:
  ``next_request(until)`` processes every event up to and including ``until`` but serves only
  requests strictly before it: the episode ends on a request that falls exactly on ``until``
  (no decision of length 0 after it). What such a loader's last action achieved is still
  reported, by :meth:`Line.pending_completion`, so the final transition keeps its reward.

No Gymnasium or SB3 here: the layers above read the state through the attributes documented on
:class:`Line` and :meth:`Line.snapshot`.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import (
    FIRST_REQUEST,
    ActionSpace,
    Completion,
    Controller,
    Kind,
    LineStats,
    MachineState,
    RewardType,
)

# Module-level aliases of the enum members: a global lookup is cheaper than an enum attribute.
EMPTY, PROCESSING, FINISHED, FAILED = MachineState
IDLE, DRIVE, LOAD, UNLOAD, WAIT = Kind
_EV_ARRIVAL, _EV_DONE, _EV_STOP, _EV_RELEASE, _EV_PROC, _EV_FAIL, _EV_REPAIR = range(7)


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


_FIRST = FIRST_REQUEST
# Enum members by value: indexing a tuple is several times cheaper than calling the enum.
_KIND_OF = (Kind.DRIVE, Kind.LOAD, Kind.UNLOAD, Kind.WAIT)
_REWARD_OF = tuple(RewardType)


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
        "moving",
        "pending",
        "pos",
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

    def __init__(self, index: int, pos: int, area: tuple[int, int]) -> None:
        self.index = index
        self.area_lo, self.area_hi = area
        self.pos = pos  # station it stands at, or departed from in the current motion
        self.kind = IDLE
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
        self.token = 0  # bumped on every new action so stale events are ignored
        self.pending = False
        self.last_request = 0.0
        self.rtype = RewardType.NONE
        self.rstep = -1
        self.valid = True


@dataclass(frozen=True)
class LoaderView:
    position: str
    kind: Kind
    target: str
    blocked: bool
    gripper_next_step: int  # -1 empty, k = next work step, steps = finished workpiece


@dataclass(frozen=True)
class LineSnapshot:
    """Read-only picture of the line at one instant."""

    time: float
    machines: tuple[MachineState, ...]  # per work station (index 1..n-2 of the track)
    conveyor_in: int  # workpieces queued at Conveyor_In
    loaders: tuple[LoaderView, ...]


class Line:
    """The shared simulator. See the module docstring for the rules.

    Read-only state used by the layers above (do not mutate):
      ``time``, ``machine`` (state per station, EMPTY for conveyors), ``ci_count``,
      ``loader_pos(i)``, ``loader_kind(i)``, ``loader_target(i)``, ``loader_blocked(i)``,
      ``gripper(i)``, ``completion[i]``.
    """

    def __init__(self, config: LineConfig | None = None, seed: int | None = None) -> None:
        self.config = config if config is not None else LineConfig()
        cfg = self.config
        self.station_names: list[str] = cfg.station_names
        self.n_stations = n = len(self.station_names)
        self.station_step: list[int] = cfg.station_steps
        self.n_steps: int = cfg.steps
        self.step_stations: list[list[int]] = [
            [s for s in range(n) if self.station_step[s] == k] for k in range(cfg.steps)
        ]
        seg = cfg.segment_times
        self.cum: list[float] = [0.0]
        for t in seg:
            self.cum.append(self.cum[-1] + t)
        self.actions = ActionSpace(n)
        self.areas: list[tuple[int, int]] = cfg.areas
        self.n_loaders = len(self.areas)
        self._proc_time = (
            [0.0] + [cfg.step_processing_times[k] for k in self.station_step[1:-1]] + [0.0]
        )
        self._seed = seed
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Start a fresh episode: empty machines, empty grippers, loaders at their start."""
        if seed is None:
            seed = self._seed
        else:
            self._seed = seed
        ss = np.random.SeedSequence(seed)
        # Separate streams, so that one source's randomness does not shift another's when the
        # decisions differ (common random numbers across controllers).
        arr, proc, fail = ss.spawn(3)
        self._rng_arrival = np.random.default_rng(arr)
        self._rng_proc = np.random.default_rng(proc)
        self._rng_fail = np.random.default_rng(fail)
        cfg = self.config
        n = self.n_stations
        self.time = 0.0
        self._heap: list[tuple[float, int, int, int, int]] = []
        self._seq = 0
        self.machine: list[int] = [EMPTY] * n
        self._machine_wp = [-1] * n
        self._machine_token = [0] * n
        self.ready_since: list[float] = [0.0] * n  # when a machine's workpiece finished
        self.finish_at: list[float] = [0.0] * n  # planned end of processing (failures aside)
        self._ttf = [math.inf] * n  # remaining processing time until the next failure
        if cfg.failures.enabled:
            for s in range(1, n - 1):
                self._ttf[s] = self._rng_fail.exponential(cfg.failures.mtbf)
        self._ci: deque[int] = deque()
        self.ci_count = 0
        self.ci_head_since = 0.0
        self._arrival_paused = False
        self._next_wp = 0
        self.arrived = self.finished = self.destroyed = 0
        self.deliveries: list[float] = []
        self._loaders = [
            _Loader(i, s, a)
            for i, (s, a) in enumerate(zip(cfg.start_stations, self.areas, strict=True))
        ]
        self.completion: list[Completion] = [_FIRST] * self.n_loaders
        self._counts = [[0, 0, 0, 0] for _ in range(self.n_loaders)]
        self._invalid = [0] * self.n_loaders
        self._pending: list[int] = list(range(self.n_loaders))
        for ld in self._loaders:
            ld.pending = True
        self._push(0.0, _EV_ARRIVAL, 0, 0)

    # ------------------------------------------------------------------ read access
    def loader_pos(self, i: int) -> int:
        return self._loaders[i].pos

    def loader_kind(self, i: int) -> int:
        return self._loaders[i].kind

    def loader_target(self, i: int) -> int:
        return self._loaders[i].target

    def loader_blocked(self, i: int) -> bool:
        return self._loaders[i].blocked

    def blocked_by(self, i: int) -> int:
        """The neighbour loader i is blocked by, or -1."""
        return self._loaders[i].blocked_by

    def gripper(self, i: int) -> int:
        """Next work step of the workpiece in loader i's gripper; ``n_steps`` = finished; -1 empty."""
        return self._loaders[i].gripper

    def is_blocking(self, i: int) -> bool:
        """Whether a neighbour of loader i is blocked by it."""
        for j in (i - 1, i + 1):
            if 0 <= j < self.n_loaders and self._loaders[j].blocked_by == i:
                return True
        return False

    def claim(self, i: int) -> tuple[int, int]:
        """Stations loader i occupies or is entering, now and until its motion stops."""
        return self._claim(self._loaders[i], self.time)

    def snapshot(self) -> LineSnapshot:
        names = self.station_names
        return LineSnapshot(
            time=self.time,
            machines=tuple(MachineState(m) for m in self.machine[1:-1]),
            conveyor_in=self.ci_count,
            loaders=tuple(
                LoaderView(names[ld.pos], Kind(ld.kind), names[ld.target], ld.blocked, ld.gripper)
                for ld in self._loaders
            ),
        )

    def stats(self) -> LineStats:
        blocked = []
        for ld in self._loaders:
            extra = self.time - ld.blocked_since if ld.blocked else 0.0
            blocked.append(ld.blocked_total + extra)
        kinds = ("drive", "load", "unload", "wait")
        return LineStats(
            sim_time=self.time,
            arrived=self.arrived,
            finished=self.finished,
            destroyed=self.destroyed,
            queued=self.ci_count,
            in_machines=sum(1 for wp in self._machine_wp if wp >= 0),
            in_grippers=sum(1 for ld in self._loaders if ld.gripper >= 0),
            actions=[dict(zip(kinds, c, strict=True)) for c in self._counts],
            invalid=list(self._invalid),
            blocked_time=blocked,
            deliveries=list(self.deliveries),
        )

    # ------------------------------------------------------------------ validity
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
            return 0 < s < n - 1 and self.station_step[s] == g and self.machine[s] == EMPTY
        return action == n + 2

    def valid_actions(self, i: int) -> list[bool]:
        return [self.is_valid(i, a) for a in range(self.actions.n)]

    # ------------------------------------------------------------------ the request loop
    def next_request(self, until: float = math.inf) -> int:
        """Advance to the next request before ``until`` and return the requesting loader.

        -1 at the horizon: the line then stands at ``until`` with every event up to ``until``
        processed. A request that falls exactly on ``until`` is not served (see the module
        docstring); :meth:`pending_completion` reports that loader's completed action, and a
        later call with a larger ``until`` serves the request first.
        The returned loader must get its decision through :meth:`apply` before the next call.
        """
        heap = self._heap
        while True:
            if self._pending:
                # Same-instant events first, so every request at t sees the whole state at t.
                while heap and heap[0][0] <= self.time:
                    self._process(heapq.heappop(heap))
                if self.time >= until:
                    return -1
                i = min(self._pending)
                self._pending.remove(i)
                ld = self._loaders[i]
                ld.pending = False
                if ld.action >= 0:
                    self.completion[i] = Completion(
                        ld.action, _KIND_OF[ld.kind], self.time - ld.t_start, ld.was_blocked,
                        _REWARD_OF[ld.rtype], ld.rstep, self.time - ld.last_request, ld.valid,
                    )  # fmt: skip
                ld.kind = IDLE
                ld.last_request = self.time
                return i
            if not heap or heap[0][0] > until:
                self.time = max(self.time, until) if until < math.inf else self.time
                return -1
            ev = heapq.heappop(heap)
            self.time = ev[0]
            self._process(ev)

    def pending_completion(self, i: int) -> Completion | None:
        """Loader i's completed action whose request has not been served yet, else None.

        At the horizon (:meth:`next_request` returned -1) these are the loaders whose requests
        fell exactly on ``until``: the actions they completed there keep their rewards.
        """
        ld = self._loaders[index_of(i, self.n_loaders, "loader")]
        if not ld.pending or ld.action < 0:
            return None
        return Completion(
            ld.action, _KIND_OF[ld.kind], self.time - ld.t_start, ld.was_blocked,
            _REWARD_OF[ld.rtype], ld.rstep, self.time - ld.last_request, ld.valid,
        )  # fmt: skip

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
        ld.action = action
        ld.t_start = now
        ld.valid = valid
        ld.was_blocked = False
        ld.rtype = RewardType.NONE if valid else RewardType.INVALID
        ld.rstep = -1
        ld.token += 1
        if action < n:
            ld.kind = DRIVE
            self._counts[i][0] += 1
            if valid:
                ld.target = action
                self._start_motion(ld, now, cfg.drive_overhead)
            else:
                self._invalid[i] += 1
                dist = abs(self.cum[action] - self.cum[ld.pos])
                self._push(
                    now + max(cfg.drive_overhead + dist, cfg.idle_time), _EV_DONE, i, ld.token
                )
        elif action == n + 2:
            ld.kind = WAIT
            self._counts[i][3] += 1
            ld.blocking_wait = self.is_blocking(i)
            self._push(now + cfg.wait_timeout, _EV_DONE, i, ld.token)
        else:
            is_load = action == n
            ld.kind = LOAD if is_load else UNLOAD
            self._counts[i][1 if is_load else 2] += 1
            if not valid:
                self._invalid[i] += 1
            self._push(now + (cfg.load_time if is_load else cfg.unload_time), _EV_DONE, i, ld.token)
        self._loader_changed(i)

    def run(self, controller: Controller, until: float) -> LineStats:
        """Run the episode to ``until`` seconds with one controller deciding for every loader.

        Requests at ``until`` itself are not served (the episode ends on them).
        """
        controller.reset(self)
        while True:
            i = self.next_request(until)
            if i < 0:
                return self.stats()
            self.apply(i, controller.decide(self, i))

    # ------------------------------------------------------------------ internals
    def _push(self, t: float, kind: int, a: int, b: int) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (t, self._seq, kind, a, b))

    def _process(self, ev: tuple[float, int, int, int, int]) -> None:
        _t, _seq, kind, a, b = ev
        if kind == _EV_DONE:
            ld = self._loaders[a]
            if ld.token == b:
                self._finish(ld)
        elif kind == _EV_PROC:
            if self._machine_token[a] == b:
                self.machine[a] = FINISHED
                self.ready_since[a] = self.time
                self._passive(a)
        elif kind == _EV_ARRIVAL:
            self._arrive()
        elif kind == _EV_STOP:
            ld = self._loaders[a]
            if ld.token == b:
                self._on_stop(ld)
        elif kind == _EV_RELEASE:
            ld = self._loaders[a]
            if ld.token == b and ld.blocked:
                self._retry(ld)
        elif kind == _EV_FAIL:
            if self._machine_token[a] == b:
                self.machine[a] = FAILED
                f = self.config.failures
                repair = self._rng_fail.gamma(f.erlang_k, f.mttr / f.erlang_k)
                self._machine_token[a] += 1
                self._push(self.time + repair, _EV_REPAIR, a, self._machine_token[a])
                self._passive(a)
        elif kind == _EV_REPAIR and self._machine_token[a] == b:
            # The repaired machine is empty: its workpiece is scrapped, and counted.
            self.machine[a] = EMPTY
            self._machine_wp[a] = -1
            self.destroyed += 1
            self._ttf[a] = self._rng_fail.exponential(self.config.failures.mtbf)
            self._passive(a)

    def _arrive(self) -> None:
        if self.ci_count >= self.config.conveyor_in_capacity:
            self._arrival_paused = True  # the source waits until Conveyor_In has room
            return
        self._ci.append(self._next_wp)
        self._next_wp += 1
        self.arrived += 1
        self.ci_count += 1
        if self.ci_count == 1:
            self.ci_head_since = self.time
            self._passive(0)
        iv = self.config.arrival_interval
        dt = iv if not isinstance(iv, tuple) else self._rng_arrival.uniform(iv[0], iv[1])
        self._push(self.time + dt, _EV_ARRIVAL, 0, 0)

    def _finish(self, ld: _Loader) -> None:
        """The loader's action is complete: apply its effect and queue its request."""
        now = self.time
        kind = ld.kind
        if kind == LOAD and ld.valid:
            s = ld.pos
            if s == 0:
                ld.grip_wp = self._ci.popleft()
                ld.gripper = 0
                self.ci_count -= 1
                self.ci_head_since = now
                if self._arrival_paused:
                    self._arrival_paused = False
                    self._arrive()
            else:
                ld.grip_wp = self._machine_wp[s]
                ld.gripper = self.station_step[s] + 1
                self.machine[s] = EMPTY
                self._machine_wp[s] = -1
            ld.rtype = RewardType.LOAD
        elif kind == UNLOAD and ld.valid:
            s = ld.pos
            if s == self.n_stations - 1:
                self.finished += 1
                self.deliveries.append(now)
                ld.rtype = RewardType.DELIVER
            else:
                self._machine_wp[s] = ld.grip_wp
                self._start_processing(s)
                ld.rtype = RewardType.UNLOAD
                ld.rstep = self.station_step[s]
            ld.gripper = -1
            ld.grip_wp = -1
        elif kind == WAIT:
            if ld.blocking_wait or self.is_blocking(ld.index):
                ld.rtype = RewardType.WAIT_BLOCKING
        elif kind == DRIVE:
            if ld.blocked:
                self._unblock(ld, now)
            ld.moving = False
            ld.dir = 0
            ld.stop = ld.pos
        ld.pending = True
        self._pending.append(ld.index)

    def _start_processing(self, s: int) -> None:
        cfg = self.config
        p = self._proc_time[s]
        if cfg.processing_spread > 0:
            p = self._rng_proc.uniform(p - cfg.processing_spread, p + cfg.processing_spread)
        self.machine[s] = PROCESSING
        self._machine_token[s] += 1
        tok = self._machine_token[s]
        self.finish_at[s] = self.time + p
        ttf = self._ttf[s]
        if ttf < p:  # fails after ttf seconds of processing
            self._ttf[s] = math.inf
            self._push(self.time + ttf, _EV_FAIL, s, tok)
        else:
            self._ttf[s] = ttf - p
            self._push(self.time + p, _EV_PROC, s, tok)

    # ---- waking waits -------------------------------------------------------------------
    def _passive(self, station: int) -> None:
        """A passive change at ``station``: end the waits it concerns."""
        area_only = self.config.wait_wakes_on == "area"
        for ld in self._loaders:
            if ld.kind == WAIT and not ld.pending and ld.t_start < self.time:
                if area_only and not ld.area_lo <= station <= ld.area_hi:
                    continue
                self._end_wait(ld)

    def _loader_changed(self, i: int) -> None:
        """Loader i started an action, or was blocked or released: tell the others."""
        now = self.time
        area_only = self.config.wait_wakes_on == "area"
        lo = hi = -1
        if area_only:
            lo, hi = self._claim(self._loaders[i], now)
        for ld in self._loaders:
            if ld.index == i:
                continue
            if ld.kind == WAIT and not ld.pending and ld.t_start < now:
                if area_only and (hi < ld.area_lo or lo > ld.area_hi):
                    continue
                self._end_wait(ld)
        for j in (i - 1, i + 1):
            if 0 <= j < self.n_loaders:
                nb = self._loaders[j]
                if nb.blocked and nb.blocked_by == i and not nb.pending:
                    self._retry(nb)

    def _end_wait(self, ld: _Loader) -> None:
        ld.token += 1  # cancels the timeout
        self._finish(ld)

    # ---- motion -------------------------------------------------------------------------
    def _claim(self, ld: _Loader, t: float) -> tuple[int, int]:
        if not ld.moving or t < ld.t_dep:
            return (min(ld.pos, ld.stop), max(ld.pos, ld.stop)) if ld.moving else (ld.pos, ld.pos)
        cum = self.cum
        base = cum[ld.pos]
        t0 = ld.t_dep
        d = ld.dir
        x = ld.pos + d
        # The station being entered: the first one ahead not yet passed (strictly, so that the
        # moment a loader passes a station, that station is free for the loader behind).
        while x != ld.stop and t0 + abs(cum[x] - base) <= t:
            x += d
        return (x, ld.stop) if d > 0 else (ld.stop, x)

    def _limit(self, ld: _Loader, t: float) -> int:
        """Farthest station towards ``ld.target`` reachable without entering a neighbour's claim."""
        d = 1 if ld.target > ld.pos else -1
        j = ld.index + d
        if 0 <= j < self.n_loaders:
            lo, hi = self._claim(self._loaders[j], t)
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
        self._push(ld.t_dep + abs(self.cum[stop] - self.cum[ld.pos]), _EV_STOP, ld.index, ld.token)

    def _on_stop(self, ld: _Loader) -> None:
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
            self._push(now + abs(self.cum[stop] - self.cum[ld.pos]), _EV_STOP, ld.index, ld.token)
            # It leaves its stop station at once: a neighbour blocked by it may follow now.
            for j in (ld.index - 1, ld.index + 1):
                if 0 <= j < self.n_loaders:
                    nb = self._loaders[j]
                    if nb.blocked and nb.blocked_by == ld.index and not nb.pending:
                        self._retry(nb)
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
                self._push(t + self.config.idle_time, _EV_DONE, ld.index, ld.token)
            else:
                self._finish(ld)
            return
        ld.blocked = True
        ld.blocked_by = j
        ld.blocked_since = t
        self._schedule_release(ld, other)
        self._loader_changed(ld.index)

    def _schedule_release(self, ld: _Loader, other: _Loader) -> None:
        # A neighbour moving away frees the station in front at a known time.
        x = ld.pos + ld.dir
        if other.moving and other.dir == ld.dir and x != other.stop:
            t = other.t_dep + abs(self.cum[x] - self.cum[other.pos])
            if t > self.time:  # else the station is free already (same expression as _claim)
                self._push(t, _EV_RELEASE, ld.index, ld.token)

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
