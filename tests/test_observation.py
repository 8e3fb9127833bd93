"""Tests of the observations (``gantry_sb3.wrappers.observation``), above all the anticipating one.

* the anticipating features on a scripted episode of the default 3x2 line, against hand-computed
  values (stations 0 Conveyor_In, 1..6 Station_A..F, 7 Conveyor_Out; track positions 0, 1.5,
  2.75, 4.5, 5.75, 7.5, 8.75, 10.75 s; load and unload 2.5 s, processing 10 s, an arrival every
  10 s from t=0, wait timeout 10 s; loader 1 Conveyor_In..Station_D, loader 2 Station_C..Out);
* the backend's ``action_end`` against the real ends of actions, on generated lines;
* names, sizes and bounds on generated lines; the default observations unchanged.
"""

from __future__ import annotations

import hashlib
from typing import get_args

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import FailureConfig, LineConfig, LoaderConfig, ProductConfig
from gantry_sb3.config.run import load_run_config
from gantry_sb3.sim.backend import Kind, LineBackend, MachineState
from gantry_sb3.sim.factory import make_line
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.sim.line import Line
from gantry_sb3.wrappers.decision import GlobalDecision, LoaderDecision
from gantry_sb3.wrappers.observation import (
    KINDS,
    global_observation,
    longest_action,
    make_observation,
)

CI, A, B, C, D, E, F, OUT = range(8)
LOAD, UNLOAD, WAIT = 8, 9, 10  # global action ids of the 8-station line
POSITION = [0.0, 1.5, 2.75, 4.5, 5.75, 7.5, 8.75, 10.75]
LONGEST_ACTION = 10.75  # the drive Conveyor_In -> Conveyor_Out (> wait timeout 10 s)
LONGEST_PROCESSING = 10.0  # no spread
CAPACITY = 4  # Conveyor_In

TIMED = (".remaining", ".queue", ".brings")  # the anticipating features' name endings

GENERATED = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def travel(a: int, b: int) -> float:
    return abs(POSITION[b] - POSITION[a])


# ---------------------------------------------------------------------------- a scripted episode
SCRIPT = {
    0: [LOAD, A, UNLOAD, CI, WAIT, LOAD, B, UNLOAD, A, LOAD, D],
    1: [E, C, F, OUT, E, WAIT, C, WAIT, WAIT, WAIT, WAIT, WAIT],
}
# Timeline (hand-computed): loader 1 loads at Conveyor_In 0-2.5, drives to A 2.5-4, unloads
# 4-6.5 (A processes 6.5-16.5), drives back 6.5-8, waits 8-10 (the arrival at 10 ends it),
# loads 10-12.5, drives to B 12.5-15.25, unloads 15.25-17.75 (B processes 17.75-27.75), drives
# to A 17.75-19, loads A's step-1 piece 19-21.5 and sets off for D at 21.5, but loader 2 stands
# at C: loader 1 stops at B at 22.75, blocked. Loader 2 drives to E 0-3, back to C 3-6, to F
# 6-10.25, to Out 10.25-12.25, to E 12.25-15.5, waits 15.5-16.5 (A finishes), drives to C
# 16.5-19.5, waits 19.5-20 (an arrival), waits 20-21.5 (loader 1 sets off), waits from 21.5
# (loader 1 is blocked at 22.75), from 22.75 (B finishes at 27.75), ...


def scripted_features() -> dict[tuple[int, float], dict[str, float]]:
    """The anticipating features of the requesting loader at each of its requests until 28 s."""
    line = Line(LineConfig(), seed=0)
    observations = [make_observation("anticipating", line, i) for i in range(2)]
    script = {i: list(actions) for i, actions in SCRIPT.items()}
    seen: dict[tuple[int, float], dict[str, float]] = {}
    while (i := line.next_request(28.0)) >= 0:
        names = observations[i].describe()
        values = observations[i].build()
        seen[(i, line.time)] = {
            n: float(v) for n, v in zip(names, values, strict=True) if n.endswith(TIMED)
        }
        line.apply(i, script[i].pop(0))
    assert not any(script.values()), f"script not played to its end: {script}"
    return seen


def expect(loader: int, **values: float) -> dict[str, float]:
    """All anticipating features of ``loader`` on the default line: 0 unless given (by name,
    with '.' written as '__')."""
    if loader == 0:
        names = ["L2.remaining", "L2.brings", "Conveyor_In.queue"]
        names += [f"Station_{s}.remaining" for s in "ABCD"]
    else:
        names = ["L1.remaining", "L1.brings"] + [f"Station_{s}.remaining" for s in "CDEF"]
    given_ = {k.replace("__", "."): v for k, v in values.items()}
    assert set(given_) <= set(names), set(given_) - set(names)
    return {n: given_.get(n, 0.0) for n in names}


@pytest.fixture(scope="module")
def scripted() -> dict[tuple[int, float], dict[str, float]]:
    return scripted_features()


def test_scripted_first_request_sees_an_idle_neighbour(scripted) -> None:
    # t=0: loader 2 has not been served yet (idle: 0); one workpiece has arrived.
    assert scripted[(0, 0.0)] == pytest.approx(expect(0, Conveyor_In__queue=1 / CAPACITY))


def test_scripted_processing_queue_and_driving_neighbour(scripted) -> None:
    # t=10: A processes until 16.5; the arrival at 10 waits; loader 2 drives C -> F since 6.
    assert scripted[(0, 10.0)] == pytest.approx(
        expect(
            0,
            Station_A__remaining=(16.5 - 10.0) / LONGEST_PROCESSING,
            Conveyor_In__queue=1 / CAPACITY,
            L2__remaining=(6.0 + travel(C, F) - 10.0) / LONGEST_ACTION,
        )
    )
    # t=17.75: B just started (10 s left), A finished (0), the queue is empty (next arrival at
    # 20); loader 2 drives E -> C since 16.5.
    assert scripted[(0, 17.75)] == pytest.approx(
        expect(
            0,
            Station_B__remaining=1.0,
            L2__remaining=(16.5 + travel(E, C) - 17.75) / LONGEST_ACTION,
        )
    )


def test_scripted_waiting_neighbour(scripted) -> None:
    # t=21.5, loader 1's request: loader 2 waits since 20 (until its timeout at 30 at the
    # latest); B processes until 27.75; the arrival at 20 waits.
    assert scripted[(0, 21.5)] == pytest.approx(
        expect(
            0,
            L2__remaining=(20.0 + 10.0 - 21.5) / LONGEST_ACTION,
            Station_B__remaining=(27.75 - 21.5) / LONGEST_PROCESSING,
            Conveyor_In__queue=1 / CAPACITY,
        )
    )


def test_scripted_neighbour_brings_work_and_is_blocked(scripted) -> None:
    # t=21.5, loader 2's request: loader 1 has just set off A -> D (full speed: 4.25 s) with a
    # step-2 workpiece, which it can unload at C or D, both in loader 2's area: it brings work.
    assert scripted[(1, 21.5)] == pytest.approx(
        expect(1, L1__remaining=travel(A, D) / LONGEST_ACTION, L1__brings=1.0)
    )
    # t=22.75: loader 1 is blocked at B by loader 2 at C; its drive ends at the earliest when
    # it drives B -> D from now (no drive overhead on this line).
    blocked = scripted[(1, 22.75)]
    assert blocked == pytest.approx(
        expect(1, L1__remaining=travel(B, D) / LONGEST_ACTION, L1__brings=1.0)
    )
    # t=27.75 (B finished, loader 2 woke): still blocked, so still the same
    assert scripted[(1, 27.75)] == pytest.approx(blocked)


def test_scripted_binary_part_is_the_local_observation() -> None:
    """The anticipating vector starts with the local one, feature for feature."""
    line = Line(LineConfig(), seed=0)
    for i in range(2):
        local = make_observation("local", line, i)
        ahead = make_observation("anticipating", line, i)
        names = ahead.describe()
        assert names[: local.size] == local.describe()
        assert all(n.endswith(TIMED) for n in names[local.size :])
        assert (ahead.build()[: local.size] == local.build()).all()


def test_failed_machine_reads_one() -> None:
    """A failed machine's remaining time is 1 ("not soon"), not its stale planned finish."""
    cfg = LineConfig(failures=FailureConfig(enabled=True, mtbf=4.0, mttr=40.0))
    line = Line(cfg, seed=1)
    observation = make_observation("anticipating", line, 0)
    names = observation.describe()
    area = range(1, 5)  # Station_A..D, loader 1's machines
    checked = 0
    player = BusyPlayer(0)
    while (i := line.next_request(1800.0)) >= 0:
        values = dict(zip(names, observation.build(), strict=True))
        for s in area:
            got = values[f"{line.station_names[s]}.remaining"]
            state = line.machine[s]
            if state == MachineState.FAILED:
                assert got == 1.0
                checked += 1
            elif state == MachineState.PROCESSING:
                want = (line.expected_finish[s] - line.time) / LONGEST_PROCESSING
                assert got == pytest.approx(want, abs=1e-6)
            else:
                assert got == 0.0
        line.apply(i, player.decide(line, i))
    assert checked > 0, "no failed machine seen: the test line should fail often"


def test_brings_only_what_a_shared_station_takes() -> None:
    """Products: loader 1 brings loader 2 a step-2 workpiece of product a (Station_D and E, in
    both areas, take it), not one of product b (only Station_C, outside loader 2's area)."""
    cfg = LineConfig(
        steps=3,
        machines_per_step=[2, 3, 2],  # A B | C D E | F G
        products=[ProductConfig(name="a"), ProductConfig(name="b")],
        product_sequence=["a", "b"],
        accepts={"Station_C": ["b"], "Station_D": ["a"], "Station_E": ["a"]},
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_F")),
            LoaderConfig(area=("Station_D", "Conveyor_Out")),
        ],
    )
    line = Line(cfg, seed=0)
    seen = make_observation("anticipating", line, 1)
    brings = seen.describe().index("L1.brings")
    ci, a, b, d, g = 0, 1, 2, 4, 7
    n = line.n_stations
    load, unload, wait = n, n + 1, n + 2
    plans = {
        0: [load, a, unload, ci, load, b, unload, a, load, d, unload, b, load],
        1: [g],  # out of the way, then it waits
    }
    held: list[tuple[int, float]] = []  # (product loader 1 holds, L1.brings) at its requests
    while (i := line.next_request(600.0)) >= 0:
        if i == 0 and line.gripper(0) == 1:  # a step-2 workpiece
            held.append((line.gripper_product(0), float(seen.build()[brings])))
        if i == 0 and not plans[0]:
            break  # its last load is done
        plan = plans[i]
        if not plan or (plan[0] == load and not line.is_valid(i, load)):
            line.apply(i, wait)  # until the workpiece is there
        else:
            line.apply(i, plan.pop(0))
    assert not plans[0], f"loader 1's plan not played: {plans[0]}"
    assert held[0] == (0, 1.0) and held[-1] == (1, 0.0), held


# ---------------------------------------------------------------------------- action_end
class BusyPlayer:
    """Unload or load when it can, else mostly drive to where it could, else something valid.

    Seeded, and the tests' own, so that changes to the shipped controllers leave the recorded
    episodes below as they are; busy enough to fill and empty machines.
    """

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, line: LineBackend) -> None:
        pass

    def decide(self, line: LineBackend, i: int) -> int:
        acts = line.actions
        for a in (acts.unload, acts.load):
            if line.is_valid(i, a):
                return a
        lo, hi = line.areas[i]
        g, last = line.gripper(i), line.n_stations - 1
        machine = line.machine
        if g < 0:
            goals = [
                s
                for s in range(lo, hi + 1)
                if (s == 0 and line.ci_count) or (0 < s < last and machine[s] == 2)
            ]
        else:
            goals = [
                s
                for s in range(lo, hi + 1)
                if (s == last and g == line.n_steps)
                or (0 < s < last and line.station_step[s] == g and machine[s] == 0)
            ]
        goals = [s for s in goals if line.is_valid(i, s)]
        if goals and self.rng.random() < 0.8:
            return int(self.rng.choice(goals))
        valid = [
            a for a in range(acts.n) if a not in (acts.load, acts.unload) and line.is_valid(i, a)
        ]
        return int(self.rng.choice(valid))


generated_lines = st.builds(
    lambda seed, products, kinematics: generate_line(
        seed, products=products, kinematics=kinematics
    ),
    seed=st.integers(0, 2**31 - 1),
    products=st.sampled_from([0, 0, 2, 3]),
    kinematics=st.booleans(),
)


class LegCounter:
    """A line tracer (the hooks of :mod:`gantry_sb3.sim.trace`) counting each loader's legs of
    motion: a drive that stops on the way and goes on has two."""

    def __init__(self, n_loaders: int) -> None:
        self.legs = [0] * n_loaders

    def move(self, t: float, loader: int, frm: int, to: int, depart: float, arrive: float) -> None:
        self.legs[loader] += 1

    def start(self, *_: object) -> None: ...
    def end(self, *_: object) -> None: ...
    def block(self, *_: object) -> None: ...
    def unblock(self, *_: object) -> None: ...
    def machine(self, *_: object) -> None: ...
    def arrival(self, *_: object) -> None: ...


@GENERATED
@given(cfg=generated_lines, play_seed=st.integers(0, 1000))
def test_action_end_is_when_the_action_ends(cfg: LineConfig, play_seed: int) -> None:
    """An action neither blocked nor a wait ends exactly at its planned end, a wait no later.

    With kinematics each stop on the way costs time, and the plan knows only the stop it has:
    a drive that stopped at most once (two legs) ends exactly as planned, one that had to stop
    again no earlier.
    """
    line = make_line(cfg, play_seed)
    counter = LegCounter(line.n_loaders)
    line.trace = counter
    player = BusyPlayer(play_seed)
    planned = [np.nan] * line.n_loaders
    ends = 0
    while (i := line.next_request(900.0)) >= 0:
        done = line.completion[i]
        legs = counter.legs[i]
        if done.kind == Kind.WAIT:
            assert line.time <= planned[i] + 1e-9
        elif done.action >= 0 and not done.blocked:
            if cfg.kinematics is None or done.kind != Kind.DRIVE or legs <= 2:
                assert line.time == pytest.approx(planned[i], abs=1e-9), done
                ends += 1
            else:
                assert line.time >= planned[i] - 1e-9, done
        assert line.action_end(i) == line.time  # requesting: no action
        counter.legs[i] = 0
        line.apply(i, player.decide(line, i))
        planned[i] = line.action_end(i)
        assert planned[i] > line.time
    assert ends > 0


def test_longest_action_of_the_default_line() -> None:
    # the drive over the whole track (10.75 s) beats the wait timeout (10 s) and every drive
    # across a work area (at most 6.25 s, Station_C -> Conveyor_Out)
    assert longest_action(Line(LineConfig(), seed=0)) == LONGEST_ACTION


# ---------------------------------------------------------------------------- names and bounds
@GENERATED
@given(cfg=generated_lines, play_seed=st.integers(0, 1000))
def test_generated_lines_stay_in_bounds(cfg: LineConfig, play_seed: int) -> None:
    """Names match the vectors; every observation lies in its Box, and the times need no
    clipping on the built-in line (the scales are really the longest action and processing)."""
    line = make_line(cfg, play_seed)
    env = EnvConfig(observation="anticipating")
    decisions = [LoaderDecision(line, i, env) for i in range(line.n_loaders)]
    single = GlobalDecision(line, env)
    assert len(single.describe()) == single.size == single.space.shape[0]
    for d in decisions:
        names = d.observation.describe()
        assert len(names) == d.observation.size == d.observation.space.shape[0]
        assert len(set(names)) == len(names)
    longest = longest_action(line)
    times = cfg.product_processing_times
    longest_processing = max(max(t) for t in times) + cfg.processing_spread
    player = BusyPlayer(play_seed)
    while (i := line.next_request(900.0)) >= 0:
        now = line.time
        obs = decisions[i].observe()
        assert obs in decisions[i].observation.space, decisions[i].observation.describe()
        assert single.observe(i) in single.space
        for j in range(line.n_loaders):
            assert 0.0 <= line.action_end(j) - now <= longest + 1e-9
        for s in range(1, line.n_stations - 1):
            if line.machine[s] == MachineState.PROCESSING:
                assert 0.0 <= line.expected_finish[s] - now <= longest_processing + 1e-9
        # ... and the features are those times over these scales
        values = dict(zip(decisions[i].observation.describe(), obs, strict=True))
        for j in (i - 1, i + 1):
            if 0 <= j < line.n_loaders:
                want = (line.action_end(j) - now) / longest
                assert values[f"L{j + 1}.remaining"] == pytest.approx(want, abs=1e-6)
        lo, hi = line.areas[i]
        for s in range(max(lo, 1), min(hi, line.n_stations - 2) + 1):
            if line.machine[s] == MachineState.PROCESSING:
                want = (line.expected_finish[s] - now) / longest_processing
                got = values[f"{line.station_names[s]}.remaining"]
                assert got == pytest.approx(want, abs=1e-6)
        if lo == 0:
            assert values["Conveyor_In.queue"] == pytest.approx(
                line.ci_count / cfg.conveyor_in_capacity
            )
        line.apply(i, player.decide(line, i))


@pytest.mark.parametrize(
    "name", ["exp2-restricted", "exp5-failures-restricted", "three-loaders-4x2"]
)
def test_anticipating_names(name: str) -> None:
    line = make_line(load_run_config(name).line, 0)
    for i in range(line.n_loaders):
        local = make_observation("local", line, i).describe()
        ahead = make_observation("anticipating", line, i).describe()
        extra = ahead[len(local) :]
        lo, hi = line.areas[i]
        machines = [
            f"{line.station_names[s]}.remaining"
            for s in range(max(lo, 1), min(hi, line.n_stations - 2) + 1)
        ]
        neighbours = [j for j in (i - 1, i + 1) if 0 <= j < line.n_loaders]
        want = [f for j in neighbours for f in (f"L{j + 1}.remaining", f"L{j + 1}.brings")]
        want += ["Conveyor_In.queue"] if lo == 0 else []
        assert extra == want + machines
    plain = global_observation(line).describe()
    timed = GlobalDecision(line, EnvConfig(observation="anticipating")).describe()
    n = line.n_loaders
    assert timed[: len(plain)] == plain and timed[-n:] == [f"request=L{j + 1}" for j in range(n)]
    extra = timed[len(plain) : -n]
    assert extra[:n] == [f"L{j + 1}.remaining" for j in range(n)]
    assert extra[n] == "Conveyor_In.queue" and len(extra) == n + 1 + line.n_stations - 2


def test_kinds_are_the_config_values() -> None:
    assert get_args(EnvConfig.model_fields["observation"].annotation) == KINDS
    assert EnvConfig(observation="anticipating").observation == "anticipating"
    assert EnvConfig().observation == "local"
    line = Line(LineConfig(), seed=0)
    with pytest.raises(ValueError, match="unknown observation 'ahead'"):
        make_observation("ahead", line, 0)


# ---------------------------------------------------------------------------- defaults unchanged
# SHA-256 (first 16 hex digits) of every observation of a recorded episode, recorded with the
# code before the anticipating option existed: 20 min, line seed 3, BusyPlayer(3); at each
# request the requesting loader's per-agent observation, then the single agent's. They change
# only if the default observations change, or the simulator's dynamics do (then re-record).
RECORDED = {
    ("exp2-restricted", "local"): (694, "eb2220ba2ba836fd"),
    ("exp2-restricted", "global"): (694, "7f01bef203d9c120"),
    ("exp5-failures-restricted", "local"): (696, "bb67d90f96275b5b"),
    ("exp5-failures-restricted", "global"): (696, "40cf7849aa8300ca"),
    ("three-loaders-4x2", "local"): (1234, "5a7bb5c74d17313f"),
    ("three-loaders-4x2", "global"): (1234, "a393bf841cb4f0b8"),
    ("exp1-all-stations", "local"): (540, "5578466573edcbfe"),
    ("exp1-all-stations", "global"): (540, "17d121548f122d5d"),
}


@pytest.mark.parametrize(("name", "kind"), sorted(RECORDED))
def test_default_observations_unchanged(name: str, kind: str) -> None:
    line = make_line(load_run_config(name).line, 3)
    env = EnvConfig(observation=kind)
    decisions = [LoaderDecision(line, i, env) for i in range(line.n_loaders)]
    single = GlobalDecision(line, env)
    player = BusyPlayer(3)
    digest = hashlib.sha256()
    requests = 0
    while (i := line.next_request(1200.0)) >= 0:
        digest.update(decisions[i].observe().tobytes())
        digest.update(single.observe(i).tobytes())
        requests += 1
        line.apply(i, player.decide(line, i))
    assert (requests, digest.hexdigest()[:16]) == RECORDED[(name, kind)]
