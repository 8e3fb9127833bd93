"""The simulator's clone and the look-ahead planner (issue 13)."""

from __future__ import annotations

import pytest

from gantry_sb3.config.files import load_line_config
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim import HeuristicController, Line, make_line, run_episode
from gantry_sb3.sim.bound import throughput_bound
from gantry_sb3.sim.generator import generate_line
from gantry_sb3.sim.planner import RolloutPlanner, line_value

STOCHASTIC = LineConfig(arrival_interval=(8.0, 12.0), processing_spread=2.0)
FAILING = load_line_config("exp5-failures-restricted")


def _played(line: Line, seconds: float) -> Line:
    run_episode(line, HeuristicController(), seconds)
    return line


@pytest.mark.parametrize(
    "cfg", [LineConfig(), STOCHASTIC, FAILING], ids=["fixed", "random", "failures"]
)
def test_clone_has_the_same_future(cfg: LineConfig) -> None:
    line = _played(make_line(cfg, 7), 900.0)
    fork = line.clone()
    ours = run_episode(line, HeuristicController(), 3600.0)
    theirs = run_episode(fork, HeuristicController(), 3600.0)
    assert ours.deliveries == theirs.deliveries and ours.destroyed == theirs.destroyed
    assert ours.actions == theirs.actions and ours.blocked_time == theirs.blocked_time


def test_clone_is_independent_of_the_original() -> None:
    line = _played(make_line(FAILING, 3), 600.0)
    before = (line.time, list(line.machine), line.ci_count, line.finished, line.stats().actions)
    run_episode(line.clone(), HeuristicController(), 3000.0)
    assert (
        line.time,
        list(line.machine),
        line.ci_count,
        line.finished,
        line.stats().actions,
    ) == before


def test_clone_with_a_seed_samples_a_future_of_its_own() -> None:
    line = _played(make_line(STOCHASTIC, 5), 600.0)
    a = run_episode(line.clone(seed=1), HeuristicController(), 3600.0).deliveries
    b = run_episode(line.clone(seed=1), HeuristicController(), 3600.0).deliveries
    real = run_episode(line.clone(), HeuristicController(), 3600.0).deliveries
    assert a == b  # the same seed, the same sampled future
    assert a != real  # and not the real one


@pytest.mark.parametrize(
    "preset", ["exp2-restricted", "exp5-failures-restricted", "three-loaders-4x2"]
)
def test_rollout_at_horizon_zero_is_the_base_policy(preset: str) -> None:
    cfg = load_line_config(preset)
    base = run_episode(make_line(cfg, 11), HeuristicController(), 1800.0)
    plan = run_episode(make_line(cfg, 11), RolloutPlanner(horizon=0.0), 1800.0)
    assert plan.deliveries == base.deliveries and plan.actions == base.actions


def test_rollout_is_deterministic_for_a_seed() -> None:
    def run(seed: int) -> list[float]:
        planner = RolloutPlanner(horizon=20.0, samples=2, seed=seed)
        return run_episode(make_line(FAILING, 2), planner, 600.0).deliveries

    assert run(4) == run(4)


def test_rollout_plays_forks_and_never_touches_the_line_it_plans_for() -> None:
    line = make_line(LineConfig(), 0)
    planner = RolloutPlanner(horizon=30.0)
    stats = run_episode(line, planner, 600.0)
    assert planner.rollouts > 0 and stats.finished > 0
    assert stats.invalid == [0] * line.n_loaders  # it only ever picks actions the line can do


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_rollout_stays_below_the_bound_on_generated_lines(seed: int) -> None:
    cfg = generate_line(seed)
    hours = 0.1
    stats = run_episode(make_line(cfg, seed), RolloutPlanner(horizon=15.0, samples=1), hours * 3600)
    assert stats.finished <= throughput_bound(cfg, hours * 3600).per_hour * hours + 1e-9


def test_line_value_on_a_scripted_state() -> None:
    # exp2's line: 3 steps (K + 1 = 4 stages). Loader 1 loads at Conveyor_In and unloads into
    # Station_A (step 1); then, halfway through the 10 s processing, the value counts the
    # workpiece as 0 steps done plus half a step: 0.5 / 4.
    line = make_line(LineConfig(), 0)
    acts = line.actions
    assert line.next_request(1e9) == 0
    assert line_value(line) == 0.0
    line.apply(0, acts.load)  # Conveyor_In has its first workpiece at t = 0
    assert line.next_request(1e9) == 1
    line.apply(1, acts.wait)
    while (i := line.next_request(1e9)) != 0:
        line.apply(i, acts.wait)
    assert line.gripper(0) == 0 and line_value(line) == 0.0  # held, no step done yet
    line.apply(0, 1)  # drive to Station_A
    while (i := line.next_request(1e9)) != 0:
        line.apply(i, acts.wait)
    line.apply(0, acts.unload)
    while (i := line.next_request(1e9)) != 0:
        line.apply(i, acts.wait)
    started = line.time  # the unload is done: processing started now
    assert line_value(line) == pytest.approx(0.0)
    line.apply(0, acts.wait)
    while line.time < started + 5.0:
        i = line.next_request(started + 5.0)
        if i < 0:
            break
        line.apply(i, acts.wait)
    assert line.time == pytest.approx(started + 5.0)
    assert line_value(line) == pytest.approx(0.5 / 4)


def test_bad_planner_options_are_refused() -> None:
    with pytest.raises(ValueError, match="horizon"):
        RolloutPlanner(horizon=-1.0)
    with pytest.raises(ValueError, match="horizon"):
        RolloutPlanner(horizon=float("inf"))
    with pytest.raises(ValueError, match="samples"):
        RolloutPlanner(samples=0)


def test_watchdog_hands_a_stalled_line_to_the_base_policy() -> None:
    # stall_seconds 0: the line counts as stalled from the first request on, so the planner
    # plays the heuristic throughout although it looks ahead.
    cfg = load_line_config("exp5-failures-restricted")
    base = run_episode(make_line(cfg, 4), HeuristicController(), 900.0)
    planner = RolloutPlanner(horizon=60.0, stall_seconds=0.0)
    plan = run_episode(make_line(cfg, 4), planner, 900.0)
    assert plan.deliveries == base.deliveries and planner.rollouts == 0


def test_default_watchdog_follows_the_lines_fastest_cycle() -> None:
    line = make_line(LineConfig(), 0)
    planner = RolloutPlanner()
    planner.reset(line)
    cycle = 3600.0 / throughput_bound(LineConfig(), 3600.0).long_run_per_hour
    assert planner.stall_seconds == pytest.approx(max(60.0, 5 * cycle))


def test_the_cli_states_the_planners_defaults() -> None:
    # The CLI keeps its own copy (it starts without importing the simulator): they must agree.
    from gantry_sb3.cli import simulate

    planner = RolloutPlanner()
    assert planner.horizon == simulate.DEFAULT_HORIZON
    assert planner.samples == simulate.DEFAULT_SAMPLES
