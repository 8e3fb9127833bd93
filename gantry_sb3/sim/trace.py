"""Event traces of an episode: written as JSON Lines while the line runs, read back as a stream.

A :class:`TraceWriter` is the line's optional observer (``line.trace = writer``): the built-in
:class:`~gantry_sb3.sim.line.Line` calls its hooks (the :class:`LineTracer` protocol) at every
action start and end, motion, block and release, machine change and arrival; with
``line.trace = None`` (the default) each hook is one attribute test. The writer formats every
event as one line and writes it at once, so an episode of any length needs no trace in memory.
:func:`record_episode` runs one traced episode; :class:`TraceReader` streams a trace back with
its events checked; :func:`trace_stats` recomputes the episode's :class:`LineStats` from the
trace alone; :func:`read_timeline` turns a trace (or a time window of it) into the intervals
that the Gantt chart and the replay draw. The schema is in docs/trace.md.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from gantry_sb3.sim.backend import Controller, LineBackend, LineStats, MachineState, RewardType

FORMAT = "gantry-sb3-trace"
VERSION = 1

KINDS = ("drive", "load", "unload", "wait")  # by Kind value, as LineStats.actions counts them
STATES = ("empty", "processing", "finished", "failed")  # by MachineState value
CAUSES = ("loaded", "unloaded", "processed", "failed", "repaired")  # of a machine event
# By RewardType value; "running": the action had not ended when the episode did.
OUTCOMES = ("none", "loaded", "unloaded", "delivered", "waited_blocking", "invalid", "running")
EVENT_TYPES = ("action", "move", "block", "unblock", "machine", "arrival")

# The shortest text that reads back as the same float; for numpy floats too, whose repr is not.
_r = float.__repr__
_LOADED, _UNLOADED, _DELIVERED = RewardType.LOAD, RewardType.UNLOAD, RewardType.DELIVER
_EMPTY, _PROCESSING, _FINISHED, _FAILED = MachineState


class LineTracer(Protocol):
    """The hooks a line calls on its observer, all at simulated time ``t`` (never decreasing)."""

    def start(self, t: float, loader: int, action: int, pos: int, valid: bool) -> None:
        """Loader starts global action ``action`` standing at station ``pos``."""

    def end(self, t: float, loader: int, kind: int, outcome: int, pos: int, part: int) -> None:
        """Its action of :class:`Kind` ``kind`` completed at ``pos`` with :class:`RewardType`
        ``outcome``; ``part`` is the workpiece in its gripper afterwards (-1 none)."""

    def move(self, t: float, loader: int, frm: int, to: int, depart: float, arrive: float) -> None:
        """A motion from station ``frm`` to ``to``, leaving at ``depart`` and arriving at ``arrive``."""

    def block(self, t: float, loader: int, at: int, by: int) -> None:
        """Loader stands blocked at station ``at`` in front of loader ``by``."""

    def unblock(self, t: float, loader: int) -> None: ...

    def machine(self, t: float, station: int, state: int) -> None:
        """A machine finished (FINISHED), failed (FAILED) or was repaired, scrapping its part (EMPTY)."""

    def arrival(self, t: float, part: int) -> None:
        """Workpiece ``part`` arrived at Conveyor_In."""


class TraceError(ValueError):
    """A trace file that cannot be read: missing, not JSON Lines, not a trace, or cut short."""


def _json(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"))


class _TimeTexts(dict):
    """float -> its JSON text, remembered: a time recurs in several events (an action's end is
    the next one's start, a motion's arrival its end), and the float's repr is most of an
    event's cost. Cleared when large, so it stays small."""

    def __missing__(self, t: float) -> str:
        if len(self) >= 256:
            self.clear()
        text = self[t] = _r(t)
        return text


class TraceWriter:
    """Writes one episode's events to ``stream`` as they happen (see the module docstring).

    Attach it to a freshly reset line (``line.trace = writer``) before the first request, and
    call :meth:`close` at the horizon. It keeps only what the next event needs of the ones
    before (per loader: blocked since, blocked in the current action, the part held; per
    station: the part in the machine; a few recent times' texts): its memory does not grow
    with the episode.
    """

    __slots__ = (
        "_block_since",
        "_blocked",
        "_head",
        "_heads",
        "_held",
        "_in_machine",
        "_is_blocked",
        "_machine_texts",
        "_move_texts",
        "_n",
        "_started",
        "_tails",
        "_tx",
        "_write",
        "closed",
    )

    def __init__(self, stream: IO[str], line: LineBackend, **meta: Any) -> None:
        layout = line.layout
        cfg = layout.config
        n_loaders = layout.n_loaders
        self._n = layout.n_stations
        self._write = stream.write
        self._tx = _TimeTexts()
        # An event's text between its times depends on a few small integers (loader, action,
        # station, outcome): each is built once per combination, so bounded by the layout.
        self._heads: dict[tuple[int, int, int, bool], str] = {}
        self._tails: dict[tuple[int, int], str] = {}
        self._machine_texts: dict[tuple[int, int, int], str] = {}
        self._move_texts: dict[tuple[int, int, int], str] = {}
        self._head: list[str | None] = [None] * n_loaders  # the running action's text, or None
        self._started = [0.0] * n_loaders  # its start
        self._block_since = [0.0] * n_loaders
        self._is_blocked = [False] * n_loaders
        self._blocked = [0.0] * n_loaders  # seconds blocked in the running action
        self._held = [-1] * n_loaders
        self._in_machine = [-1] * layout.n_stations
        self.closed = False
        header = {
            "t": 0.0,
            "ev": "header",
            "format": FORMAT,
            "version": VERSION,
            "stations": layout.station_names,
            "station_step": layout.station_step,
            "position": layout.position,
            "steps": layout.n_steps,
            "areas": [list(a) for a in layout.areas],
            "start_stations": layout.start_stations,
            "load_time": cfg.load_time,
            "unload_time": cfg.unload_time,
            "drive_overhead": cfg.drive_overhead,
            **meta,
        }
        self._write(_json(header) + "\n")

    # ---- the line's hooks (LineTracer) ---------------------------------------------------
    # One "action" line per action, written when it ends (at ``close`` for the ones still
    # running): a start only notes what the line will need.
    def start(self, t: float, loader: int, action: int, pos: int, valid: bool) -> None:
        key = (loader, action, pos, valid)
        head = self._heads.get(key)
        if head is None:
            n = self._n
            kind, to = ("drive", action) if action < n else (KINDS[action - n + 1], pos)
            head = self._heads[key] = (
                f',"ev":"action","loader":{loader},"kind":"{kind}","action":{action},'
                f'"from":{pos},"to":{to},"valid":{"true" if valid else "false"},"start":'
            )
        self._head[loader] = head
        self._started[loader] = t
        self._blocked[loader] = 0.0

    def end(self, t: float, loader: int, kind: int, outcome: int, pos: int, part: int) -> None:
        tx = self._tx
        tt = tx[t]
        after = ""
        if outcome == _LOADED:
            self._held[loader] = part
            if pos > 0:  # picked up from a machine, which is empty now
                self._in_machine[pos] = -1
                after = f'{{"t":{tt}{self._machine_text(pos, _EMPTY, 0)}{part}}}\n'
        elif outcome in (_UNLOADED, _DELIVERED):
            part = self._held[loader]
            self._held[loader] = -1
            if outcome == _UNLOADED:  # the machine starts processing the part at once
                self._in_machine[pos] = part
                after = f'{{"t":{tt}{self._machine_text(pos, _PROCESSING, 1)}{part}}}\n'
        else:
            part = -1
        key = (pos, outcome)
        tail = self._tails.get(key)
        if tail is None:
            tail = self._tails[key] = f',"at":{pos},"outcome":"{OUTCOMES[outcome]}","blocked":'
        blocked = self._blocked[loader]
        self._write(
            f'{{"t":{tt}{self._head[loader]}{tx[self._started[loader]]}{tail}'
            f'{_r(blocked) if blocked else "0.0"},"part":{part if part >= 0 else "null"}}}\n'
            f"{after}"
        )
        self._head[loader] = None

    def _machine_text(self, station: int, state: int, cause: int) -> str:
        key = (station, state, cause)
        rest = self._machine_texts.get(key)
        if rest is None:
            rest = self._machine_texts[key] = (
                f',"ev":"machine","station":{station},"state":"{STATES[state]}",'
                f'"cause":"{CAUSES[cause]}","part":'
            )
        return rest

    def move(self, t: float, loader: int, frm: int, to: int, depart: float, arrive: float) -> None:
        tx = self._tx
        key = (loader, frm, to)
        rest = self._move_texts.get(key)
        if rest is None:
            rest = self._move_texts[key] = f',"ev":"move","loader":{loader},"from":{frm},"to":{to},'
        self._write(f'{{"t":{tx[t]}{rest}"depart":{tx[depart]},"arrive":{tx[arrive]}}}\n')

    def block(self, t: float, loader: int, at: int, by: int) -> None:
        self._block_since[loader] = t
        self._is_blocked[loader] = True
        self._write(f'{{"t":{self._tx[t]},"ev":"block","loader":{loader},"at":{at},"by":{by}}}\n')

    def unblock(self, t: float, loader: int) -> None:
        self._blocked[loader] += t - self._block_since[loader]
        self._is_blocked[loader] = False
        self._write(f'{{"t":{self._tx[t]},"ev":"unblock","loader":{loader}}}\n')

    def machine(self, t: float, station: int, state: int) -> None:
        part = self._in_machine[station]
        if state == _EMPTY:  # repaired: the part is scrapped
            self._in_machine[station] = -1
        cause = 2 if state == _FINISHED else 3 if state == _FAILED else 4
        self._write(
            f'{{"t":{self._tx[t]}{self._machine_text(station, state, cause)}'
            f"{part if part >= 0 else 'null'}}}\n"
        )

    def arrival(self, t: float, part: int) -> None:
        self._write(f'{{"t":{self._tx[t]},"ev":"arrival","part":{part}}}\n')

    # ---- end of the episode --------------------------------------------------------------
    def close(self, t: float) -> None:
        """The episode ended at ``t`` (the line's time at its horizon): the actions still
        running (outcome ``running``, blocked so far), then the last line."""
        if self.closed:
            return
        tt = _r(float(t))
        for i, head in enumerate(self._head):
            if head is not None:
                blocked = self._blocked[i] + (
                    t - self._block_since[i] if self._is_blocked[i] else 0.0
                )
                self._write(
                    f'{{"t":{tt}{head}{_r(self._started[i])},"at":null,"outcome":"running",'
                    f'"blocked":{_r(float(blocked))},"part":null}}\n'
                )
        self._write(f'{{"t":{tt},"ev":"episode_end"}}\n')
        self.closed = True


def record_episode(
    line: LineBackend,
    controller: Controller,
    until: float,
    path: str | os.PathLike[str],
    seed: int | None = None,
    **meta: Any,
) -> LineStats:
    """Reset ``line`` (to ``seed``), run one episode to ``until`` with ``controller`` for every
    loader while writing its trace to ``path``, and return its statistics.

    ``meta`` goes into the header (policy, source, ...); the seed and the horizon always do. The
    file is written to a temporary name beside ``path`` and renamed into place at the end, so an
    interrupted run leaves no half trace under the name asked for.
    """
    from gantry_sb3.sim.episode import run_episode

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    line.reset(seed)
    try:
        with open(tmp, "w", encoding="utf-8", buffering=1 << 16) as f:
            writer = TraceWriter(f, line, seed=seed, until=float(until), **meta)
            line.trace = writer  # type: ignore[attr-defined]  # the built-in line's hook
            try:
                stats = run_episode(line, controller, until)
            finally:
                line.trace = None  # type: ignore[attr-defined]
            writer.close(line.time)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return stats


# ------------------------------------------------------------------------------ reading
@dataclass(frozen=True)
class TraceHeader:
    """The first line of a trace: the line's layout and what the episode was."""

    stations: list[str]
    station_step: list[int]
    position: list[float]
    steps: int
    areas: list[tuple[int, int]]
    start_stations: list[int]
    load_time: float
    unload_time: float
    drive_overhead: float
    until: float
    seed: int | None
    meta: dict[str, Any] = field(default_factory=dict)  # everything else: policy, source, ...

    @property
    def n_stations(self) -> int:
        return len(self.stations)

    @property
    def n_loaders(self) -> int:
        return len(self.areas)

    @property
    def machines(self) -> list[int]:
        """The work stations (machines), between the two conveyors."""
        return list(range(1, self.n_stations - 1))

    @property
    def label(self) -> str:
        return str(self.meta.get("policy", "trace"))


_HEADER_KEYS = ("stations", "station_step", "position", "steps", "areas", "start_stations")
_NUMBER = (int, float)
# Required keys per event type and what they hold: "loader", "station" (an index, checked
# against the header; "place": a station or null), "part" (an integer or null), "int", "time"
# (a number), "bool", "kind"/"state"/"outcome"/"cause" (a name).
_FIELDS: dict[str, dict[str, str]] = {
    "action": {"loader": "loader", "kind": "kind", "action": "int", "from": "station",
               "to": "station", "valid": "bool", "start": "time", "at": "place",
               "outcome": "outcome", "blocked": "time", "part": "part"},
    "move": {"loader": "loader", "from": "station", "to": "station", "depart": "time",
             "arrive": "time"},
    "block": {"loader": "loader", "at": "station", "by": "loader"},
    "unblock": {"loader": "loader"},
    "machine": {"station": "station", "state": "state", "cause": "cause", "part": "part"},
    "arrival": {"part": "int"},
}  # fmt: skip
_NAMES = {"kind": KINDS, "state": STATES, "outcome": OUTCOMES, "cause": CAUSES}


class TraceReader:
    """Streams a trace file: the header at once, then the events one by one, each checked.

    Iterate it once; at the end :attr:`end_time` is the episode's end. Every problem (no such
    file, a line that is not JSON, an unknown event, a missing field, an index out of range, time
    going back, no ``episode_end`` line) raises :class:`TraceError` naming the file and line.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise TraceError(f"trace {self.path} is a directory, not a file")
        try:
            self._file: IO[str] = open(self.path, encoding="utf-8")  # noqa: SIM115 - closed by close()
        except FileNotFoundError:
            raise TraceError(f"trace {self.path} does not exist") from None
        except OSError as exc:
            raise TraceError(f"trace {self.path} cannot be read: {exc.strerror or exc}") from None
        self._lineno = 0
        self.end_time: float | None = None
        self.events = 0
        try:
            self.header = self._read_header()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> TraceReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    def _fail(self, message: str) -> TraceError:
        return TraceError(f"trace {self.path} line {self._lineno}: {message}")

    def _next_line(self) -> str | None:
        try:
            text = self._file.readline()
        except UnicodeDecodeError:
            self._lineno += 1
            raise self._fail("is not UTF-8 text") from None
        if not text:
            return None
        self._lineno += 1
        return text

    def _parse(self, text: str) -> dict[str, Any]:
        try:
            obj = json.loads(text)
        except ValueError:
            raise self._fail(f"is not JSON: {text[:60].strip()!r}") from None
        if not isinstance(obj, dict):
            raise self._fail("is not a JSON object")
        return obj

    def _read_header(self) -> TraceHeader:
        text = self._next_line()
        if text is None:
            raise TraceError(f"trace {self.path} is empty")
        try:
            obj = json.loads(text)
        except ValueError:
            obj = None
        if not isinstance(obj, dict) or obj.get("ev") != "header" or obj.get("format") != FORMAT:
            raise TraceError(
                f"trace {self.path} is not a {FORMAT} file (its first line is no header)"
            )
        if obj.get("version") != VERSION:
            raise self._fail(f"trace version {obj.get('version')!r}; this reader knows {VERSION}")
        missing = [k for k in _HEADER_KEYS if k not in obj]
        if missing:
            raise self._fail(f"header lacks {', '.join(missing)}")
        try:
            stations = [str(s) for s in obj["stations"]]
            n = len(stations)
            areas = [(int(lo), int(hi)) for lo, hi in obj["areas"]]
            header = TraceHeader(
                stations=stations,
                station_step=[int(k) for k in obj["station_step"]],
                position=[float(x) for x in obj["position"]],
                steps=int(obj["steps"]),
                areas=areas,
                start_stations=[int(s) for s in obj["start_stations"]],
                load_time=float(obj.get("load_time", 0.0)),
                unload_time=float(obj.get("unload_time", 0.0)),
                drive_overhead=float(obj.get("drive_overhead", 0.0)),
                until=float(obj.get("until", math.inf)),
                seed=obj.get("seed"),
                meta={k: v for k, v in obj.items() if k not in _KNOWN_HEADER},
            )
        except (TypeError, ValueError) as exc:
            raise self._fail(f"header is malformed ({exc})") from None
        if n < 3 or len(header.station_step) != n or len(header.position) != n:
            raise self._fail("header's stations, station_step and position differ in length")
        if not areas or len(header.start_stations) != len(areas):
            raise self._fail("header's areas and start_stations differ in length")
        return header

    def __iter__(self) -> Iterator[dict[str, Any]]:
        n_loaders = self.header.n_loaders
        n_stations = self.header.n_stations
        last = 0.0
        while True:
            text = self._next_line()
            if text is None:
                raise TraceError(
                    f"trace {self.path} ends after line {self._lineno} without its "
                    "episode_end line (cut short?)"
                )
            if not text.strip():
                continue
            ev = self._parse(text)
            kind = ev.get("ev")
            t = ev.get("t")
            if not isinstance(t, _NUMBER) or isinstance(t, bool) or not math.isfinite(t):
                raise self._fail(f"event without a finite time 't': {text[:60].strip()!r}")
            if t < last:
                raise self._fail(f"time goes back from {last} to {t}")
            last = t
            if kind == "episode_end":
                self.end_time = float(t)
                if self._next_line() not in (None, "\n"):
                    raise self._fail("content after the episode_end line")
                return
            spec = _FIELDS.get(kind)  # type: ignore[arg-type]
            if spec is None:
                raise self._fail(f"unknown event type {kind!r}")
            for key, what in spec.items():
                if key not in ev:
                    raise self._fail(f"{kind} event lacks {key!r}")
                value = ev[key]
                if what in ("loader", "station", "place", "int", "part"):
                    if value is None and what in ("part", "place"):
                        continue
                    if type(value) is not int:
                        raise self._fail(f"{kind} event: {key} is not an integer: {value!r}")
                    size = n_loaders if what == "loader" else n_stations
                    if what in ("loader", "station", "place") and not 0 <= value < size:
                        raise self._fail(f"{kind} event: {key} {value} out of range 0..{size - 1}")
                elif what == "time":
                    if not isinstance(value, _NUMBER) or isinstance(value, bool):
                        raise self._fail(f"{kind} event: {key} is not a number: {value!r}")
                elif what == "bool":
                    if not isinstance(value, bool):
                        raise self._fail(f"{kind} event: {key} is not true/false: {value!r}")
                elif value not in _NAMES[what]:
                    raise self._fail(f"{kind} event: unknown {key} {value!r}")
            self.events += 1
            yield ev


_KNOWN_HEADER = frozenset(
    ("t", "ev", "format", "version", *_HEADER_KEYS, "load_time", "unload_time", "drive_overhead",
     "until", "seed")
)  # fmt: skip


def trace_stats(path: str | os.PathLike[str]) -> LineStats:
    """The episode's statistics recomputed from its trace alone (what ``Line.stats()`` said)."""
    with TraceReader(path) as reader:
        header = reader.header
        n = header.n_loaders
        out_station = header.n_stations - 1
        counts = [[0] * len(KINDS) for _ in range(n)]
        invalid = [0] * n
        blocked_total = [0.0] * n
        blocked_since: list[float | None] = [None] * n
        holding = [False] * n
        arrived = destroyed = taken_in = in_machines = 0
        deliveries: list[float] = []
        for ev in reader:
            kind = ev["ev"]
            if kind == "action":
                i = ev["loader"]
                counts[i][KINDS.index(ev["kind"])] += 1
                if not ev["valid"]:
                    invalid[i] += 1
                outcome = ev["outcome"]
                if outcome == "loaded":
                    holding[i] = True
                    if ev["at"] == 0:
                        taken_in += 1
                elif outcome == "unloaded":
                    holding[i] = False
                    in_machines += 1
                elif outcome == "delivered":
                    holding[i] = False
                    if ev["at"] != out_station:
                        raise reader._fail("delivery away from Conveyor_Out")
                    deliveries.append(float(ev["t"]))
            elif kind == "machine":
                if ev["state"] == "empty":
                    in_machines -= 1
                    if ev["cause"] == "repaired":
                        destroyed += 1
            elif kind == "block":
                blocked_since[ev["loader"]] = ev["t"]
            elif kind == "unblock":
                i = ev["loader"]
                since = blocked_since[i]
                if since is None:
                    raise reader._fail(f"loader {i} released without being blocked")
                blocked_total[i] += ev["t"] - since  # the line's own sum, in its own order
                blocked_since[i] = None
            elif kind == "arrival":
                arrived += 1
        now = reader.end_time
        assert now is not None  # the reader raised otherwise
    return LineStats(
        sim_time=now,
        arrived=arrived,
        finished=len(deliveries),
        destroyed=destroyed,
        queued=arrived - taken_in,
        in_machines=in_machines,
        in_grippers=sum(holding),
        actions=[dict(zip(KINDS, c, strict=True)) for c in counts],
        invalid=invalid,
        blocked_time=[
            total + (now - since if since is not None else 0.0)
            for total, since in zip(blocked_total, blocked_since, strict=True)
        ],
        deliveries=deliveries,
    )


# ------------------------------------------------------------------------------ timelines
@dataclass
class LoaderTimeline:
    """One loader's episode as intervals: (start, end, kind, valid) actions, (start, end)
    blocked spells, (depart, arrive, from, to) motions, (time, part or -1) gripper changes."""

    actions: list[tuple[float, float, str, bool]] = field(default_factory=list)
    blocked: list[tuple[float, float]] = field(default_factory=list)
    moves: list[tuple[float, float, int, int]] = field(default_factory=list)
    gripper: list[tuple[float, int]] = field(default_factory=list)


@dataclass
class Timeline:
    """A trace as intervals for drawing, limited to a time window ``[start, end]``."""

    header: TraceHeader
    start: float
    end: float
    episode_end: float
    loaders: list[LoaderTimeline]
    machines: dict[int, list[tuple[float, float, str]]]  # station -> (start, end, state)
    deliveries: list[float]  # in the window
    delivered_total: int  # over the whole episode
    arrivals: list[float]  # in the window
    queue: list[tuple[float, int]]  # (time, workpieces at Conveyor_In) changes in the window


def read_timeline(
    path: str | os.PathLike[str], start: float = 0.0, end: float | None = None
) -> Timeline:
    """The trace's intervals that overlap ``[start, end]`` (default: the whole episode),
    clipped to it. Streams the file: only the window is kept."""
    with TraceReader(path) as reader:
        header = reader.header
        hi = math.inf if end is None else end
        loaders = [LoaderTimeline() for _ in range(header.n_loaders)]
        machines: dict[int, list[tuple[float, float, str]]] = {s: [] for s in header.machines}
        open_block: list[float | None] = [None] * header.n_loaders
        state_since: dict[int, tuple[float, str]] = {s: (0.0, "empty") for s in header.machines}
        deliveries: list[float] = []
        arrivals: list[float] = []
        queue: list[tuple[float, int]] = []
        queued = delivered = 0

        def keep(t0: float, t1: float) -> bool:
            return t1 >= start and t0 <= hi and (t1 > t0 or start <= t0 <= hi)

        for ev in reader:
            kind = ev["ev"]
            t = float(ev["t"])
            if kind == "action":
                i = ev["loader"]
                t0 = float(ev["start"])
                if keep(t0, t):
                    loaders[i].actions.append((max(t0, start), min(t, hi), ev["kind"], ev["valid"]))
                outcome = ev["outcome"]
                if outcome in ("loaded", "unloaded", "delivered"):
                    held = ev["part"] if outcome == "loaded" else -1
                    if t <= hi:
                        loaders[i].gripper.append((t, -1 if held is None else held))
                    if outcome == "loaded" and ev["at"] == 0:
                        queued -= 1
                        if start <= t <= hi:
                            queue.append((t, queued))
                    if outcome == "delivered":
                        delivered += 1
                        if start <= t <= hi:
                            deliveries.append(t)
            elif kind == "move":
                depart, arrive = float(ev["depart"]), float(ev["arrive"])
                if keep(depart, arrive):
                    loaders[ev["loader"]].moves.append((depart, arrive, ev["from"], ev["to"]))
            elif kind == "block":
                open_block[ev["loader"]] = t
            elif kind == "unblock":
                i = ev["loader"]
                t0 = open_block[i]
                if t0 is not None and keep(t0, t):
                    loaders[i].blocked.append((max(t0, start), min(t, hi)))
                open_block[i] = None
            elif kind == "machine":
                s = ev["station"]
                if s in state_since:
                    t0, state = state_since[s]
                    if state != "empty" and keep(t0, t) and t > t0:
                        machines[s].append((max(t0, start), min(t, hi), state))
                    state_since[s] = (t, ev["state"])
            elif kind == "arrival":
                queued += 1
                if start <= t <= hi:
                    arrivals.append(t)
                    queue.append((t, queued))
        episode_end = reader.end_time
        assert episode_end is not None
    stop = min(hi, episode_end)
    # What is still going on at the episode's end is drawn up to it (running actions are in
    # the trace, ended there).
    for i, t0 in enumerate(open_block):
        if t0 is not None and keep(t0, episode_end):
            loaders[i].blocked.append((max(t0, start), stop))
    for s, (t0, state) in state_since.items():
        if state != "empty" and keep(t0, episode_end) and episode_end > t0:
            machines[s].append((max(t0, start), stop, state))
    return Timeline(
        header=header,
        start=start,
        end=stop,
        episode_end=episode_end,
        loaders=loaders,
        machines=machines,
        deliveries=deliveries,
        delivered_total=delivered,
        arrivals=arrivals,
        queue=queue,
    )
