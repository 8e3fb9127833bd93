"""FIFO and the heuristic keep every generated line running (they are the baselines of issue 12).

Before these rules made room for a neighbour and waited only between their neighbours, they
stalled on about a quarter of the generated lines: two idle loaders waiting for each other on
shared machines, or three jammed on the track. A stalled rule is no baseline.
"""

from __future__ import annotations

import pytest

from gantry_sb3.config.files import load_line_config
from gantry_sb3.sim import FifoController, HeuristicController, Line
from gantry_sb3.sim.generator import generate_line

HOURS = 2.0


def _deliveries(config, controller, seed: int = 0) -> list[float]:
    line = Line(config, seed=seed)
    line.reset(seed)
    return line.run(controller, HOURS * 3600.0).deliveries


@pytest.mark.parametrize("rule", [FifoController, HeuristicController])
@pytest.mark.parametrize("seed", range(0, 80, 2))
def test_rules_deliver_until_the_end_on_generated_lines(rule, seed: int) -> None:
    # Seeds where the old rules stalled are among these (e.g. 0, 20, 26, 32, 40, 66).
    deliveries = _deliveries(generate_line(seed), rule())
    assert deliveries, f"{rule.__name__} delivered nothing on generated line {seed}"
    assert deliveries[-1] > 0.75 * HOURS * 3600.0, (
        f"{rule.__name__} stopped delivering at {deliveries[-1]:.0f} s on generated line {seed}"
    )


def test_an_idle_loader_makes_room_for_a_job_only_its_neighbour_can_carry() -> None:
    # Loader 0 serves Conveyor_In -> step 1 (A, B); loader 1 serves step 1 -> step 2 (C).
    # With both step-1 machines finished, loader 0 has no job and, parked at B, stood between
    # loader 1 and A's workpiece for good.
    config = generate_line(9101, loaders=2, stochastic=False, failures=False, overlap=False)
    assert config.machines == [2, 1] and [ld.area for ld in config.loaders] == [
        ("Conveyor_In", "Station_B"),
        ("Station_A", "Conveyor_Out"),
    ]
    for rule in (FifoController, HeuristicController):
        assert len(_deliveries(config, rule())) > 100


@pytest.mark.parametrize("preset", ["exp2-restricted", "three-loaders-4x2"])
def test_rules_still_reach_the_best_known_cycle_on_presets(preset: str) -> None:
    # The room-making must not cost the study's line its cycle (166/h, 42.5 s per 2 parts + start-up)
    config = load_line_config(preset)
    assert len(_deliveries(config, FifoController())) >= 158 * HOURS
