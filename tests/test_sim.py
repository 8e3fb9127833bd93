"""Tests of the event-driven line simulator (``gantry_sb3.sim``).

Two kinds of tests:

* property-based (hypothesis): random line shapes driven by random decisions, legal and
  illegal, with the simulator's invariants checked after every single event and decision;
* known values: hand-computed timings and outcomes of short scripted episodes.

Station indices of the default 3x2 line: 0 Conveyor_In, 1..6 Station_A..F, 7 Conveyor_Out;
cumulative track positions 0, 1.5, 2.75, 4.5, 5.75, 7.5, 8.75, 10.75 seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from gantry_sb3.config.files import load_line_config
from gantry_sb3.sim import (
    Completion,
    FailureConfig,
    FifoController,
    HeuristicController,
    Kind,
    Line,
    LineBackend,
    LineConfig,
    LoaderConfig,
    MachineState,
    RandomController,
    RewardType,
    make_line,
    run_episode,
)
from gantry_sb3.sim.backend import FIRST_REQUEST, LineStats
from gantry_sb3.sim.line import EMPTY, FAILED, FINISHED, PROCESSING

CI, A, B, C, D, E, F, OUT = range(8)  # stations of the default 3x2 line

PROPERTY_SETTINGS = settings(
    max_examples=80,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# ============================================================================ helpers
def all_stations(**kw) -> LineConfig:
    """The study's "all stations" layout: loader 0 Conveyor_In..Station_F, loader 1 Station_A..Out."""
    starts = kw.pop("starts", (None, None))
    return LineConfig(
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_F"), start=starts[0]),
            LoaderConfig(area=("Station_A", "Conveyor_Out"), start=starts[1]),
        ],
        **kw,
    )


def restricted(**kw) -> LineConfig:
    """The default layout (loader 0 Conveyor_In..Station_D, loader 1 Station_C..Out)."""
    starts = kw.pop("starts", (None, None))
    return LineConfig(
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_D"), start=starts[0]),
            LoaderConfig(area=("Station_C", "Conveyor_Out"), start=starts[1]),
        ],
        **kw,
    )


def one_loader(**kw) -> LineConfig:
    return LineConfig(loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))], **kw)


def request(line: Line, expected: int, at: float | None = None) -> Completion:
    """Advance to the next request, which must be ``expected`` (at time ``at``, if given)."""
    i = line.next_request()
    assert i == expected, f"expected a request of loader {expected}, got {i} at t={line.time}"
    if at is not None:
        assert line.time == pytest.approx(at, abs=1e-9)
    return line.completion[i]


def do(line: Line, action: int, at: float | None = None, loader: int = 0) -> Completion:
    """Single-loader scripting: apply ``action`` and return its completion at the next request."""
    line.apply(loader, action)
    return request(line, loader, at)


def physical_position(line: Line, i: int) -> float:
    """Track coordinate (seconds from Conveyor_In) of loader i right now.

    ``loader_pos`` is the station a moving loader departed from, so it is no position to compare;
    this reconstructs the continuous position from the motion state.
    """
    ld = line._loaders[i]
    position = line.layout.position
    if not ld.moving or line.time <= ld.t_dep:
        return position[ld.pos]
    dist = line.travel_time(ld.pos, ld.stop)
    return position[ld.pos] + ld.dir * min(line.time - ld.t_dep, dist)


def check_state(line: Line, last_time: float) -> float:
    """The invariants that hold after every event and every decision. Returns the time."""
    t = line.time
    assert t >= last_time, f"time went back from {last_time} to {t}"
    s = line.stats()
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed, s
    assert s.in_machines == sum(m != EMPTY for m in line.machine)
    assert line.machine[0] == EMPTY and line.machine[-1] == EMPTY
    assert 0 <= s.queued <= line.config.conveyor_in_capacity
    claims = [line.occupied(i) for i in range(line.n_loaders)]
    for i, (lo, hi) in enumerate(claims):
        area_lo, area_hi = line.areas[i]
        assert area_lo <= lo <= hi <= area_hi, f"t={t}: claim {claims[i]} of loader {i}"
        assert lo <= line.loader_pos(i) <= hi or line._loaders[i].moving
        assert -1 <= line.gripper(i) <= line.n_steps
    for i in range(line.n_loaders - 1):
        assert claims[i][1] < claims[i + 1][0], f"t={t}: claims {claims} overlap"
        p, q = physical_position(line, i), physical_position(line, i + 1)
        assert p < q, f"t={t}: loader {i} at {p} not left of loader {i + 1} at {q}"
    standing = [line.loader_pos(i) for i in range(line.n_loaders) if not line._loaders[i].moving]
    assert standing == sorted(set(standing)), f"t={t}: standing loaders at {standing}"
    return t


def check_settled(line: Line) -> None:
    """At a request (all events of the instant done): a blocked loader's way is really taken."""
    for i in range(line.n_loaders):
        if line.loader_blocked(i):
            j = line.blocked_by(i)
            assert j in (i - 1, i + 1)
            lo, hi = line.occupied(j)
            front = line.loader_pos(i) + (j - i)
            assert lo <= front <= hi, (
                f"t={line.time}: loader {i} blocked by {j}, but station {front} is free ({lo, hi})"
            )


Policy = Callable[[Line, int], int]


@dataclass
class Episode:
    line: Line
    trajectory: list[tuple[float, int, Completion, int]] = field(default_factory=list)
    decisions: int = 0


def run_checked(
    config: LineConfig, seed: int, policy: Policy, until: float, check_events: bool = True
) -> Episode:
    """Run one episode, checking the invariants after every event and decision, and every
    completion against the decision it reports on."""
    line = Line(config, seed)
    ep = Episode(line)
    state = {"t": 0.0, "events": 0}
    # Every action takes positive time; generous bounds on decisions and events catch
    # livelocks (a zero-time loop would otherwise hang the test).
    bound = int(until * line.n_loaders * 20) + 100
    if check_events:
        process = line._process

        def checked_process(ev: tuple[float, int, int, int, int]) -> None:
            process(ev)
            state["t"] = check_state(line, state["t"])
            state["events"] += 1
            assert state["events"] <= 10 * bound, "events without end: livelock?"

        line._process = checked_process  # type: ignore[method-assign]

    cfg = line.config
    n = line.n_stations
    acts = line.actions
    pending: dict[int, tuple[int, float, bool, int, int]] = {}  # loader -> decision made
    invalid = [0] * line.n_loaders
    kinds = [[0, 0, 0, 0] for _ in range(line.n_loaders)]
    while True:
        i = line.next_request(until)
        state["t"] = check_state(line, state["t"])
        check_settled(line)
        if i < 0:
            break
        assert line.loader_kind(i) == Kind.IDLE
        assert not line.loader_blocked(i)
        c = line.completion[i]
        if i not in pending:
            assert c.action == -1 and c.kind == Kind.IDLE
        else:
            a, t0, valid, grip0, pos0 = pending.pop(i)
            assert c.action == a and c.kind == acts.kind(a) and c.valid == valid
            assert c.action_seconds > 0, c
            assert c.action_seconds == line.time - t0 and c.step_seconds == c.action_seconds
            assert (c.reward_type == RewardType.INVALID) == (not valid), c
            assert c.step == -1 or c.reward_type == RewardType.UNLOAD
            g, pos = line.gripper(i), line.loader_pos(i)
            if not valid:
                assert g == grip0 and pos == pos0
                if a < n:
                    want = max(cfg.drive_overhead + line.travel_time(pos0, a), cfg.idle_time)
                    assert c.action_seconds == pytest.approx(want)
                else:
                    want = cfg.load_time if a == acts.load else cfg.unload_time
                    assert c.action_seconds == pytest.approx(want) and not c.blocked
            elif a < n:
                assert c.reward_type == RewardType.NONE and g == grip0
                if pos != a:  # only the deadlock rule ends a drive before its target
                    assert c.blocked and min(pos0, a) <= pos <= max(pos0, a)
            elif a == acts.load:
                assert c.reward_type == RewardType.LOAD and grip0 == -1
                assert g == (0 if pos == 0 else line.station_step[pos] + 1)
                assert c.action_seconds == pytest.approx(cfg.load_time)
            elif a == acts.unload:
                assert g == -1 and c.action_seconds == pytest.approx(cfg.unload_time)
                if pos == n - 1:
                    assert c.reward_type == RewardType.DELIVER and grip0 == line.n_steps
                else:
                    assert c.reward_type == RewardType.UNLOAD
                    assert c.step == line.station_step[pos] == grip0
                    assert line.machine[pos] != EMPTY or line.config.failures.enabled
            else:
                assert c.reward_type in (RewardType.NONE, RewardType.WAIT_BLOCKING)
                assert c.action_seconds <= cfg.wait_timeout + 1e-9 and g == grip0 and pos == pos0
        a = policy(line, i)
        valid = line.is_valid(i, a)
        ep.trajectory.append((line.time, i, c, a))
        pending[i] = (a, line.time, valid, line.gripper(i), line.loader_pos(i))
        invalid[i] += not valid
        kinds[i][int(acts.kind(a))] += 1
        line.apply(i, a)
        state["t"] = check_state(line, state["t"])
        ep.decisions += 1
        assert ep.decisions <= bound, "no end in sight: livelock?"
    assert line.time == until
    s = line.stats()
    assert s.invalid == invalid
    assert [list(k.values()) for k in s.actions] == kinds
    assert s.deliveries == sorted(s.deliveries)
    assert len(s.deliveries) == s.finished
    return ep


def make_policy(mode: str, prefix: list[int], seed: int) -> Policy:
    """Decisions: ``prefix`` first (drawn by hypothesis, so it shrinks), then a seeded RNG.

    any: uniform over the whole global action range (mostly invalid); valid: uniform over the
    valid ones; fifo: the FIFO controller; mix: FIFO with 30 % random, possibly invalid, actions.
    """
    rng = np.random.default_rng(seed)
    fifo = FifoController()
    k = [0]
    fifo_lines: list[LineBackend] = []  # the line the FIFO controller was reset for

    def draw() -> int:
        k[0] += 1
        return prefix[k[0] - 1] if k[0] <= len(prefix) else int(rng.integers(1 << 30))

    def policy(line: Line, i: int) -> int:
        if mode == "any":
            return draw() % line.actions.n
        if mode == "valid":
            valid = [a for a in range(line.actions.n) if line.is_valid(i, a)]
            return valid[draw() % len(valid)]
        if mode == "mix" and draw() % 10 < 3:
            return draw() % line.actions.n
        if not fifo_lines or fifo_lines[0] is not line:
            fifo.reset(line)
            fifo_lines[:] = [line]
        return fifo.decide(line, i)

    return policy


# ============================================================================ strategies
@st.composite
def line_configs(draw: st.DrawFn) -> LineConfig:
    n_loaders = draw(st.integers(1, 3))
    steps = draw(st.integers(1, 5))
    machines = draw(st.lists(st.integers(1, 3), min_size=steps, max_size=steps))
    n = sum(machines) + 2
    # Contiguous, ordered, covering work areas; loader i never reaches the i leftmost stations.
    areas: list[tuple[int, int]] = []
    for i in range(n_loaders):
        if i == 0:
            lo = 0
        else:
            plo, phi = areas[-1]
            lo = draw(st.integers(max(plo, i), min(phi + 1, n - n_loaders + i)))
        if i == n_loaders - 1:
            hi = n - 1
        else:
            hi = draw(st.integers(max(lo, areas[-1][1] if areas else 0), n - n_loaders + i))
        areas.append((lo, hi))
    names = LineConfig(
        steps=steps,
        machines_per_step=machines,
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
    ).station_names
    starts: list[str | None] = [None] * n_loaders  # default: leftmost free station
    if draw(st.booleans()):  # explicit starts, strictly increasing, inside the areas
        prev = -1
        for i, (lo, _hi) in enumerate(areas):
            top = min(areas[j][1] - (j - i) for j in range(i, n_loaders))
            if max(lo, prev + 1) > top:
                starts = [None] * n_loaders
                break
            prev = draw(st.integers(max(lo, prev + 1), top))
            starts[i] = names[prev]
    kw: dict = {
        "steps": steps,
        "machines_per_step": machines,
        "loaders": [
            LoaderConfig(area=(names[lo], names[hi]), start=start)
            for (lo, hi), start in zip(areas, starts, strict=True)
        ],
        "wait_wakes_on": draw(st.sampled_from(["any", "area"])),
        "drive_overhead": draw(st.sampled_from([0.0, 0.0, 0.3, 1.0])),
        "conveyor_in_capacity": draw(st.sampled_from([4, 4, 1, 2])),
    }
    if draw(st.booleans()):
        kw["failures"] = FailureConfig(
            enabled=True, mtbf=draw(st.sampled_from([30.0, 60.0])), mttr=10.0
        )
    proc = draw(st.sampled_from([10.0, "per-step"]))
    if proc == "per-step":
        kw["processing_times"] = draw(
            st.lists(st.sampled_from([4.0, 7.5, 10.0, 15.0]), min_size=steps, max_size=steps)
        )
    kw["processing_spread"] = draw(st.sampled_from([0.0, 0.0, 1.0, 3.0]))
    kw["arrival_interval"] = draw(st.sampled_from([10.0, 5.0, (8.0, 12.0), (2.0, 20.0)]))
    if draw(st.integers(0, 3)) == 0:  # irregular tracks: random segment times
        kw["travel_times"] = draw(
            st.lists(st.floats(0.2, 3.0, allow_nan=False), min_size=n - 1, max_size=n - 1)
        )
    if draw(st.integers(0, 3)) == 0:
        kw["load_time"] = draw(st.sampled_from([0.5, 2.5, 4.0]))
        kw["unload_time"] = draw(st.sampled_from([0.5, 2.5, 4.0]))
        kw["wait_timeout"] = draw(st.sampled_from([1.0, 10.0, 30.0]))
        kw["idle_time"] = draw(st.sampled_from([0.1, 1.0]))
    return LineConfig(**kw)


@st.composite
def scenarios(draw: st.DrawFn) -> tuple[LineConfig, int, str, list[int], float]:
    config = draw(line_configs())
    seed = draw(st.integers(0, 2**32 - 1))
    mode = draw(st.sampled_from(["mix", "fifo", "valid", "any"]))
    prefix = draw(st.lists(st.integers(0, 1 << 16), max_size=40))
    until = draw(st.sampled_from([600.0, 1200.0, 1800.0]))
    return config, seed, mode, prefix, until


# ============================================================================ properties
@PROPERTY_SETTINGS
@given(scenarios())
def test_invariants_after_every_event_and_decision(scenario) -> None:
    config, seed, mode, prefix, until = scenario
    ep = run_checked(config, seed, make_policy(mode, prefix, seed), until)
    assert ep.decisions > 0


@PROPERTY_SETTINGS
@given(scenarios())
def test_identical_seeds_and_decisions_give_identical_runs(scenario) -> None:
    config, seed, mode, prefix, until = scenario
    first = run_checked(config, seed, make_policy(mode, prefix, seed), until, check_events=False)
    recorded = iter([a for _t, _i, _c, a in first.trajectory])

    # A fresh line, fed the recorded decisions.
    second = run_checked(config, seed, lambda _line, _i: next(recorded), until, check_events=False)
    assert second.trajectory == first.trajectory
    assert second.line.stats() == first.line.stats()

    # The same line object after reset(seed), following a run with another seed.
    line = second.line
    line.reset(seed + 1)
    run_episode(line, RandomController(seed), until / 2)
    line.reset(seed)
    trajectory = []
    for _t, i, _c, a in first.trajectory:
        assert line.next_request(until) == i
        trajectory.append((line.time, i, line.completion[i], a))
        line.apply(i, a)
    assert line.next_request(until) == -1
    assert trajectory == first.trajectory
    assert line.stats() == first.line.stats()


@settings(max_examples=25, deadline=None)
@given(line_configs(), st.integers(0, 2**32 - 1))
def test_random_controller_never_crashes(config: LineConfig, seed: int) -> None:
    line = Line(config, seed)
    s = run_episode(line, RandomController(seed), 1800.0)
    assert s.sim_time == 1800.0 and s.invalid == [0] * line.n_loaders
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed


# ============================================================================ known values
def test_default_config_layout() -> None:
    line = Line()
    assert line.station_names == [
        "Conveyor_In", *(f"Station_{x}" for x in "ABCDEF"), "Conveyor_Out",
    ]  # fmt: skip
    assert line.layout.position == [0.0, 1.5, 2.75, 4.5, 5.75, 7.5, 8.75, 10.75]
    assert line.travel_time(CI, D) == line.travel_time(D, CI) == 5.75
    assert line.travel_time(B, B) == 0.0
    assert line.areas == [(CI, D), (C, OUT)]
    assert line.config.start_stations == [CI, C]
    assert line.actions.load == 8 and line.actions.unload == 9 and line.actions.wait == 10
    assert all_stations().areas == [(CI, F), (A, OUT)]


@pytest.mark.parametrize(
    ("config", "loader", "start", "target", "duration"),
    [
        (one_loader(), 0, CI, D, 5.75),  # 1.5 + 1.25 + 1.75 + 1.25
        (one_loader(drive_overhead=0.5), 0, CI, D, 6.25),
        (restricted(starts=(None, "Conveyor_Out")), 0, CI, D, 5.75),
        (restricted(starts=("Station_D", "Conveyor_Out")), 0, D, CI, 5.75),
        (restricted(), 1, C, OUT, 6.25),  # 1.25 + 1.75 + 1.25 + 2.0
    ],
)
def test_drive_takes_the_sum_of_its_segments(config, loader, start, target, duration) -> None:
    line = Line(config, 0)
    for i in range(line.n_loaders):
        assert line.next_request() == i and line.loader_pos(i) == config.start_stations[i]
        line.apply(i, target if i == loader else line.actions.wait)
    assert line.loader_pos(loader) == start
    i = line.next_request()
    while i != loader:  # the other loader's waits time out meanwhile
        line.apply(i, line.actions.wait)
        i = line.next_request()
    c = line.completion[loader]
    assert line.time == duration and c.action_seconds == duration
    assert (c.kind, c.valid, c.blocked, c.reward_type) == (Kind.DRIVE, True, False, RewardType.NONE)
    assert line.loader_pos(loader) == target
    assert line.stats().actions[loader]["drive"] == 1


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {
            "processing_times": [10.0, 7.0, 13.0],
            "drive_overhead": 0.5,
            "wait_timeout": 20.0,
            "load_time": 2.0,
            "unload_time": 3.0,
        },
    ],
)
def test_single_loader_moves_one_workpiece_through_the_line(kw) -> None:
    cfg = one_loader(arrival_interval=1000.0, **kw)
    line = Line(cfg, 0)
    acts = line.actions
    lt, ut, oh = cfg.load_time, cfg.unload_time, cfg.drive_overhead
    proc = cfg.step_processing_times
    request(line, 0, at=0.0)
    assert line.stats().queued == 1
    t = 0.0
    c = do(line, acts.load, at=(t := t + lt))
    assert (c.reward_type, c.step, line.gripper(0)) == (RewardType.LOAD, -1, 0)
    for k, station in enumerate((A, C, E)):  # first machine of every step
        c = do(line, station, at=(t := t + oh + line.travel_time(line.loader_pos(0), station)))
        assert c.reward_type == RewardType.NONE
        c = do(line, acts.unload, at=(t := t + ut))
        assert (c.reward_type, c.step, line.gripper(0)) == (RewardType.UNLOAD, k, -1)
        assert line.machine[station] == PROCESSING
        c = do(line, acts.wait, at=(t := t + proc[k]))  # ends as the machine finishes
        assert c.action_seconds == pytest.approx(proc[k])
        assert line.machine[station] == FINISHED
        c = do(line, acts.load, at=(t := t + lt))
        assert (c.reward_type, line.gripper(0), line.machine[station]) == (
            RewardType.LOAD, k + 1, EMPTY,
        )  # fmt: skip
    c = do(line, OUT, at=(t := t + oh + line.travel_time(E, OUT)))
    c = do(line, acts.unload, at=(t := t + ut))
    assert c.reward_type == RewardType.DELIVER and line.gripper(0) == -1
    expected = 4 * (lt + ut) + 4 * oh + line.travel_time(CI, OUT) + sum(proc)
    assert t == pytest.approx(expected)
    s = line.stats()
    assert line.finished == s.finished == 1
    assert s.deliveries == [pytest.approx(expected)]
    assert s.invalid == [0]
    assert s.actions == [{"drive": 4, "load": 4, "unload": 4, "wait": 3}]
    if not kw:
        assert expected == 60.75


def _first_workpiece_into_a(line: Line) -> None:
    """One loader: load at Conveyor_In (0..2.5), drive to A (..4.0), unload (..6.5)."""
    acts = line.actions
    request(line, 0, at=0.0)
    do(line, acts.load, at=2.5)
    do(line, A, at=4.0)
    c = do(line, acts.unload, at=6.5)
    assert c.reward_type == RewardType.UNLOAD and c.step == 0


def test_wait_is_cut_short_by_a_machine_finishing() -> None:
    line = Line(one_loader(arrival_interval=1000.0), 0)
    _first_workpiece_into_a(line)  # A processes 6.5 .. 16.5
    do(line, B, at=7.75)
    c = do(line, line.actions.wait, at=16.5)
    assert c.kind == Kind.WAIT and c.reward_type == RewardType.NONE
    assert c.action_seconds == pytest.approx(16.5 - 7.75)  # the remaining processing time
    assert line.machine[A] == FINISHED and line.ready_since[A] == 16.5


def test_wait_with_nothing_to_wake_it_ends_at_the_timeout() -> None:
    line = Line(one_loader(arrival_interval=1000.0), 0)
    request(line, 0, at=0.0)
    c = do(line, line.actions.wait, at=10.0)
    assert c.action_seconds == 10.0 == line.config.wait_timeout
    assert (c.kind, c.valid, c.reward_type) == (Kind.WAIT, True, RewardType.NONE)
    line = Line(one_loader(arrival_interval=1000.0, wait_timeout=3.0), 0)
    request(line, 0)
    assert do(line, line.actions.wait, at=3.0).action_seconds == 3.0


def test_wait_is_ended_by_an_arrival_at_an_empty_conveyor() -> None:
    line = Line(one_loader(), 0)
    request(line, 0)
    do(line, line.actions.load, at=2.5)
    assert line.ci_count == 0
    c = do(line, line.actions.wait, at=10.0)  # arrival at t = 10
    assert c.action_seconds == 7.5 and line.ci_count == 1


@pytest.mark.parametrize("mode", ["any", "area"])
def test_wait_wakes_on_any_or_own_area(mode: str) -> None:
    """Loader 0 works at A (outside loader 1's area C..Out); loader 1 waits."""
    line = Line(restricted(arrival_interval=1000.0, wait_wakes_on=mode), 0)
    acts = line.actions
    request(line, 0, at=0.0)
    line.apply(0, acts.load)
    request(line, 1, at=0.0)
    line.apply(1, acts.wait)
    ends: list[float] = []  # loader 1's requests
    ends0: list[float] = []  # loader 0's
    while line.time < 25.0:
        i = line.next_request()
        if i == 1:
            if line.time < 25.0:
                ends.append(line.time)
            line.apply(1, acts.wait)
            continue
        ends0.append(line.time)
        script = {2.5: A, 4.0: acts.unload, 6.5: acts.wait}
        line.apply(0, script.get(line.time, acts.wait))
        if line.time == 6.5:
            assert line.machine[A] == PROCESSING
    if mode == "area":
        assert ends == [10.0, 20.0]  # neither loader 0's actions nor A finishing at 16.5 count
    else:
        assert ends[:4] == [2.5, 4.0, 6.5, 16.5]  # loader 0's action starts, A finishing
    assert ends0[:3] == [2.5, 4.0, 6.5] and 16.5 in ends0  # A is in loader 0's area


def test_blocked_loader_resumes_after_the_other_moves_away() -> None:
    line = Line(restricted(), 0)  # loader 0 at Conveyor_In, loader 1 at C
    acts = line.actions
    request(line, 0, at=0.0)
    line.apply(0, D)  # planned up to B, in front of loader 1
    assert line.occupied(0) == (A, B)
    request(line, 1, at=0.0)
    line.apply(1, acts.wait)
    # Loader 0 reaches B at 2.75 and is blocked there; that ends loader 1's wait.
    c = request(line, 1, at=2.75)
    assert c.kind == Kind.WAIT and c.action_seconds == 2.75
    assert c.reward_type == RewardType.WAIT_BLOCKING
    assert line.loader_blocked(0) and line.blocked_by(0) == 1 and line.is_blocking(1)
    assert line.loader_pos(0) == B and line.loader_kind(0) == Kind.DRIVE
    line.apply(1, acts.wait)
    c = request(line, 1, at=12.75)  # nothing changes: the wait times out
    assert c.reward_type == RewardType.WAIT_BLOCKING and c.action_seconds == 10.0
    assert line.loader_blocked(0)
    line.apply(1, F)  # loader 1 moves away; loader 0 follows at once
    assert not line.loader_blocked(0)
    c = request(line, 0, at=12.75 + 1.75 + 1.25)  # B -> C -> D
    assert (c.kind, c.valid, c.blocked, c.reward_type) == (Kind.DRIVE, True, True, RewardType.NONE)
    assert c.action_seconds == 15.75 and line.loader_pos(0) == D
    assert line.stats().blocked_time[0] == pytest.approx(10.0)
    line.apply(0, acts.wait)
    c = request(line, 1, at=12.75 + 4.25)  # C -> F undisturbed
    assert not c.blocked and line.loader_pos(1) == F
    assert line.stats().blocked_time == [pytest.approx(10.0), 0.0]


def test_follower_released_when_the_leader_drives_on_through_a_planned_stop() -> None:
    """Three loaders driving left: the middle one plans to stop in front of the left one, then
    drives on through that stop; the right one, blocked behind it, must follow at once."""
    cfg = LineConfig(
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_B"), start="Station_B"),
            LoaderConfig(area=("Station_A", "Station_E"), start="Station_C"),
            LoaderConfig(area=("Station_B", "Conveyor_Out"), start="Station_D"),
        ],
        arrival_interval=1000.0,
    )
    line = Line(cfg, 0)
    acts = line.actions
    request(line, 0, at=0.0)
    line.apply(0, CI)  # B -> CI, passes A at 1.25, arrives at 2.75
    assert line.occupied(0) == (CI, A)
    request(line, 1, at=0.0)
    line.apply(1, A)  # A is occupied: planned up to B (1.75), then on to A
    assert line.occupied(1) == (B, B)
    request(line, 2, at=0.0)
    line.apply(2, B)  # B is occupied: planned up to C (1.25), blocked there
    assert line.occupied(2) == (C, C)
    assert line.next_request(1.5) == -1 and line.loader_blocked(2)
    # 1.75: loader 1 reaches B and drives on to A at once; B is free for loader 2.
    assert line.next_request(1.75) == -1
    assert not line.loader_blocked(2) and line.occupied(2) == (B, B)
    request(line, 0, at=2.75)
    line.apply(0, acts.unload)  # a 2.5 s no-op
    c = request(line, 1, at=3.0)  # C -> B -> A without stopping
    assert c.action_seconds == 3.0 and not c.blocked
    line.apply(1, acts.unload)
    c = request(line, 2, at=1.75 + 1.75)  # D -> C, blocked 1.25 .. 1.75, C -> B
    assert c.action_seconds == 3.5 and c.blocked and c.valid and line.loader_pos(2) == B
    assert line.stats().blocked_time == [0.0, 0.0, pytest.approx(0.5)]


def test_deadlock_rule_second_blocked_ends_its_drive() -> None:
    line = Line(all_stations(starts=(None, "Station_D"), arrival_interval=1000.0), 0)
    acts = line.actions
    request(line, 0, at=0.0)
    line.apply(0, E)  # towards loader 1: planned up to C
    assert line.occupied(0) == (A, C)
    request(line, 1, at=0.0)
    line.apply(1, A)  # towards loader 0: cannot move at all, blocked first
    assert line.loader_blocked(1) and line.blocked_by(1) == 0
    # Loader 0 reaches C at 4.5 and would be blocked second: its drive ends there.
    c = request(line, 0, at=4.5)
    assert (c.kind, c.valid, c.blocked, c.reward_type) == (Kind.DRIVE, True, True, RewardType.NONE)
    assert c.action_seconds == 4.5 and line.loader_pos(0) == C
    assert not line.loader_blocked(0) and line.loader_blocked(1)
    line.apply(0, acts.wait)
    c = request(line, 0, at=14.5)  # loader 1 stays blocked: the way is still taken
    assert c.reward_type == RewardType.WAIT_BLOCKING
    assert line.loader_blocked(1) and line.loader_kind(1) == Kind.DRIVE
    line.apply(0, CI)  # loader 0 gives way; loader 1 follows it station by station
    c = request(line, 0, at=14.5 + 4.5)
    assert c.action_seconds == 4.5 and not c.blocked
    line.apply(0, acts.wait)
    # Loader 1: D -> C (14.5 .. 15.75), blocked until loader 0 passes B at 16.25,
    # C -> B (.. 18.0), B -> A (.. 19.25).
    c = request(line, 1, at=19.25)
    assert (c.kind, c.valid, c.blocked) == (Kind.DRIVE, True, True)
    assert c.action_seconds == 19.25 and line.loader_pos(1) == A
    assert line.stats().blocked_time == [0.0, pytest.approx(14.5 + 0.5)]


def test_deadlock_rule_a_drive_that_cannot_move_takes_idle_time() -> None:
    line = Line(all_stations(starts=("Station_A", "Station_B")), 0)
    request(line, 0, at=0.0)
    line.apply(0, C)  # blocked at once by loader 1 at B
    assert line.loader_blocked(0)
    request(line, 1, at=0.0)
    line.apply(1, A)  # towards the loader blocked by it: blocked second, cannot move
    c = request(line, 1, at=line.config.idle_time)
    assert (c.kind, c.valid, c.blocked) == (Kind.DRIVE, True, True)
    assert c.action_seconds == 1.0 and line.loader_pos(1) == B
    assert line.loader_blocked(0)


def test_same_instant_requests_are_served_left_to_right() -> None:
    line = Line(restricted(), 0)
    n = line.n_stations
    request(line, 0, at=0.0)
    line.apply(0, A)  # loader 0: A, back, A again: requests at 1.5, 3.0, 4.5
    request(line, 1, at=0.0)
    line.apply(1, CI)  # outside loader 1's area: a no-op of the drive's length, 4.5 s
    request(line, 0, at=1.5)
    line.apply(0, CI)
    request(line, 0, at=3.0)
    line.apply(0, A)  # its completion event is queued after loader 1's
    request(line, 0, at=4.5)  # served first, although loader 1's event came first
    line.apply(0, B)
    c = request(line, 1, at=4.5)
    assert not c.valid and c.reward_type == RewardType.INVALID and c.action_seconds == 4.5
    # Loader 1 sees loader 0's decision applied.
    assert line.loader_kind(0) == Kind.DRIVE and line.loader_target(0) == B
    assert line.occupied(0) == (B, B)
    assert line.is_valid(1, n + 2)


def test_all_events_of_an_instant_come_before_its_requests() -> None:
    """Loader 1's completion event at t = 7 was queued before machine A's finish at t = 7;
    loader 1 still sees A finished when it requests."""
    cfg = restricted(
        travel_times=[1.0] * 7, processing_times=1.0, starts=(None, "Conveyor_Out"),
        arrival_interval=1000.0,
    )  # fmt: skip
    line = Line(cfg, 0)
    acts = line.actions
    request(line, 0, at=0.0)
    line.apply(0, acts.load)
    request(line, 1, at=0.0)
    line.apply(1, CI)  # outside its area: 7 s no-op
    request(line, 0, at=2.5)
    line.apply(0, A)
    request(line, 0, at=3.5)
    line.apply(0, acts.unload)
    request(line, 0, at=6.0)  # A processes 6.0 .. 7.0
    line.apply(0, acts.unload)  # empty gripper: no-op until 8.5
    c = request(line, 1, at=7.0)
    assert not c.valid
    assert line.machine[A] == FINISHED and line.ready_since[A] == 7.0


def _assert_noop(line: Line, i: int, action: int, duration: float) -> Completion:
    machines = list(line.machine)
    grippers = [line.gripper(j) for j in range(line.n_loaders)]
    pos = line.loader_pos(i)
    before = line.stats()
    assert not line.is_valid(i, action)
    line.apply(i, action)
    c = request(line, i)
    after = line.stats()
    assert (c.valid, c.reward_type, c.step) == (False, RewardType.INVALID, -1)
    assert c.action_seconds == pytest.approx(duration)
    assert line.machine == machines
    assert [line.gripper(j) for j in range(line.n_loaders)] == grippers
    assert line.loader_pos(i) == pos
    assert after.invalid[i] == before.invalid[i] + 1
    assert after.arrived - after.queued == before.arrived - before.queued  # nothing loaded
    assert after.finished == before.finished
    return c


def test_invalid_actions_are_timed_no_ops() -> None:
    cfg = one_loader(arrival_interval=5.0, processing_times=100.0)
    line = Line(cfg, 0)
    acts = line.actions
    lt, ut = cfg.load_time, cfg.unload_time
    request(line, 0, at=0.0)
    _assert_noop(line, 0, acts.unload, ut)  # unload at Conveyor_In (and an empty gripper)
    do(line, acts.load, at=5.0)
    _assert_noop(line, 0, acts.load, lt)  # load with a full gripper (at Conveyor_In)
    _assert_noop(line, 0, acts.unload, ut)  # unload at Conveyor_In with a workpiece
    _assert_noop(line, 0, CI, cfg.idle_time)  # drive to the own station
    do(line, C, at=11.0 + 4.5)
    _assert_noop(line, 0, acts.unload, ut)  # unload into the wrong step
    _assert_noop(line, 0, acts.load, lt)  # load from an empty machine with a full gripper
    do(line, A, at=20.5 + 3.0)
    do(line, acts.unload, at=26.0)  # A processes until 126
    do(line, C, at=29.0)
    _assert_noop(line, 0, acts.load, lt)  # load from an empty machine
    do(line, A, at=34.5)
    _assert_noop(line, 0, acts.load, lt)  # load from a machine still processing
    assert line.machine[A] == PROCESSING
    do(line, CI, at=38.5)
    do(line, acts.load, at=41.0)
    do(line, A, at=42.5)
    _assert_noop(line, 0, acts.unload, ut)  # unload into an occupied machine
    do(line, OUT, at=45.0 + 9.25)
    _assert_noop(line, 0, acts.unload, ut)  # unfinished workpiece at Conveyor_Out
    assert line.time == 56.75
    s = line.stats()
    assert s.invalid == [10]
    assert s.arrived == s.queued + s.in_machines + s.in_grippers


def test_invalid_load_at_conveyor_out_and_from_an_empty_conveyor_in() -> None:
    line = Line(one_loader(arrival_interval=1000.0), 0)
    acts = line.actions
    request(line, 0)
    do(line, OUT, at=10.75)
    _assert_noop(line, 0, acts.load, 2.5)  # load at Conveyor_Out (empty gripper)
    line = Line(one_loader(arrival_interval=1000.0), 0)
    request(line, 0)
    do(line, acts.load, at=2.5)
    do(line, A, at=4.0)
    do(line, acts.unload, at=6.5)
    do(line, CI, at=8.0)
    assert line.ci_count == 0 and line.gripper(0) == -1
    _assert_noop(line, 0, acts.load, 2.5)  # nothing on Conveyor_In


def test_drive_outside_the_work_area_is_a_no_op_of_the_drive_length() -> None:
    line = Line(restricted(drive_overhead=0.25), 0)
    request(line, 0, at=0.0)
    line.apply(0, OUT)  # outside loader 0's area
    request(line, 1, at=0.0)
    line.apply(1, line.actions.load)  # empty machine at C: no-op of 2.5 s
    c = request(line, 1, at=2.5)
    assert not c.valid and c.kind == Kind.LOAD
    line.apply(1, CI)  # outside loader 1's area
    c = request(line, 1, at=2.5 + 0.25 + 4.5)
    assert (c.valid, c.kind, c.reward_type) == (False, Kind.DRIVE, RewardType.INVALID)
    assert line.loader_pos(1) == C
    line.apply(1, line.actions.wait)
    c = request(line, 0, at=0.25 + 10.75)
    assert (c.valid, c.kind, c.reward_type) == (False, Kind.DRIVE, RewardType.INVALID)
    assert line.loader_pos(0) == CI and line.occupied(0) == (CI, CI)
    assert line.stats().invalid == [1, 2]


def test_invalid_unload_of_a_finished_workpiece_into_a_machine() -> None:
    cfg = LineConfig(
        steps=1,
        machines_per_step=2,
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
        arrival_interval=1000.0,
    )
    line = Line(cfg, 0)
    acts = line.actions
    request(line, 0)
    do(line, acts.load)
    do(line, 1)
    do(line, acts.unload)
    do(line, acts.wait)
    assert line.machine[1] == FINISHED
    do(line, acts.load)
    assert line.gripper(0) == line.n_steps == 1  # finished
    do(line, 2)
    _assert_noop(line, 0, acts.unload, cfg.unload_time)  # finished: goes to Conveyor_Out
    do(line, 3)
    c = do(line, acts.unload)
    assert c.reward_type == RewardType.DELIVER and line.finished == 1


def test_failed_machine_cannot_be_used_and_scraps_its_workpiece() -> None:
    cfg = one_loader(failures=FailureConfig(enabled=True, mtbf=1e-6, mttr=1000.0))
    line = Line(cfg, 0)
    acts = line.actions
    _first_workpiece_into_a(line)
    assert line.machine[A] == PROCESSING
    c = do(line, acts.wait)  # fails at once (mtbf 1 µs): a passive change ends the wait
    assert line.machine[A] == FAILED and 0 < c.action_seconds < 1e-3
    assert line.machine[A] is MachineState.FAILED
    assert not line.is_valid(0, acts.load)
    _assert_noop(line, 0, acts.load, cfg.load_time)  # a failed machine cannot be loaded
    do(line, CI)
    do(line, acts.load)
    do(line, A)
    assert line.machine[A] == FAILED and line.gripper(0) == 0
    _assert_noop(line, 0, acts.unload, cfg.unload_time)  # ... nor unloaded into
    s = line.stats()
    assert (s.in_machines, s.destroyed) == (1, 0)
    for _ in range(10_000):  # wait for the repair; a repair ends a wait
        c = do(line, acts.wait)
        if line.machine[A] != FAILED:
            break
    assert line.machine[A] == EMPTY and c.action_seconds < cfg.wait_timeout
    s = line.stats()
    assert (s.in_machines, s.destroyed, s.in_grippers) == (0, 1, 1)
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed
    c = do(line, acts.unload)  # the repaired machine takes a workpiece again
    assert c.valid and c.reward_type == RewardType.UNLOAD and line.machine[A] == PROCESSING


def test_failures_happen_and_are_repaired() -> None:
    cfg = all_stations(failures=FailureConfig(enabled=True, mtbf=30.0, mttr=10.0))
    line = Line(cfg, 3)
    seen = set()
    fifo = FifoController()
    fifo.reset(line)
    while (i := line.next_request(3600.0)) >= 0:
        seen |= {s for s in range(1, line.n_stations - 1) if line.machine[s] == FAILED}
        line.apply(i, fifo.decide(line, i))
    s = line.stats()
    assert seen and s.destroyed > 5 and s.finished > 10
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed


def test_conveyor_in_capacity_pauses_the_source() -> None:
    line = Line(one_loader(), 0)  # arrivals every 10 s, capacity 4
    acts = line.actions
    request(line, 0)
    while line.time < 200.0:
        do(line, acts.wait)
    s = line.stats()
    assert (s.arrived, s.queued) == (4, 4)  # 0, 10, 20, 30; then paused
    do(line, acts.load)
    t = line.time
    s = line.stats()
    assert (s.arrived, s.queued, s.in_grippers) == (5, 4, 1)  # the source resumes at once
    while line.time < t + 100.0:
        do(line, acts.wait)
    assert line.stats().arrived == 5
    line = Line(one_loader(conveyor_in_capacity=2, arrival_interval=(8.0, 12.0)), 5)
    stats = run_episode(line, _Waiter(), 500.0)
    assert (stats.arrived, stats.queued) == (2, 2)


class _Waiter:
    def reset(self, line: Line) -> None:
        pass

    def decide(self, line: Line, i: int) -> int:
        return line.actions.wait


def test_wait_blocking_reward() -> None:
    line = Line(all_stations(), 0)  # loader 0 at Conveyor_In, loader 1 at A
    request(line, 0, at=0.0)
    line.apply(0, B)  # blocked at once by loader 1
    assert line.loader_blocked(0)
    request(line, 1, at=0.0)
    line.apply(1, line.actions.wait)
    c = request(line, 1, at=10.0)
    assert c.reward_type == RewardType.WAIT_BLOCKING and c.valid
    line.apply(1, C)
    c = request(line, 0)
    assert c.blocked and line.loader_pos(0) == B


def test_processing_spread_and_uniform_arrivals_vary_with_the_seed() -> None:
    cfg = all_stations(processing_spread=3.0, arrival_interval=(8.0, 12.0))
    runs = [run_episode(make_line(cfg, seed), FifoController(), 3600.0) for seed in (0, 0, 1)]
    assert runs[0] == runs[1]
    assert runs[0].deliveries != runs[2].deliveries


# ============================================================================ controllers
@pytest.mark.parametrize("config", [restricted(), all_stations()], ids=["restricted", "all"])
def test_fifo_throughput(config: LineConfig) -> None:
    line = Line(config, 0)
    s = run_episode(line, FifoController(), 7200.0)
    assert s.throughput_per_hour > 100.0
    assert s.invalid == [0, 0]
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed


@pytest.mark.parametrize(
    "config",
    [
        restricted(),
        all_stations(failures=FailureConfig(enabled=True, mtbf=30.0, mttr=10.0)),
        one_loader(processing_spread=2.0, arrival_interval=(5.0, 15.0)),
    ],
    ids=["restricted", "all-failures", "one"],
)
def test_random_controller_runs(config: LineConfig) -> None:
    for seed in range(3):
        s = run_episode(make_line(config, seed), RandomController(seed), 7200.0)
        assert s.sim_time == 7200.0 and sum(s.invalid) == 0


# ============================================================================ the backend protocol
def _protocol_members(protocol: type) -> set[str]:
    """The public names a Protocol declares (attributes, properties, methods)."""
    names: set[str] = set()
    for klass in protocol.__mro__[:-1]:
        if klass.__module__ == "typing":
            continue
        names |= {n for n in getattr(klass, "__annotations__", {}) if not n.startswith("_")}
        names |= {n for n in vars(klass) if not n.startswith("_")}
    return names


BACKEND_MEMBERS = _protocol_members(LineBackend)


class ProtocolOnly:
    """A line seen only through :class:`LineBackend`: anything else raises AttributeError."""

    def __init__(self, line: Line) -> None:
        self._line = line

    def __getattr__(self, name: str) -> object:
        if name not in BACKEND_MEMBERS:
            raise AttributeError(f"{name!r} is not part of LineBackend")
        return getattr(self._line, name)


def test_protocol_members_are_what_the_layers_above_read() -> None:
    assert {"reset", "next_request", "apply", "stats", "completion", "occupied"} <= BACKEND_MEMBERS
    assert {"ready_since", "expected_finish", "travel_time", "layout"} <= BACKEND_MEMBERS
    for motion_internal in ("cum", "claim", "finish_at", "ci_head_since", "snapshot"):
        assert motion_internal not in BACKEND_MEMBERS
        assert not hasattr(Line(), motion_internal)
    line = Line()
    missing = [name for name in BACKEND_MEMBERS if not hasattr(line, name)]
    assert missing == []


@pytest.mark.parametrize(
    "config",
    [
        restricted(),
        all_stations(failures=FailureConfig(enabled=True, mtbf=60.0, mttr=10.0)),
        LineConfig.model_validate(
            {
                **load_line_config("three-loaders-4x2").model_dump(),
                "processing_spread": 2.0,
                "arrival_interval": (8.0, 12.0),
                "wait_wakes_on": "area",
            }
        ),
    ],
    ids=["restricted", "all-failures", "three-loaders"],
)
@pytest.mark.parametrize(
    "make_controller",
    [FifoController, HeuristicController, lambda: RandomController(4)],
    ids=["fifo", "heuristic", "random"],
)
def test_controllers_use_only_the_protocol(config: LineConfig, make_controller) -> None:
    """Every controller runs on a line that shows nothing but the protocol, with the same result."""
    direct = run_episode(make_line(config, 4), make_controller(), 1800.0)
    seen = run_episode(ProtocolOnly(make_line(config, 4)), make_controller(), 1800.0)  # type: ignore[arg-type]
    assert seen == direct and direct.arrived > 0


def test_make_line_builds_a_reset_line_of_the_config() -> None:
    cfg = all_stations(processing_spread=3.0, arrival_interval=(8.0, 12.0))
    line = make_line(cfg, 7)
    assert (line.time, line.n_loaders, line.station_names) == (0.0, 2, cfg.station_names)
    assert line.completion == [FIRST_REQUEST, FIRST_REQUEST]
    assert run_episode(line, FifoController(), 1800.0) == Line(cfg, 7).run(FifoController(), 1800.0)
    line.reset()  # the seed it was made with
    assert run_episode(line, FifoController(), 1800.0) == Line(cfg, 7).run(FifoController(), 1800.0)


def test_ready_since_and_expected_finish() -> None:
    """ready_since[0] is when Conveyor_In's head workpiece became the head; a machine's entry is
    when it finished; expected_finish is the planned end of processing."""
    line = Line(one_loader(processing_times=[7.0, 10.0, 10.0]), 0)  # arrivals at 0, 10, 20, ...
    acts = line.actions
    request(line, 0, at=0.0)
    assert line.ci_count == 1 and line.ready_since[0] == 0.0
    do(line, acts.load, at=2.5)  # the queue is empty: its head changes at the next arrival
    do(line, A, at=4.0)
    do(line, acts.unload, at=6.5)
    assert line.machine[A] == PROCESSING and line.expected_finish[A] == 13.5
    c = do(line, acts.wait, at=10.0)  # the arrival at 10 wakes it
    assert c.action_seconds == 3.5 and line.ready_since[0] == 10.0
    do(line, acts.wait, at=13.5)
    assert line.machine[A] == FINISHED and line.ready_since[A] == 13.5
    do(line, CI, at=15.0)
    do(line, acts.wait, at=25.0)  # an arrival behind the head (20) wakes no wait
    assert line.ci_count == 2 and line.ready_since[0] == 10.0
    do(line, acts.load, at=27.5)  # the one of 20 becomes the head now
    assert line.ci_count == 1 and line.ready_since[0] == 27.5


def test_completions_are_immutable_reports() -> None:
    line = Line(one_loader(), 0)
    assert request(line, 0) is FIRST_REQUEST
    c = do(line, line.actions.load, at=2.5)
    assert (c.action, c.kind, c.action_seconds, c.step_seconds) == (8, Kind.LOAD, 2.5, 2.5)
    with pytest.raises(AttributeError):
        c.valid = False  # type: ignore[misc]
    assert line.completion[0] is c


# ============================================================================ validation
IN_, OUT_ = "Conveyor_In", "Conveyor_Out"


def _areas(*loaders: tuple[str, ...]) -> dict:
    """``{"loaders": [...]}`` from (first, last[, start]) tuples, as in a YAML file."""
    return {
        "loaders": [
            {"area": list(ld[:2]), **({"start": ld[2]} if ld[2:] else {})} for ld in loaders
        ]
    }


@pytest.mark.parametrize(
    ("data", "field_name"),
    [
        (_areas(("Conveyor_In", "Station_B"), ("Station_D", OUT_)), "Station_C"),  # a gap
        (_areas((IN_, "Station_F"), ("Station_A", "Station_E")), "loaders.1.area"),  # order
        (_areas((IN_, "Station_D"), (IN_, OUT_)), "loaders.1.area"),  # loader 1 at Conveyor_In
        (_areas(("Station_A", "Station_D"), ("Station_C", OUT_)), "loaders.0.area"),  # no In
        (_areas((IN_, "Station_D"), ("Station_C", "Station_F")), "loaders.1.area"),  # no Out
        (_areas(("Station_D", IN_)), "loaders.0.area"),  # right end left of the left end
        (_areas((IN_, "Station_Q")), "loaders.0.area"),  # unknown station
        ({"steps": 1, "machines_per_step": 1, **_areas(*[(IN_, OUT_)] * 4)}, "loaders"),
        ({"loaders": []}, "loaders"),
        (_areas((IN_, "Station_D", "Station_E"), ("Station_C", OUT_)), "loaders.0.start"),
        (
            _areas((IN_, "Station_D", "Station_D"), ("Station_C", OUT_, "Station_C")),
            "loaders.1.start",
        ),
        (  # the default start of loader 2 lies beyond its one-station area
            _areas((IN_, "Station_C"), ("Station_C",) * 2, ("Station_C",) * 2, ("Station_C", OUT_)),
            "loaders.2.start",
        ),
        ({"load_time": -1.0}, "load_time"),
        ({"unload_time": 0.0}, "unload_time"),
        ({"drive_overhead": -0.5}, "drive_overhead"),
        ({"processing_times": -10.0}, "processing_times"),
        ({"processing_times": [10.0, 10.0]}, "processing_times"),
        ({"processing_spread": -1.0}, "processing_spread"),
        ({"processing_spread": 10.0}, "processing_spread"),
        ({"travel_times": [1.0] * 6 + [-1.0]}, "travel_times"),
        ({"travel_times": [1.0] * 3}, "travel_times"),
        ({"arrival_interval": -10.0}, "arrival_interval"),
        ({"arrival_interval": [12.0, 8.0]}, "arrival_interval"),
        ({"wait_timeout": 0.0}, "wait_timeout"),
        ({"idle_time": -1.0}, "idle_time"),
        ({"failures": {"enabled": True, "mtbf": -270.0}}, "failures.mtbf"),
        ({"failures": {"mttr": 0.0}}, "failures.mttr"),
        ({"machines_per_step": [2, 2]}, "machines_per_step"),
        ({"steps": 0}, "steps"),
        ({"conveyor_in_capacity": 0}, "conveyor_in_capacity"),
        ({"wait_wakes_on": "never"}, "wait_wakes_on"),
        ({"stepz": 3}, "stepz"),  # unknown keys
        ({"failures": {"enabled": True, "mtfb": 30.0}}, "failures.mtfb"),
        ({"loaders": [{"area": ["Conveyor_In", "Conveyor_Out"], "speed": 2.0}]}, "loaders.0.speed"),
    ],
)
def test_config_errors_name_the_field(data: dict, field_name: str) -> None:
    with pytest.raises(ValidationError) as info:
        LineConfig.model_validate(data)
    assert field_name in str(info.value)


def test_valid_configs() -> None:
    for cfg in (
        LineConfig(),
        all_stations(),
        one_loader(),
        restricted(starts=("Station_B", "Station_E")),
    ):
        assert Line(cfg, 0).n_loaders == len(cfg.loaders)
    cfg = LineConfig(steps=5, machines_per_step=[1, 2, 3, 1, 2])
    assert cfg.station_names[-2:] == ["Station_I", "Conveyor_Out"]
    assert cfg.station_steps == [-1, 0, 1, 1, 2, 2, 2, 3, 4, 4, -1]
    assert math.isclose(sum(cfg.segment_times), 1.5 + 2.0 + 4 * 1.75 + 4 * 1.25)


def _fifo_episode(cfg: LineConfig, seed: int) -> tuple[LineStats, list[int]]:
    """What a 2-hour FIFO episode did, down to each delivery's time and each product's arrivals."""
    stats = run_episode(make_line(cfg, seed), FifoController(), 7200.0)
    return stats, stats.arrived_by_product


def _known_lines() -> list[tuple[str, LineConfig]]:
    from gantry_sb3.config.files import preset_names
    from gantry_sb3.sim.generator import generate_line

    lines = [(name, load_line_config(name)) for name in preset_names()]
    return lines + [(f"generated-{seed}", generate_line(seed)) for seed in range(12)]


@pytest.mark.parametrize(
    ("name", "cfg"), _known_lines(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_a_line_that_draws_nothing_from_its_seed_plays_the_same_episode_on_every_seed(
    name: str, cfg: LineConfig
) -> None:
    # The rule guard skips its held-out episodes on such lines (LineConfig.seeded)
    runs = [_fifo_episode(cfg, seed) for seed in (0, 1, 2)]
    if cfg.seeded:
        assert runs[0] != runs[1] or runs[0] != runs[2]
    else:
        assert runs[0] == runs[1] == runs[2]


@pytest.mark.parametrize(
    "change",
    [
        {"arrival_interval": (8.0, 16.0)},
        {"processing_spread": 5.0},
        {"failures": {"enabled": True, "mtbf": 120.0}},
        {"products": [{"name": "P1"}, {"name": "P2", "processing_times": 40.0}]},
    ],
    ids=["arrivals", "processing", "failures", "product mix"],
)
def test_each_source_of_randomness_makes_the_line_seeded(change: dict) -> None:
    assert not LineConfig().seeded
    cfg = LineConfig(**change)
    assert cfg.seeded
    assert _fifo_episode(cfg, 0) != _fifo_episode(cfg, 1)
    cyclic = LineConfig(**change, product_sequence=["P1", "P2"]) if "products" in change else None
    assert cyclic is None or not cyclic.seeded  # a cyclic release draws nothing
