"""The upper bound (gantry_sb3.sim.bound, docs/bound.md): hand-computed terms, and that no
controller ever finishes more parts than it allows, in any episode."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import load_line_config, preset_names
from gantry_sb3.learning.evaluation import MaskedRandom
from gantry_sb3.sim import (
    FifoController,
    HeuristicController,
    Line,
    LineConfig,
    LoaderConfig,
    RandomController,
)
from gantry_sb3.sim import bound as bound_module
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.wrappers import EnvConfig


def _terms(cfg: LineConfig, seconds: float) -> dict[str, float]:
    return {t.name: t.count for t in throughput_bound(cfg, seconds).terms}


# ---- hand-computed lines ---------------------------------------------------------------------

# One loader, Conveyor_In -1 s- A -2 s- B -3 s- Conveyor_Out (track positions 0, 1, 3, 6), one
# machine per step, load = unload = 1 s, processing 5 s, a part every 4 s, no overhead.
SINGLE = LineConfig(
    steps=2,
    machines_per_step=1,
    travel_times=[1.0, 2.0, 3.0],
    load_time=1.0,
    unload_time=1.0,
    processing_times=5.0,
    arrival_interval=4.0,
    loaders=[LoaderConfig(area=("Conveyor_In", "Conveyor_Out"))],
)


def test_terms_of_one_loader_on_single_machine_steps() -> None:
    b = throughput_bound(SINGLE, 600.0)
    # Start-up: load 1, drive 1, unload 1, process 5 (A ready at 8), load 1, drive 2, unload 1,
    # process 5 (B ready at 17), load 1, drive 3, unload 1: first delivery at 22 s.
    assert b.first_delivery_seconds == pytest.approx(22.0)
    t = _terms(SINGLE, 600.0)
    assert t["arrivals"] == pytest.approx(1 + (600 - 22) / 4)  # 145.5
    # A: unloads from 2 s, its part needs 13 s after the load (drive 2, unload 1, process 5,
    # load 1, drive 3, unload 1); per part 1 + 5 + 1 plus a handover of the shorter adjacent
    # segment (1 s): (600 - 2 - 13 + 1) / 8.
    assert t["machines of step 1"] == pytest.approx(586 / 8)
    # B: unloads from 11 s, 4 s to the delivery; handover 2 s: (600 - 11 - 4 + 2) / 9.
    assert t["machines of step 2"] == pytest.approx(587 / 9)
    # The loader: 3 carries of 2 s handling and the track out and back (2 x 6 s) per part;
    # window 600 s plus the area's length (6 s) for the one crossing that needs no return.
    assert t["loader 1"] == pytest.approx(606 / 18)
    assert t["all resources together"] == pytest.approx(606 / 18)
    assert (b.max_finished, b.binding) == (33, "loader 1")
    assert b.per_hour == pytest.approx(33 * 6.0)
    assert b.long_run_per_hour == pytest.approx(3600 / 18)
    assert [tt.max_finished for tt in b.terms] == [145, 73, 65, 33, 33]


# Two loaders with disjoint areas: loader 1 Conveyor_In..B (fills step 1), loader 2 A..
# Conveyor_Out. Track positions 0, 1, 2, 4, 6; step 1 = A, B; step 2 = C. Load 1 s, unload 2 s,
# drive overhead 0.5 s, processing 8 +- 2 s and 6 +- 2 s, arrivals uniform in [3, 9] s.
DISJOINT = LineConfig(
    steps=2,
    machines_per_step=[2, 1],
    travel_times=[1.0, 1.0, 2.0, 2.0],
    load_time=1.0,
    unload_time=2.0,
    drive_overhead=0.5,
    processing_times=[8.0, 6.0],
    processing_spread=2.0,
    arrival_interval=(3.0, 9.0),
    loaders=[
        LoaderConfig(area=("Conveyor_In", "Station_B")),
        LoaderConfig(area=("Station_A", "Conveyor_Out")),
    ],
)


def test_terms_with_overhead_and_stochastic_times() -> None:
    b = throughput_bound(DISJOINT, 1000.0)
    # Shortest processing 6 s and 4 s. A ready at 1 + 0.5 + 1 + 2 + 6 = 10.5, B at 11.5; C's
    # first unload at 15 (from either), ready at 21; first delivery 21 + 1 + 0.5 + 2 + 2.
    assert b.first_delivery_seconds == pytest.approx(26.5)
    t = _terms(DISJOINT, 1000.0)
    assert t["arrivals"] == pytest.approx(1 + (1000 - 26.5) / 3)  # shortest interval 3 s
    # A and B: per part 2 + 6 + 1, handover 0.5 + 1; windows 1000 - 2.5 - 15 and 1000 - 3.5 - 14.
    assert t["machines of step 1"] == pytest.approx(2 * (982.5 + 1.5) / 10.5)
    # C: per part 2 + 4 + 1, handover 0.5 + 2; window 1000 - 15 - 4.5.
    assert t["machines of step 2"] == pytest.approx((980.5 + 2.5) / 9.5)
    # Loader 1: per carry 1 + 2 handling, 0.5 overhead, 0.5 between carries, twice the drive:
    # least via A (2 x 1 s) = 6 s; window from 0 to 21 s before the end (B's part), + area
    # length 2 + 0.5.
    assert t["loader 1"] == pytest.approx((1000 - 21 + 2 + 0.5) / 6)
    # Loader 2: via B (4 + 2 x 2) then C -> Conveyor_Out (4 + 2 x 2) = 16 s; its first load no
    # earlier than A's first part (10.5 s); + area length 5 + 0.5.
    assert t["loader 2"] == pytest.approx((1000 - 10.5 + 5 + 0.5) / 16)
    assert t["loaders sharing the work"] == pytest.approx(995 / 16)
    assert (b.max_finished, b.binding) == (62, "loader 2")


def test_the_most_favourable_split_on_exp2() -> None:
    cfg = load_line_config("exp2-restricted")
    b = throughput_bound(cfg, 7200.0)
    t = {tt.name: tt.count for tt in b.terms}
    assert b.first_delivery_seconds == pytest.approx(60.75)
    # Per part through C / D: loader 1 10 + 2 x 4.5 = 19 s / 10 + 2 x 5.75 = 21.5 s, loader 2
    # 10 + 2 x 6.25 = 22.5 s / 10 + 2 x 5 = 20 s. Windows: loader 1 7200 - 35 + 5.75, loader 2
    # 7200 - 34.5 + 6.25.
    b1, b2 = 7200 - 35 + 5.75, 7200 - 34.5 + 6.25
    assert t["loader 1"] == pytest.approx(b1 / 19)
    assert t["loader 2"] == pytest.approx(b2 / 20)
    # Splitting a share s through C balances 21.5 - 2.5 s = 20 + 2.5 s (s = 0.30); the two
    # budgets together then pay 41.5 s per part.
    assert t["loaders sharing the work"] == pytest.approx((b1 + b2) / 41.5)
    assert t["all resources together"] == pytest.approx((b1 + b2) / 41.5)
    assert t["arrivals"] == pytest.approx(1 + (7200 - 60.75) / 10)
    assert (b.max_finished, b.per_hour) == (345, pytest.approx(172.5))
    assert b.binding == "loaders sharing the work"
    assert b.long_run_per_hour == pytest.approx(3600 / 20.75)
    # The best-known cycle on this line, 42.5 s per 2 parts, stays below the long-run rate.
    assert b.long_run_per_hour > 2 * 3600 / 42.5


def test_an_episode_shorter_than_the_start_up_allows_nothing() -> None:
    b = throughput_bound(SINGLE, 21.9)
    assert (b.max_finished, b.per_hour, b.binding) == (0, 0.0, "start-up")
    assert throughput_bound(SINGLE, 22.0).max_finished == 1


def test_the_certificate_equals_the_linear_programme() -> None:
    for cfg in [load_line_config(p) for p in ("exp1-all-stations", "exp6-five-steps")] + [
        generate_line(s) for s in range(40)
    ]:
        m = bound_module._model(cfg, 3600.0)
        certified, primal = bound_module._lp_limit(m, m.loaders_with_arcs, True, True)
        assert certified == pytest.approx(primal, rel=1e-9, abs=1e-9)


def test_percent_of_bound() -> None:
    b = throughput_bound(load_line_config("exp2-restricted"), 7200.0)
    assert b.percent(86.25) == pytest.approx(50.0)
    assert b.percent(172.5) == pytest.approx(100.0)
    assert math.isnan(throughput_bound(SINGLE, 10.0).percent(0.0))


@pytest.mark.parametrize("seconds", [0.0, -5.0, math.inf, math.nan])
def test_episode_length_must_be_positive_and_finite(seconds: float) -> None:
    with pytest.raises(ValueError, match="positive finite"):
        throughput_bound(SINGLE, seconds)


def test_as_dict_keeps_the_old_keys_and_adds_the_terms() -> None:
    d = throughput_bound(load_line_config("exp1-all-stations"), 3600.0).as_dict()
    for key in ("per_hour", "max_finished", "episode_seconds", "binding", "limits_per_hour"):
        assert key in d
    assert [t["name"] for t in d["terms"]] == list(d["limits_per_hour"])
    json.dumps(d)


# ---- the bound holds for every controller -----------------------------------------------------


def _controllers(seed: int) -> list[object]:
    return [
        FifoController(),
        HeuristicController(),
        MaskedRandom(EnvConfig(), seed),
        RandomController(seed),
    ]


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    flood=st.sampled_from([None, 2.0, 5.0]),
    seconds=st.one_of(st.floats(20.0, 400.0), st.floats(400.0, 2400.0)),
)
def test_no_controller_beats_the_bound_on_generated_lines(
    seed: int, flood: float | None, seconds: float
) -> None:
    cfg = generate_line(seed, arrival_load=flood)
    b = throughput_bound(cfg, seconds)
    line = Line(cfg, seed=seed)
    for controller in _controllers(seed):
        line.reset(seed)
        stats = line.run(controller, until=seconds)  # type: ignore[arg-type]
        assert stats.finished <= b.max_finished, (type(controller).__name__, b.as_dict())
        assert stats.throughput_per_hour <= b.per_hour + 1e-9


@pytest.mark.parametrize("name", preset_names())
def test_no_controller_beats_the_bound_on_presets(name: str) -> None:
    cfg = load_line_config(name)
    for seconds in (75.0, 7200.0):
        b = throughput_bound(cfg, seconds)
        line = Line(cfg, seed=3)
        for controller in _controllers(3):
            line.reset(3)
            stats = line.run(controller, until=seconds)  # type: ignore[arg-type]
            assert stats.finished <= b.max_finished, (name, seconds, type(controller).__name__)


# ---- the command --------------------------------------------------------------------------------

runner = CliRunner()


def test_bound_command_prints_every_term_and_the_binding_one() -> None:
    res = runner.invoke(app, ["bound", "-p", "exp2-restricted", "--hours", "2"])
    assert res.exit_code == 0, res.output
    b = throughput_bound(load_line_config("exp2-restricted"), 7200.0)
    assert f"{b.per_hour:.1f} parts/h" in res.stdout
    assert f"binding: {b.binding}" in res.stdout
    for t in b.terms:
        line = next(x for x in res.stdout.splitlines() if t.name in x and x[2:].startswith(t.name))
        assert f"{t.max_finished}" in line and f"{t.per_hour:.1f}" in line
        assert line.startswith("*") == (t.name == b.binding)
    js = runner.invoke(app, ["bound", "-p", "exp2-restricted", "--json"])
    d = json.loads(js.stdout)
    assert d["max_finished"] == b.max_finished and d["hours"] == 2.0


@pytest.mark.parametrize("hours", ["inf", "nan", "0", "-1", "-inf"])
def test_bound_command_refuses_bad_hours_in_one_line(hours: str) -> None:
    res = runner.invoke(app, ["bound", "-p", "exp2-restricted", "--hours", hours])
    assert res.exit_code == 2
    assert res.stdout == ""
    assert res.stderr.startswith("error: --hours") and res.stderr.strip().count("\n") == 0
