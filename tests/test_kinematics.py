"""The optional motion model (issue 16): station positions in metres, maximum speed,
acceleration and deceleration; drives follow the trapezoidal or triangular velocity profile.

Closed-form drive times (accelerating, triangular, asymmetric ramps, a stop on the way), the
passing times the track claims use, config errors, and property tests: track safety (claims
disjoint, loaders in order at their physical positions), blocking and the deadlock rule, time
monotone, every episode ending and the bound holding on random kinematic lines.
"""

from __future__ import annotations

import json
import math
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import ConfigError, load_line_config
from gantry_sb3.config.line import KinematicsConfig
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.evaluation import MaskedRandom
from gantry_sb3.sim import (
    FifoController,
    HeuristicController,
    Kind,
    Line,
    LineConfig,
    LoaderConfig,
    RandomController,
    make_line,
    run_episode,
)
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.wrappers import EnvConfig

CI, A, B, C, D, E, F, OUT = range(8)


# ============================================================================ the profile
def test_trapezoidal_drive_reaches_full_speed() -> None:
    kin = KinematicsConfig(max_speed=2.0, acceleration=1.0, deceleration=4.0)
    # Ramps: 2 m to reach 2 m/s (2 s), 0.5 m to stop (0.5 s); 10 m: 7.5 m cruise (3.75 s).
    assert kin.drive_time(10.0) == pytest.approx(2.0 + 3.75 + 0.5)
    assert kin.drive_time(2.5) == pytest.approx(2.5)  # just reaches full speed
    # Passing times: accelerating (s = a t^2 / 2), cruising, braking.
    assert kin.passing_time(10.0, 0.5) == pytest.approx(1.0)
    assert kin.passing_time(10.0, 2.0) == pytest.approx(2.0)
    assert kin.passing_time(10.0, 6.0) == pytest.approx(2.0 + 2.0)
    assert kin.passing_time(10.0, 9.5) == pytest.approx(6.25 - 0.5)  # 0.5 m to go: 0.5 s
    assert kin.passing_time(10.0, 10.0) == kin.drive_time(10.0)


def test_triangular_drive_never_reaches_full_speed() -> None:
    kin = KinematicsConfig(max_speed=5.0, acceleration=1.0)  # deceleration = acceleration
    # 2 m: accelerate 1 m (sqrt 2 s, peak sqrt 2 m/s), brake 1 m: 2 sqrt 2 s.
    assert kin.drive_time(2.0) == pytest.approx(2.0 * math.sqrt(2.0))
    assert kin.passing_time(2.0, 1.0) == pytest.approx(math.sqrt(2.0))
    assert kin.passing_time(2.0, 1.5) == pytest.approx(2 * math.sqrt(2.0) - 1.0)
    asym = KinematicsConfig(max_speed=5.0, acceleration=1.0, deceleration=3.0)
    # peak v: v^2 / 2 + v^2 / 6 = 2 -> v = sqrt 3; t = v / 1 + v / 3
    v = math.sqrt(3.0)
    assert asym.drive_time(2.0) == pytest.approx(v + v / 3.0)


@given(
    st.floats(0.1, 5.0),
    st.floats(0.1, 5.0),
    st.floats(0.1, 5.0),
    st.floats(0.01, 50.0),
)
def test_the_profile_is_monotone_continuous_and_never_faster_than_full_speed(v, a, b, d) -> None:
    kin = KinematicsConfig(max_speed=v, acceleration=a, deceleration=b)
    total = kin.drive_time(d)
    assert total >= d / v - 1e-12
    xs = np.linspace(0.0, d, 41)
    ts = [kin.passing_time(d, float(x)) for x in xs]
    assert ts[0] == 0.0 and ts[-1] == pytest.approx(total)
    assert all(t2 >= t1 - 1e-12 for t1, t2 in pairwise(ts))
    # covering any stretch takes at least its length at full speed
    assert all(
        t2 - t1 >= (x2 - x1) / v - 1e-9
        for t1, t2, x1, x2 in zip(ts, ts[1:], xs, xs[1:], strict=False)
    )
    # a drive in two legs from rest to rest pays a second profile
    assert kin.drive_time(d / 3) + kin.drive_time(2 * d / 3) >= total - 1e-12


# ============================================================================ in the simulator
def kinematic_line(positions: list[float], **kw: object) -> LineConfig:
    kin = {"positions": positions, "max_speed": 1.0, "acceleration": 1.0}
    kin.update(kw.pop("kin", {}))  # type: ignore[arg-type]
    return LineConfig(kinematics=kin, **kw)


def _request(line: Line, loader: int):  # type: ignore[no-untyped-def]
    i = line.next_request()
    assert i == loader, (i, loader, line.time)
    return line.completion[i]


POSITIONS = [0.0, 1.0, 2.0, 4.0, 5.0, 7.0, 8.0, 12.0]


def test_a_drive_takes_its_profile_time_plus_the_overhead() -> None:
    cfg = kinematic_line(
        POSITIONS,
        loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
        drive_overhead=0.3,
    )
    kin = cfg.kinematics
    line = Line(cfg, 0)
    _request(line, 0)
    line.apply(0, D)  # 5 m: 1 s up, 3 m cruise, 1 s down
    c = _request(line, 0)
    assert c.kind == Kind.DRIVE and c.valid
    assert c.action_seconds == pytest.approx(0.3 + 5.0 + 1.0)
    assert c.action_seconds == pytest.approx(0.3 + kin.drive_time(5.0))
    line.apply(0, C)  # 1 m back: triangular, 2 s
    assert _request(line, 0).action_seconds == pytest.approx(0.3 + 2.0)
    assert (
        line.travel_time(C, OUT) == pytest.approx(kin.drive_time(8.0)) == line.travel_time(OUT, C)
    )
    # an invalid drive (outside the area) lasts what the drive would have
    assert line.layout.travel_time(CI, OUT) == pytest.approx(13.0)


def test_a_drive_that_stops_in_front_of_a_neighbour_pays_the_stop() -> None:
    """Loader 1 at Conveyor_In drives to D while loader 2 stands at A and then drives away to
    F: loader 1 can first only plan up to A (the station before loader 2's claim), stops there
    at rest, and drives on A -> D from rest: two profiles, not the direct one."""
    positions = [0.0, 5.0, 5.3, 5.6, 5.9, 6.2, 6.5, 10.0]
    cfg = kinematic_line(
        positions,
        loaders=[
            LoaderConfig(area=("Conveyor_In", "Station_F")),
            LoaderConfig(area=("Station_A", "Conveyor_Out")),
        ],
    )
    kin = cfg.kinematics
    line = Line(cfg, 0)
    _request(line, 0)
    line.apply(0, D)  # blocked at once by loader 2 standing at A
    _request(line, 1)
    line.apply(1, F)  # loader 2 leaves: loader 1 plans CI -> A
    c = _request(line, 1)  # loader 2 arrives at F first (1.5 m)
    assert c.action_seconds == pytest.approx(kin.drive_time(1.5))
    line.apply(1, line.actions.wait)
    c = _request(line, 0)
    assert c.blocked and line.loader_pos(0) == D
    direct = kin.drive_time(5.9)
    with_stop = kin.drive_time(5.0) + kin.drive_time(0.9)
    assert c.action_seconds == pytest.approx(with_stop)
    assert with_stop > direct + 0.5


def test_the_segment_model_stays_the_default() -> None:
    line = Line(LineConfig(loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))]), 0)
    assert line.layout.kinematics is None
    assert line.travel_time(CI, D) == pytest.approx(5.75)  # the study's sum of segments
    assert line.layout.leg(CI, D)[D] == line.travel_time(CI, D)


def test_kinematic_preset_is_slower_than_its_segment_twin_and_keeps_the_bound() -> None:
    kin = load_line_config("exp2-kinematic")
    plain = load_line_config("exp2-restricted")
    assert kin.model_copy(update={"kinematics": None}) == plain
    for make in (FifoController, HeuristicController):
        k = run_episode(make_line(kin, 0), make(), 7200.0)
        p = run_episode(make_line(plain, 0), make(), 7200.0)
        assert k.finished < p.finished
        assert k.finished <= throughput_bound(kin, 7200.0).max_finished
    assert throughput_bound(kin, 7200.0).per_hour < throughput_bound(plain, 7200.0).per_hour


# ============================================================================ config errors
BAD = [
    ({"kinematics": {"max_speed": 1.0, "acceleration": 1.0, "positions": [0, 1, 2]}},
     "kinematics.positions: 3 positions given, the line has 8 stations"),
    ({"kinematics": {"max_speed": 1.0, "acceleration": 1.0, "positions": [0, 1, 2, 2, 3, 4, 5, 6]}},
     "kinematics.positions: Station_C at 2 m is not right of Station_B at 2 m"),
    ({"kinematics": {"max_speed": 0.0, "acceleration": 1.0}}, "kinematics.max_speed"),
    ({"kinematics": {"max_speed": 1.0}}, "kinematics.acceleration"),
    ({"kinematics": {"max_speed": 1.0, "acceleration": 1.0, "deceleration": -1}}, "kinematics.deceleration"),
    ({"travel_times": [1.0] * 7, "kinematics": {"max_speed": 1.0, "acceleration": 1.0,
                                                "positions": list(range(8))}},
     "kinematics.positions: give station positions or travel_times, not both"),
    ({"kinematics": {"max_speed": 1.0, "acceleration": 1e9, "positions": [0, 1e-9, 1, 2, 3, 4, 5, 6]}},
     "kinematics: the drive Conveyor_In -> Station_A takes less than 0.001 s"),
]  # fmt: skip


@pytest.mark.parametrize(("line", "message"), BAD)
def test_kinematics_config_errors_name_the_field(tmp_path, line: dict, message: str) -> None:
    path = tmp_path / "line.yaml"
    path.write_text(json.dumps({"line": line}))
    with pytest.raises(ConfigError) as err:
        load_run_config(config=path)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_positions_default_to_the_segment_times_at_full_speed() -> None:
    cfg = LineConfig(kinematics={"max_speed": 2.0, "acceleration": 1.0})
    assert cfg.positions_m == pytest.approx([0.0, 3.0, 5.5, 9.0, 11.5, 15.0, 17.5, 21.5])


# ============================================================================ properties
def physical_position(line: Line, i: int) -> float:
    """Loader i's position in metres now, from its motion state and the profile."""
    ld = line._loaders[i]
    x = line.layout.positions_m
    kin = line.layout.kinematics
    if not ld.moving or line.time <= ld.t_dep:
        return x[ld.pos]
    dist = abs(x[ld.stop] - x[ld.pos])
    t = line.time - ld.t_dep
    # invert the passing time by bisection (it is monotone)
    lo, hi = 0.0, dist
    for _ in range(60):
        mid = (lo + hi) / 2
        if kin.passing_time(dist, mid) <= t:
            lo = mid
        else:
            hi = mid
    return x[ld.pos] + ld.dir * lo


def check(line: Line, last: float) -> float:
    t = line.time
    assert t >= last
    claims = [line.occupied(i) for i in range(line.n_loaders)]
    for i, (lo, hi) in enumerate(claims):
        a_lo, a_hi = line.areas[i]
        assert a_lo <= lo <= hi <= a_hi
    for i in range(line.n_loaders - 1):
        assert claims[i][1] < claims[i + 1][0], (t, claims)
        assert physical_position(line, i) < physical_position(line, i + 1), t
    s = line.stats()
    assert s.arrived == s.queued + s.in_machines + s.in_grippers + s.finished + s.destroyed
    return t


def settled(line: Line) -> None:
    """At a request: a blocked loader's way really is taken by the neighbour blocking it."""
    for i in range(line.n_loaders):
        if line.loader_blocked(i):
            j = line.blocked_by(i)
            lo, hi = line.occupied(j)
            assert lo <= line.loader_pos(i) + (j - i) <= hi


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["fifo", "heuristic", "masked", "random", "any"]),
    st.booleans(),
)
def test_track_safety_blocking_and_the_bound_under_kinematics(seed, kind, products) -> None:
    cfg = generate_line(seed, kinematics=True, products=2 if products else 0)
    until = 900.0
    line = Line(cfg, seed)
    rng = np.random.default_rng(seed)
    controller = {
        "fifo": FifoController(),
        "heuristic": HeuristicController(),
        "masked": MaskedRandom(EnvConfig(), seed),
        "random": RandomController(seed),
        "any": None,
    }[kind]
    if controller is not None:
        controller.reset(line)
    state = {"t": 0.0}
    process = line._process

    def checked(ev):  # type: ignore[no-untyped-def]
        process(ev)
        state["t"] = check(line, state["t"])

    line._process = checked  # type: ignore[method-assign]
    decisions = 0
    while True:
        i = line.next_request(until)
        state["t"] = check(line, state["t"])
        settled(line)
        if i < 0:
            break
        c = line.completion[i]
        if c.kind == Kind.DRIVE and c.valid and line.loader_pos(i) != c.action:
            assert c.blocked  # only the deadlock rule ends a drive short of its target
        a = int(rng.integers(line.actions.n)) if controller is None else controller.decide(line, i)
        line.apply(i, a)
        decisions += 1
        assert decisions < 20 * until * line.n_loaders + 100
    assert line.time == until
    assert line.finished <= throughput_bound(cfg, until).max_finished


def test_simulate_and_bound_commands_on_the_kinematic_preset() -> None:
    runner = CliRunner()
    res = runner.invoke(
        app, ["simulate", "-p", "exp2-kinematic", "--episodes", "1", "--hours", "0.5", "--json"]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert 0 < out["throughput_per_hour"]["mean"] <= out["bound_per_hour"]
    assert "products" not in out
