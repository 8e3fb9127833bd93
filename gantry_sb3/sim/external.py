"""A line run by an external simulator (a digital twin): the LineBackend its requests feed.

The twin owns the clock and the physics. It calls us when an episode starts, whenever a loader
needs a decision and when the episode ends (the contract of ``docs/bridge.md``; the HTTP
transport is :mod:`gantry_sb3.bridge`). Two objects stand between the transport and the layers
above:

* :class:`ExternalLink` takes the twin's requests from the transport's threads, checks what can
  be checked without the line (unknown episode, a loader that is not due, the clock running
  backwards) and queues them; every request carries a ``reply`` callback that receives the
  answer (or a :class:`BridgeError`) from the line's thread.
* :class:`ExternalLine` is the :class:`~gantry_sb3.sim.backend.LineBackend`. Its
  ``next_request`` blocks until the twin's next request: ``sim_start`` starts the episode, each
  ``query_agent`` sets the state from the twin's STATE and returns the querying loader, and
  ``apply`` sends the decision back as that query's answer; ``sim_end`` ends the episode
  (``next_request`` returns -1). Views, rules, rewards, observations and controllers then read
  it as they read the built-in :class:`~gantry_sb3.sim.line.Line`.

What STATE does not carry is derived (``docs/bridge.md`` lists each): a loader's ``completion``
from ``last_outcome``/``last_step``, the time since its previous query and the action we
answered; ``blocked_by`` from a blocked loader's drive direction; ``expected_finish`` from the
query at which processing started plus the step's processing time; ``ready_since`` from the
same or the first STATE showing the workpiece ready; ``occupied`` and ``action_end`` from the
current action. Optional fields of the requests (``expected_finish``, ``action_end``,
``was_blocked``, and at the end ``final_outcomes``, ``blocked_seconds``, ``destroyed``) replace
the derivations where a twin has the exact values.

Episodes that the twin abandons: with no request for ``timeout`` seconds in a running episode,
the episode is *dropped*: ``next_request`` returns -1 as at an end, the views truncate it at the
last request as at any horizon (the running actions earn nothing), and ``stats()`` says
``dropped`` so that the trainer does not count it. A later request naming it gets 404.

*Parking* (training only): SB3 resets an env as soon as an episode ends, so in-process the next
episode has begun, up to the view's first request, before training stops or the alternating
turn passes to the next agent. A line with no episode left to run (the budget, or its agent's
turn, is spent) is reset without the twin: it *parks*, playing the previous episode's opening
requests (its first instant) on that episode's first STATE, with each decision applied to the
mirror, so that views and co-players act in the same order and at the same moments as
in-process. When an agent acts on in a parked episode and the line may run another episode
(its agent's next turn), the parked episode becomes the twin's next one: it gets the seed drawn
for the parked reset, and its opening queries are answered with the parked decisions where the
twin's STATE matches the one they were taken on (without the planned times); from the first
query that differs on, decisions are taken afresh.
"""

from __future__ import annotations

import math
import secrets
import threading
import time as _time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import (
    FIRST_REQUEST,
    Completion,
    Kind,
    LayoutParts,
    LineLayout,
    LineStats,
    MachineState,
    RewardType,
    index_of,
)

EMPTY, PROCESSING, FINISHED, FAILED = MachineState
IDLE, DRIVE, LOAD, UNLOAD, WAIT = Kind
_KIND_NAMES = ("drive", "load", "unload", "wait")  # stats() keys, as the built-in line's

#: How often a waiting line thread wakes to notice ``close()``.
POLL_SECONDS = 0.25
#: Episodes remembered after they ended or were dropped, for the 404's reason.
_FORGOTTEN_KEPT = 64


# ---------------------------------------------------------------------------------------- errors
class BridgeError(Exception):
    """A request the line cannot take; the transport maps each kind to a status code."""


class InvalidRequestError(BridgeError):
    """The request does not fit the line (a station it does not have, a loader out of range)."""


class UnknownEpisodeError(BridgeError):
    """No such episode (never started, ended, or dropped)."""


class NotDueError(BridgeError):
    """A query from a loader whose previous query is still unanswered."""


class ConflictError(BridgeError):
    """The request contradicts the episode (the clock runs backwards, an episode is running...)."""


class UnavailableError(BridgeError):
    """The server is stopping, or gave no answer in time."""


# ---------------------------------------------------------------------------------------- state
@dataclass(frozen=True)
class LoaderStatus:
    """One loader in STATE, with station indices: ``gripper`` -1 empty, the next work step
    (0-based), ``n_steps`` for a finished workpiece; ``target`` -1 for none."""

    station: int
    kind: Kind
    target: int
    blocked: bool
    gripper: int
    action_end: float | None = None  # the twin's planned end of the current action, if sent


@dataclass(frozen=True)
class LineState:
    """The twin's STATE in station indices (frozen: the replay compares them)."""

    loaders: tuple[LoaderStatus, ...]
    machines: tuple[MachineState, ...]  # per station; EMPTY for the conveyors
    queue: int  # workpieces at Conveyor_In
    expected_finish: tuple[float | None, ...] | None = None  # per station, if the twin sent it


@dataclass(frozen=True)
class Outcome:
    """What a loader's action achieved when it completed exactly at the episode's end."""

    loader: int
    reward_type: RewardType
    step: int  # 0-based work step of a correct unload, else -1


_KINDS_BY_NAME = {"idle": IDLE, "drive": DRIVE, "load": LOAD, "unload": UNLOAD, "wait": WAIT}
_MACHINES_BY_NAME = {
    "empty": EMPTY,
    "processing": PROCESSING,
    "finished": FINISHED,
    "failed": FAILED,
}
OUTCOMES_BY_NAME = {
    "none": RewardType.NONE,
    "load": RewardType.LOAD,
    "unload": RewardType.UNLOAD,
    "deliver": RewardType.DELIVER,
    "wait_blocking": RewardType.WAIT_BLOCKING,
    "invalid": RewardType.INVALID,
}


def action_names(layout: LineLayout) -> list[str]:
    """Global action names: ``drive <station>`` per station, ``load``, ``unload``, ``wait``."""
    return [*(f"drive {s}" for s in layout.station_names), "load", "unload", "wait"]


class StateReader:
    """Turns the contract's names into the line's indices, checking each against the layout.

    Every refusal is one :class:`InvalidRequestError` line naming the field.
    """

    def __init__(self, layout: LineLayout) -> None:
        self.layout = layout
        self._index = {name: s for s, name in enumerate(layout.station_names)}
        self._machines = set(layout.station_names[1:-1])

    def station(self, name: str, where: str) -> int:
        s = self._index.get(name)
        if s is None:
            raise InvalidRequestError(f"{where}: unknown station {name!r}")
        return s

    def loader(self, loader: int, where: str = "loader") -> int:
        n = self.layout.n_loaders
        if not 0 <= loader < n:
            raise InvalidRequestError(f"{where}: loader {loader} out of range 0..{n - 1}")
        return loader

    def outcome(self, name: str, step: int | None, where: str) -> tuple[RewardType, int]:
        reward = OUTCOMES_BY_NAME.get(name)
        if reward is None:
            raise InvalidRequestError(f"{where}.last_outcome: unknown outcome {name!r}")
        if reward == RewardType.UNLOAD:
            k = self.layout.n_steps
            if step is None or not 1 <= step <= k:
                raise InvalidRequestError(
                    f"{where}.last_step: a correct unload needs its work step 1..{k}, got {step}"
                )
            return reward, step - 1
        return reward, -1

    def state(
        self,
        loaders: Sequence[Mapping[str, Any]],
        machines: Mapping[str, str],
        queue: int,
        expected_finish: Mapping[str, float] | None = None,
    ) -> LineState:
        """STATE in station indices. Every query's STATE passes here, so a STATE that fits the
        line takes a path without the names of the fields; anything else goes to
        :meth:`_checked_state`, which says what is wrong."""
        lay = self.layout
        index = self._index
        kinds = _KINDS_BY_NAME
        n_steps = lay.n_steps
        if len(loaders) != lay.n_loaders or len(machines) != len(self._machines) or queue < 0:
            return self._checked_state(loaders, machines, queue, expected_finish)
        statuses = []
        for (lo, hi), raw in zip(lay.areas, loaders):  # noqa: B905 (lengths checked)
            s = index.get(raw["station"], -1)
            kind = kinds.get(raw["action"])
            target_name = raw.get("target")
            target = -1 if target_name is None else index.get(target_name, -1)
            grip = raw.get("gripper")
            if grip is None:
                gripper = -1
            elif grip == "finished":
                gripper = n_steps
            elif type(grip) is int and 1 <= grip <= n_steps:
                gripper = grip - 1
            else:
                gripper = -2
            end = raw.get("action_end")
            if (
                not lo <= s <= hi
                or kind is None
                or (target_name is not None and not lo <= target <= hi)
                or (kind == DRIVE and target < 0)
                or gripper == -2
                or (end is not None and not math.isfinite(end))
            ):
                return self._checked_state(loaders, machines, queue, expected_finish)
            statuses.append(LoaderStatus(s, kind, target, bool(raw["blocked"]), gripper, end))
        states = [EMPTY] * lay.n_stations
        machine_names = self._machines
        failures = lay.failures
        for name, value in machines.items():
            st = _MACHINES_BY_NAME.get(value)
            if name not in machine_names or st is None or (st == FAILED and not failures):
                return self._checked_state(loaders, machines, queue, expected_finish)
            states[index[name]] = st
        finish: tuple[float | None, ...] | None = None
        if expected_finish:
            ends: list[float | None] = [None] * lay.n_stations
            for name, value in expected_finish.items():
                if name not in machine_names or (value is not None and not math.isfinite(value)):
                    return self._checked_state(loaders, machines, queue, expected_finish)
                ends[index[name]] = value
            finish = tuple(ends)
        return LineState(tuple(statuses), tuple(states), queue, finish)

    def _checked_state(
        self,
        loaders: Sequence[Mapping[str, Any]],
        machines: Mapping[str, str],
        queue: int,
        expected_finish: Mapping[str, float] | None = None,
    ) -> LineState:
        lay = self.layout
        if len(loaders) != lay.n_loaders:
            raise InvalidRequestError(
                f"state.loaders: {len(loaders)} loader(s), the line has {lay.n_loaders}"
            )
        statuses = []
        for j, raw in enumerate(loaders):
            where = f"state.loaders.{j}"
            lo, hi = lay.areas[j]
            s = self.station(raw["station"], f"{where}.station")
            if not lo <= s <= hi:
                raise InvalidRequestError(
                    f"{where}.station: {raw['station']} is outside loader {j}'s work area "
                    f"{lay.station_names[lo]}..{lay.station_names[hi]}"
                )
            kind = _KINDS_BY_NAME.get(raw["action"])
            if kind is None:
                raise InvalidRequestError(f"{where}.action: unknown action {raw['action']!r}")
            target = -1
            if raw.get("target") is not None:
                target = self.station(raw["target"], f"{where}.target")
                if not lo <= target <= hi:
                    raise InvalidRequestError(
                        f"{where}.target: {raw['target']} is outside loader {j}'s work area"
                    )
            if kind == DRIVE and target < 0:
                raise InvalidRequestError(f"{where}.target: a driving loader needs its target")
            grip = raw.get("gripper")
            if grip is None:
                gripper = -1
            elif grip == "finished":
                gripper = lay.n_steps
            elif isinstance(grip, int) and not isinstance(grip, bool) and 1 <= grip <= lay.n_steps:
                gripper = grip - 1
            else:
                raise InvalidRequestError(
                    f"{where}.gripper: null, 'finished' or a next work step 1..{lay.n_steps}, "
                    f"got {grip!r}"
                )
            end = raw.get("action_end")
            statuses.append(
                LoaderStatus(s, kind, target, bool(raw["blocked"]), gripper, _finite(end, where))
            )
        missing = sorted(self._machines - set(machines))
        if missing:
            raise InvalidRequestError(f"state.machines: no state for {', '.join(missing)}")
        states = [EMPTY] * lay.n_stations
        for name, value in machines.items():
            if name not in self._machines:
                raise InvalidRequestError(f"state.machines: {name!r} is not a machine of the line")
            st = _MACHINES_BY_NAME.get(value)
            if st is None:
                raise InvalidRequestError(f"state.machines.{name}: unknown state {value!r}")
            if st == FAILED and not lay.failures:
                raise InvalidRequestError(
                    f"state.machines.{name}: failed, but the line has no failures"
                )
            states[self._index[name]] = st
        if queue < 0:
            raise InvalidRequestError(f"state.conveyor_in.queue: {queue} is negative")
        finish: tuple[float | None, ...] | None = None
        if expected_finish:
            ends: list[float | None] = [None] * lay.n_stations
            for name, value in expected_finish.items():
                if name not in self._machines:
                    raise InvalidRequestError(f"state.expected_finish: {name!r} is not a machine")
                ends[self._index[name]] = _finite(value, f"state.expected_finish.{name}")
            finish = tuple(ends)
        return LineState(tuple(statuses), tuple(states), queue, finish)


def _finite(value: float | None, where: str) -> float | None:
    if value is not None and not math.isfinite(value):
        raise InvalidRequestError(f"{where}: {value} is not a finite number")
    return value


def check_supported(config: LineConfig) -> None:
    """ConflictError for a line the contract cannot describe: STATE names no products."""
    if config.products:
        raise ConflictError(
            "line: the bridge's contract has no products yet (STATE names none): a line with "
            "products cannot be run by an external simulator"
        )


def check_same_layout(ours: LineConfig, theirs: LineConfig) -> None:
    """Conflict naming the first difference that would change what the agents see or may do.

    Times, capacities and random spreads may differ (the twin's are its own); stations, work
    steps, work areas, start stations and whether machines can fail may not.
    """
    checks = (
        ("stations", ours.station_names, theirs.station_names),
        ("work steps of the stations", ours.station_steps, theirs.station_steps),
        ("work areas", ours.areas, theirs.areas),
        ("start stations", ours.start_stations, theirs.start_stations),
        ("failures.enabled", ours.failures.enabled, theirs.failures.enabled),
    )
    for what, a, b in checks:
        if a != b:
            raise ConflictError(f"line: {what} differ from the server's line: {b} (server: {a})")


# ---------------------------------------------------------------------------------------- link
@dataclass
class StartRequest:
    line: LineConfig
    seed: int | None
    reply: Callable[[Any], None]
    episode: str = ""


@dataclass
class QueryRequest:
    episode: str
    loader: int
    time: float
    outcome: RewardType
    step: int  # 0-based work step of a correct unload, else -1
    state: LineState
    reply: Callable[[Any], None]
    was_blocked: bool | None = None


@dataclass
class EndRequest:
    episode: str
    time: float
    finished: int
    reply: Callable[[Any], None]
    final: tuple[Outcome, ...] = ()
    destroyed: int | None = None
    blocked_seconds: tuple[float, ...] | None = None
    state: LineState | None = None  # the twin's STATE at the end, if sent


@dataclass(frozen=True)
class Started:
    episode: str
    seed: int | None
    stations: list[str]
    actions: list[list[str]]
    episode_seconds: float | None


@dataclass(frozen=True)
class Decision:
    action: int
    name: str


@dataclass(frozen=True)
class Ended:
    episode: str
    throughput_per_hour: float
    next_episode: bool


Request = StartRequest | QueryRequest | EndRequest


class ExternalLink:
    """The twin's requests, from the transport's threads to the line's thread (see the module
    docstring). One episode at a time.

    ``episodes`` is how many episodes the server takes in all (None: no limit; ``sim_end``
    calls count); ``timeout`` the seconds without a request after which a running episode is
    dropped; ``answer_timeout`` the longest a transport waits for the line's answer (default
    the larger of ``timeout`` and 120 s: a learner may be busy building its models, validating
    or checkpointing); ``episode_seconds`` the episode length the server's config expects, told
    to the twin at ``sim_start``.
    """

    def __init__(
        self,
        config: LineConfig,
        *,
        timeout: float = 60.0,
        episodes: int | None = None,
        episode_seconds: float | None = None,
        answer_timeout: float | None = None,
    ) -> None:
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout}")
        check_supported(config)
        self.answer_timeout = float(answer_timeout or max(timeout, 120.0))
        self.config = config
        self.layout = LineLayout(config)
        self.reader = StateReader(self.layout)
        self.timeout = float(timeout)
        self.episode_seconds = episode_seconds
        self.episodes_left = episodes
        self._cond = threading.Condition()
        self._inbox: deque[Request] = deque()
        self._episode: str | None = None
        self._ending = False  # sim_end of the current episode is queued
        self._open: set[int] = set()  # loaders whose query is unanswered
        self._clock = 0.0
        self._forgotten: OrderedDict[str, str] = OrderedDict()  # episode -> why it is gone
        self.closed = False
        self._close_reason = "the server is stopping"
        self._outstanding: dict[int, Callable[[Any], None]] = {}
        self.episodes_ended = 0

    # ---- transport side -------------------------------------------------------------------
    def start(self, line: LineConfig, seed: int | None, reply: Callable[[Any], None]) -> str:
        """Queue a new episode; its id. Raises Conflict while another one runs or when the
        server takes no more episodes."""
        check_same_layout(self.config, line)
        with self._cond:
            self._check_open()
            if self.episodes_left is not None and self.episodes_left <= 0:
                raise ConflictError(
                    "the server takes no more episodes (its training budget is spent)"
                )
            if self._episode is not None:
                raise ConflictError(
                    f"episode {self._episode} is running: end it with sim_end, or it is dropped "
                    f"after {self.timeout:g} s without a request"
                )
            episode = secrets.token_hex(6)
            self._episode = episode
            self._ending = False
            self._open.clear()
            self._clock = -math.inf
            self._push(StartRequest(line, seed, reply, episode))
            return episode

    def query(self, request: QueryRequest) -> None:
        with self._cond:
            self._check_open()
            self._check_episode(request.episode)
            if request.loader in self._open:
                raise NotDueError(
                    f"loader {request.loader} is not due: its previous query is not answered yet"
                )
            self._check_clock(request.time)
            self._open.add(request.loader)
            self._clock = request.time
            self._push(request)

    def end(self, request: EndRequest) -> None:
        with self._cond:
            self._check_open()
            self._check_episode(request.episode)
            if self._open:
                raise ConflictError(
                    f"loader(s) {', '.join(map(str, sorted(self._open)))} still wait for an "
                    "answer: sim_end after every query is answered"
                )
            self._check_clock(request.time)
            self._ending = True
            self._push(request)

    def _check_open(self) -> None:
        if self.closed:
            raise UnavailableError(self._close_reason)

    def _check_episode(self, episode: str) -> None:
        if episode != self._episode:
            why = self._forgotten.get(episode, "never started here")
            raise UnknownEpisodeError(f"unknown episode {episode!r} ({why})")
        if self._ending:
            raise ConflictError(f"episode {episode} is ending: sim_end was sent")

    def _check_clock(self, t: float) -> None:
        if not math.isfinite(t) or t < 0:
            raise InvalidRequestError(f"time: {t} is not a finite, non-negative number of seconds")
        if t < self._clock:
            raise ConflictError(f"time {t:g} is before the episode's clock {self._clock:g}")

    def _push(self, request: Request) -> None:
        # Tracked until answered, so that close() can answer whatever is still waiting.
        reply = request.reply
        key = id(request)

        def tracked(answer: Any) -> None:
            with self._cond:
                self._outstanding.pop(key, None)
            reply(answer)

        request.reply = tracked
        self._outstanding[key] = reply
        self._inbox.append(request)
        self._cond.notify_all()

    # ---- line side ------------------------------------------------------------------------
    def take(self, timeout: float) -> Request | None:
        """The next request, or None after ``timeout`` seconds or on close."""
        with self._cond:
            if not self._inbox and not self.closed:
                self._cond.wait(timeout)
            if self.closed or not self._inbox:
                return None
            return self._inbox.popleft()

    def answered(self, loader: int) -> None:
        """Loader's query has its answer: it may query again."""
        with self._cond:
            self._open.discard(loader)

    def drop_if_idle(self, episode: str) -> bool:
        """Forget ``episode`` unless a request of it has just arrived (then False)."""
        with self._cond:
            if self._inbox or self._episode != episode:
                return False
            self._forget(episode, f"dropped after {self.timeout:g} s without a request")
            return True

    def abandon(self, episode: str, why: str) -> None:
        """Forget ``episode`` now; its queued requests are answered UnknownEpisodeError."""
        with self._cond:
            queued = [r for r in self._inbox if getattr(r, "episode", None) == episode]
            for r in queued:
                self._inbox.remove(r)
            self._forget(episode, why)
        for r in queued:
            r.reply(UnknownEpisodeError(f"unknown episode {episode!r} ({why})"))

    def finish(self, episode: str) -> bool:
        """The episode ended by sim_end; whether the server takes another one."""
        with self._cond:
            self._forget(episode, "ended by sim_end")
            self.episodes_ended += 1
            if self.episodes_left is not None:
                self.episodes_left -= 1
            return not self.closed and (self.episodes_left is None or self.episodes_left > 0)

    def _forget(self, episode: str, why: str) -> None:
        if self._episode == episode:
            self._episode = None
            self._ending = False
            self._open.clear()
        self._forgotten[episode] = why
        while len(self._forgotten) > _FORGOTTEN_KEPT:
            self._forgotten.popitem(last=False)

    def close(self, reason: str = "the server is stopping") -> None:
        """Refuse every request from now on; queued ones are answered UnavailableError."""
        with self._cond:
            if self.closed:
                return
            self.closed = True
            self._close_reason = reason
            waiting = list(self._outstanding.values())
            self._outstanding.clear()
            self._inbox.clear()
            self._cond.notify_all()
        for reply in waiting:  # queued, or taken and not answered yet
            reply(UnavailableError(reason))

    @property
    def episode(self) -> str | None:
        """The running episode's id, if any."""
        return self._episode


# ---------------------------------------------------------------------------------------- line
@dataclass
class ExternalLineStats(LineStats):
    """:class:`LineStats` of a twin's episode; ``dropped``: the twin abandoned it."""

    dropped: bool = False


_PARKED, _WAITING, _RUNNING, _OVER = range(4)


@dataclass
class _Opening:
    """The requests at an episode's first instant: loaders in order and the first STATE."""

    time: float
    state: LineState
    loaders: list[int] = field(default_factory=list)


class ExternalLine(LayoutParts):
    """The :class:`~gantry_sb3.sim.backend.LineBackend` fed by ``link`` (module docstring).

    ``episodes`` caps the twin's episodes this line runs before it parks (None: the link's
    budget alone); the alternating trainer sets it per turn.
    """

    def __init__(self, link: ExternalLink, episodes: int | None = None) -> None:
        self.link = link
        self.config = link.config
        self._take_layout(layout := link.layout)
        self._names = action_names(layout)
        self.episodes_left = episodes
        self._seeds: deque[int | None] = deque()  # drawn by resets whose episode no twin ran
        self._replay: deque[tuple[int, LineState, float, int]] = deque()
        self._opening: _Opening | None = None  # of the last episode the twin ran
        self._virtual: deque[int] = deque()
        self.episode_id: str | None = None
        self.dropped = False
        self.parked = False  # the last reset was parked: its requests are not the twin's
        self._new_opening: _Opening | None = None
        self._clear(self.config)
        self._mode = _OVER

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the twin's next ``sim_start`` (with ``seed`` offered to it), or,
        with no episode left to run, a parked one (see the module docstring)."""
        self._seeds.append(seed)
        if self._mode == _RUNNING and self.episode_id is not None:
            # Reset in the middle of the twin's episode: it cannot go on, so the link forgets
            # it (the twin's next request is 404 and it may start anew).
            self.link.abandon(self.episode_id, "abandoned by the server (its learners restarted)")
        self._clear(self.config)
        self.episode_id = None
        self.dropped = False
        self.parked = self._spent()
        if self.parked:
            self._park()
        else:
            self._mode = _WAITING

    def _spent(self) -> bool:
        left = self.link.episodes_left
        return (self.episodes_left is not None and self.episodes_left <= 0) or (
            left is not None and left <= 0
        )

    def close(self, reason: str = "the server is stopping") -> None:
        """Wake the line's thread: its ``next_request`` returns -1 from now on."""
        self.link.close(reason)

    def _clear(self, config: LineConfig) -> None:
        n, m = self.n_stations, self.n_loaders
        self._episode_config = config
        self._proc_time = [
            config.step_processing_times[k] if k >= 0 else 0.0 for k in self.station_step
        ]
        self.time = 0.0
        self.finished = 0
        self.machine: list[MachineState] = [EMPTY] * n
        self.ci_count = 0
        self.ready_since: list[float] = [0.0] * n
        self.expected_finish: list[float] = [0.0] * n
        self._start_exact = [False] * n  # processing start seen at the unload's own query
        self.completion: list[Completion] = [FIRST_REQUEST] * m
        self._pos = list(self.layout.start_stations)
        self._kind: list[Kind] = [IDLE] * m
        self._target = list(self._pos)
        self._blocked = [False] * m
        self._grip = [-1] * m
        self._end_given: list[float | None] = [None] * m
        self._last_query = [0.0] * m
        self._start = [0.0] * m
        self._start_pos = list(self._pos)
        self._action = [-1] * m  # the action answered and not yet reported
        self._valid = [True] * m
        self._seen_blocked = [False] * m
        self._counts = [[0] * len(_KIND_NAMES) for _ in range(m)]
        self._invalid = [0] * m
        self._blocked_total = [0.0] * m
        self._blocked_since = [0.0] * m
        self._given_blocked: tuple[float, ...] | None = None
        self.deliveries: list[float] = []
        self.destroyed = 0
        self._final: dict[int, Completion] = {}
        self._requesting = -1
        self._query: QueryRequest | None = None
        self._last_contact = _time.monotonic()

    def next_request(self, until: float = math.inf) -> int:
        """The next loader that asks for a decision, or -1 when the episode is over.

        ``until`` (the in-process horizon) is not used: the twin's ``sim_end`` ends the
        episode. Blocks until the twin's next request; a running episode with no request for the
        link's timeout is dropped.
        """
        if self._requesting >= 0:
            raise RuntimeError(f"loader {self._requesting}'s request has no decision yet")
        if self._mode == _PARKED:
            if not (self._replay and not self._spent()):
                return self._next_virtual()
            # An agent acts on: its episode goes on as the twin's next one (module docstring).
            self._mode = _WAITING
        link = self.link
        while self._mode in (_WAITING, _RUNNING):
            if link.closed:
                self._mode = _OVER
                break
            wait = POLL_SECONDS
            if self._mode == _RUNNING:
                idle = _time.monotonic() - self._last_contact
                wait = min(wait, max(link.timeout - idle, 0.0))
                if idle >= link.timeout:
                    assert self.episode_id is not None
                    if link.drop_if_idle(self.episode_id):
                        self._drop()
                        break
            request = link.take(wait)
            if request is None:
                continue
            self._last_contact = _time.monotonic()
            if isinstance(request, StartRequest):
                self._begin(request)
            elif isinstance(request, QueryRequest):
                i = self._take_query(request)
                if i >= 0:
                    return i
            else:
                self._end(request)
        return -1

    def _begin(self, request: StartRequest) -> None:
        offered = self._seeds.popleft() if self._seeds else None
        seed = request.seed if request.seed is not None else offered
        self._clear(request.line)
        self.episode_id = request.episode
        self._mode = _RUNNING
        self._new_opening: _Opening | None = None
        lay = self.layout
        request.reply(
            Started(
                request.episode,
                seed,
                list(lay.station_names),
                [[self._names[a] for a in self._loader_actions(i)] for i in range(self.n_loaders)],
                self.link.episode_seconds,
            )
        )

    def _loader_actions(self, i: int) -> list[int]:
        lo, hi = self.areas[i]
        acts = self.actions
        return [*range(lo, hi + 1), acts.load, acts.unload, acts.wait]

    def _take_query(self, q: QueryRequest) -> int:
        """Set the state from ``q``; the loader to return, or -1 if answered from the replay."""
        if q.episode != self.episode_id:  # a late request of an episode already gone
            q.reply(UnknownEpisodeError(f"unknown episode {q.episode!r}"))
            return -1
        self._ingest(q)
        i = q.loader
        op = self._new_opening
        if op is None:
            op = self._new_opening = _Opening(q.time, q.state)
        if q.time == op.time:
            op.loaders.append(i)
        self._requesting = i
        self._query = q
        if self._replay:
            loader, state, t, action = self._replay[0]
            if loader == i and state == _decision_key(q.state) and t == q.time:
                self._replay.popleft()
                self.apply(i, action)
                return -1
            self._replay.clear()  # the twin's episode went another way: decide afresh
        return i

    def _ingest(self, q: QueryRequest) -> None:
        t = q.time
        st = q.state
        i = q.loader
        unload_at = st.loaders[i].station if q.outcome == RewardType.UNLOAD else -1
        loaded_at_ci = q.outcome == RewardType.LOAD and st.loaders[i].station == 0
        self._ingest_state(st, t, unload_at, loaded_at_ci)
        self._kind[i] = IDLE  # it asks for a decision
        action = self._action[i]
        if action >= 0:
            blocked = q.was_blocked if q.was_blocked is not None else self._seen_blocked[i]
            self.completion[i] = Completion(
                action,
                self.actions.kind(action),
                t - self._start[i],
                blocked,
                q.outcome,
                q.step,
                t - self._last_query[i],
                q.outcome != RewardType.INVALID,
            )
            self._count_outcome(i, q.outcome, t)
        self._action[i] = -1
        self._seen_blocked[i] = False
        self._last_query[i] = t
        self.time = t

    def _ingest_state(self, st: LineState, t: float, unload_at: int, loaded_at_ci: bool) -> None:
        """The mirror from a STATE at ``t``, and what it tells of the times STATE lacks."""
        exact = self._episode_config.processing_spread == 0
        machine = self.machine
        finish = self.expected_finish
        for s in range(1, self.n_stations - 1):
            old, new = machine[s], st.machines[s]
            if old == FAILED and new == EMPTY:
                self.destroyed += 1  # a repaired machine's workpiece is scrapped
            if new == PROCESSING and old != PROCESSING:
                finish[s] = t + self._proc_time[s]
                # The unload's own query is when processing began; else we see it late.
                self._start_exact[s] = s == unload_at
            elif new == FINISHED and old != FINISHED:
                done = old == PROCESSING and exact and self._start_exact[s]
                self.ready_since[s] = min(finish[s], t) if done else t
            if new == PROCESSING and st.expected_finish is not None:
                given = st.expected_finish[s]
                if given is not None:
                    finish[s] = given
            machine[s] = new
        if loaded_at_ci or (st.queue > 0 and self.ci_count == 0):
            self.ready_since[0] = t  # a new head of the queue: the old one loaded, or arrived
        self.ci_count = st.queue
        for j, ls in enumerate(st.loaders):
            if ls.blocked and not self._blocked[j]:
                self._blocked_since[j] = t
            elif not ls.blocked and self._blocked[j]:
                self._blocked_total[j] += t - self._blocked_since[j]
            if ls.blocked:
                self._seen_blocked[j] = True
            self._pos[j] = ls.station
            self._kind[j] = ls.kind
            if ls.target >= 0:
                self._target[j] = ls.target
            self._blocked[j] = ls.blocked
            self._grip[j] = ls.gripper
            self._end_given[j] = ls.action_end

    def _count_outcome(self, i: int, outcome: RewardType, t: float) -> None:
        if outcome == RewardType.DELIVER:
            self.finished += 1
            self.deliveries.append(t)
        elif outcome == RewardType.INVALID:
            self._invalid[i] += 1

    def _end(self, e: EndRequest) -> None:
        if e.episode != self.episode_id:
            e.reply(UnknownEpisodeError(f"unknown episode {e.episode!r}"))
            return
        t = e.time
        if e.state is not None:  # the line at the end: the final transitions' next state
            self._ingest_state(e.state, t, -1, False)
        for out in e.final:
            i = out.loader
            action = self._action[i]
            if action < 0:
                continue  # nothing running: nothing completed
            self._final[i] = Completion(
                action,
                self.actions.kind(action),
                t - self._start[i],
                self._seen_blocked[i],
                out.reward_type,
                out.step,
                t - self._last_query[i],
                out.reward_type != RewardType.INVALID,
            )
            if out.reward_type == RewardType.INVALID:
                self._invalid[i] += 1
            elif out.reward_type == RewardType.DELIVER:
                self.deliveries.append(t)
        for i, action in enumerate(self._action):
            # Still running at the end: counted invalid as the built-in line counts it, when
            # it was started (by our rules, as the twin has not said).
            if action >= 0 and i not in self._final and not self._valid[i]:
                self._invalid[i] += 1
        if e.blocked_seconds is not None:
            self._given_blocked = e.blocked_seconds
        if e.destroyed is not None:
            self.destroyed = e.destroyed
        self.time = t
        self.finished = e.finished
        self._mode = _OVER
        self._opening = self._new_opening
        self._replay.clear()
        self._quota_used()
        more = self.link.finish(e.episode)
        hours = t / 3600.0
        e.reply(Ended(e.episode, e.finished / hours if hours > 0 else 0.0, more))

    def _quota_used(self) -> None:
        if self.episodes_left is not None:
            self.episodes_left -= 1

    def _drop(self) -> None:
        self.dropped = True
        self._mode = _OVER
        self._replay.clear()

    # ---- parking ------------------------------------------------------------------------
    def _park(self) -> None:
        op = self._opening
        if op is None:  # no episode yet: the layout's start, every loader at its request
            n = self.n_stations
            loaders = tuple(LoaderStatus(s, IDLE, s, False, -1) for s in self.layout.start_stations)
            op = _Opening(0.0, LineState(loaders, (EMPTY,) * n, 0), list(range(self.n_loaders)))
        self._set_state(op.state, op.time)
        self._virtual = deque(op.loaders)
        self._replay.clear()
        self._mode = _PARKED

    def _set_state(self, st: LineState, t: float) -> None:
        self.time = t
        self.machine = list(st.machines)
        self.ci_count = st.queue
        for j, ls in enumerate(st.loaders):
            self._pos[j], self._kind[j], self._blocked[j] = ls.station, ls.kind, ls.blocked
            self._grip[j], self._end_given[j] = ls.gripper, ls.action_end
            if ls.target >= 0:
                self._target[j] = ls.target
            self._last_query[j] = self._start[j] = t

    def _next_virtual(self) -> int:
        if not self._virtual:
            self._mode = _OVER
            return -1
        i = self._virtual.popleft()
        self._kind[i] = IDLE
        self.completion[i] = FIRST_REQUEST
        self._requesting = i
        return i

    def _virtual_state(self) -> LineState:
        """The mirror as a STATE (what a replayed decision was taken on)."""
        loaders = tuple(
            LoaderStatus(
                self._pos[j],
                self._kind[j],
                self._target[j] if self._kind[j] == DRIVE else -1,
                self._blocked[j],
                self._grip[j],
                self._end_given[j],
            )
            for j in range(self.n_loaders)
        )
        return LineState(loaders, tuple(self.machine), self.ci_count)

    # ------------------------------------------------------------------ decisions
    def apply(self, i: int, action: int) -> None:
        """The decision for the requesting loader ``i``: the answer to the twin's query."""
        n = self.actions.n
        if type(i) is not int or not 0 <= i < self.n_loaders:
            i = index_of(i, self.n_loaders, "loader")
        if type(action) is not int or not 0 <= action < n:
            action = index_of(action, n, "action")
        if i != self._requesting:
            raise RuntimeError(f"loader {i} has no open request")
        if self._mode == _PARKED:
            # Replayed where the twin's opening matches (the state the decision was taken on).
            self._replay.append((i, _decision_key(self._virtual_state()), self.time, action))
        self._requesting = -1
        valid = self.is_valid(i, action)
        kind = self.actions.kind(action)
        self._counts[i][kind] += 1
        self._action[i] = action
        self._valid[i] = valid
        self._start[i] = self.time
        self._start_pos[i] = self._pos[i]
        self._kind[i] = kind
        if kind == DRIVE and valid:
            self._target[i] = action
        self._end_given[i] = None
        q = self._query
        self._query = None
        if q is not None:
            self.link.answered(i)
            self._last_contact = _time.monotonic()
            q.reply(Decision(action, self._names[action]))

    def pending_completion(self, i: int) -> Completion | None:
        """At the end: loader i's action that completed exactly there (the twin's
        ``final_outcomes``), else None."""
        return self._final.get(index_of(i, self.n_loaders, "loader"))

    def stats(self) -> ExternalLineStats:
        blocked = list(self._blocked_total)
        for j, b in enumerate(self._blocked):
            if b:
                blocked[j] += self.time - self._blocked_since[j]
        if self._given_blocked is not None:
            blocked = list(self._given_blocked)
        in_machines = sum(1 for s in self.machine if s != EMPTY)
        in_grippers = sum(1 for g in self._grip if g >= 0)
        return ExternalLineStats(
            sim_time=self.time,
            arrived=self.finished + self.destroyed + self.ci_count + in_machines + in_grippers,
            finished=self.finished,
            destroyed=self.destroyed,
            queued=self.ci_count,
            in_machines=in_machines,
            in_grippers=in_grippers,
            actions=[dict(zip(_KIND_NAMES, c, strict=True)) for c in self._counts],
            invalid=list(self._invalid),
            blocked_time=blocked,
            deliveries=list(self.deliveries),
            dropped=self.dropped,
        )

    # ------------------------------------------------------------------ read API
    def loader_pos(self, i: int) -> int:
        return self._pos[i]

    def loader_kind(self, i: int) -> Kind:
        return self._kind[i]

    def loader_target(self, i: int) -> int:
        return self._target[i]

    def loader_blocked(self, i: int) -> bool:
        return self._blocked[i]

    def blocked_by(self, i: int) -> int:
        """A blocked loader waits for the neighbour in its drive's direction (the track allows
        no other); -1 if it is not blocked."""
        if not self._blocked[i]:
            return -1
        j = i + (1 if self._target[i] > self._pos[i] else -1)
        return j if 0 <= j < self.n_loaders else -1

    def is_blocking(self, i: int) -> bool:
        return any(0 <= j < self.n_loaders and self.blocked_by(j) == i for j in (i - 1, i + 1))

    def gripper(self, i: int) -> int:
        return self._grip[i]

    def product(self, station: int) -> int:
        """The one product where a workpiece is (lines with products are refused), else -1."""
        if station == 0:
            return 0 if self.ci_count > 0 else -1
        return 0 if self.machine[station] != EMPTY else -1

    def gripper_product(self, i: int) -> int:
        return 0 if self._grip[i] >= 0 else -1

    def occupied(self, i: int) -> tuple[int, int]:
        """Standing: its station. Driving: its station to its target, short of the neighbours'
        stations; once a drive from where it was answered has departed (after the drive
        overhead), the stations it has passed since, at the line's nominal passing times
        (:meth:`LineLayout.leg`), are left behind, as on the built-in line (the twin does not
        say how far it has come)."""
        pos = self._pos[i]
        if self._kind[i] != DRIVE or self._blocked[i] or not self._valid[i]:
            return pos, pos
        target = self._target[i]
        if target > pos:
            right = i + 1
            stop = max(min(target, self._pos[right] - 1) if right < self.n_loaders else target, pos)
        else:
            left = i - 1
            stop = min(max(target, self._pos[left] + 1) if left >= 0 else target, pos)
        entering = self._entering(i, pos, stop)
        return (entering, stop) if stop >= pos else (stop, entering)

    def _entering(self, i: int, pos: int, stop: int) -> int:
        """The station loader ``i``'s drive from ``pos`` towards ``stop`` enters now: the first
        ahead not yet passed (strictly); ``pos`` itself before it departs. A drive that went on
        from a stop on the way (at ``pos``, not where it was answered) departed its stop when
        the twin's planned end says, if it sent one; else its progress is unknown (``pos``)."""
        if stop == pos:
            return pos
        leg = self.layout.leg(pos, stop)
        if self._start_pos[i] == pos:
            departs = self._start[i] + self._episode_config.drive_overhead
        elif self._end_given[i] is not None and stop == self._target[i]:
            departs = self._end_given[i] - leg[stop]
        else:
            return pos
        if self.time < departs:
            return pos
        d = 1 if stop > pos else -1
        x = pos + d
        while x != stop and departs + leg[x] <= self.time:
            x += d
        return x

    def action_end(self, i: int) -> float:
        """The twin's planned end if it sent one; else from the answered action's start and
        the line's nominal times (a drive at full speed from where it started)."""
        now = self.time
        kind = self._kind[i]
        if kind == IDLE:
            return now
        given = self._end_given[i]
        if given is not None:
            return given
        cfg = self._episode_config
        start = self._start[i]
        if kind == WAIT:
            return start + cfg.wait_timeout
        if kind == LOAD:
            return start + cfg.load_time
        if kind == UNLOAD:
            return start + cfg.unload_time
        action = self._action[i]
        if action < 0:  # a drive we did not start (a parked state): no plan known
            return now
        travel = self.travel_time(self._start_pos[i], action)
        if not self._valid[i]:
            return start + max(cfg.drive_overhead + travel, cfg.idle_time)
        if self._blocked[i]:
            return now + cfg.drive_overhead + self.travel_time(self._pos[i], self._target[i])
        return start + cfg.drive_overhead + travel

    def travel_time(self, a: int, b: int) -> float:
        return self.layout.travel_time(a, b)

    def is_valid(self, i: int, action: int) -> bool:
        """The built-in line's rule on the mirrored state (a twin may judge otherwise and
        report ``invalid``)."""
        n = self.n_stations
        pos = self._pos[i]
        lo, hi = self.areas[i]
        if action < n:
            return action != pos and lo <= action <= hi
        g = self._grip[i]
        if action == n:
            if g >= 0:
                return False
            if pos == 0:
                return self.ci_count > 0
            return pos < n - 1 and self.machine[pos] == FINISHED
        if action == n + 1:
            if g < 0:
                return False
            if pos == n - 1:
                return g == self.n_steps
            return 0 < pos < n - 1 and self.station_step[pos] == g and self.machine[pos] == EMPTY
        return action == n + 2


def _decision_key(state: LineState) -> LineState:
    """What a replayed decision must match: the STATE without the planned times (the parked
    opening cannot know the twin's plans for the actions it just started)."""
    loaders = tuple(
        LoaderStatus(ls.station, ls.kind, ls.target if ls.kind == DRIVE else -1, ls.blocked,
                     ls.gripper)
        for ls in state.loaders
    )  # fmt: skip
    return LineState(loaders, state.machines, state.queue)


def final_outcomes(reader: StateReader, items: Iterable[Mapping[str, Any]]) -> tuple[Outcome, ...]:
    """``sim_end``'s ``final_outcomes`` as :class:`Outcome` tuples, checked."""
    out = []
    seen: set[int] = set()
    for k, item in enumerate(items):
        where = f"final_outcomes.{k}"
        i = reader.loader(int(item["loader"]), f"{where}.loader")
        if i in seen:
            raise InvalidRequestError(f"{where}.loader: loader {i} is listed twice")
        seen.add(i)
        reward, step = reader.outcome(item["last_outcome"], item.get("last_step"), where)
        out.append(Outcome(i, reward, step))
    return tuple(out)
