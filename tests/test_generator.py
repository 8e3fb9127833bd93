"""The seeded family of lines (gantry_sb3.sim.generator) and `gantry-sb3 generate`."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.run import load_run_config
from gantry_sb3.sim import FifoController, Line, LineConfig
from gantry_sb3.sim.generator import (
    family_member_seed,
    generate_line,
    line_family,
    line_file_mapping,
    shares_transfer,
    transfer_loaders,
)

seeds = st.integers(0, 2**32 - 1)


def _is_stochastic(cfg: LineConfig) -> tuple[bool, bool]:
    return isinstance(cfg.arrival_interval, tuple), cfg.processing_spread > 0


@settings(max_examples=200, deadline=None)
@given(seed=seeds)
def test_valid_deterministic_and_every_loader_has_work(seed: int) -> None:
    cfg = generate_line(seed)
    assert cfg == generate_line(seed)
    assert LineConfig(**cfg.model_dump()) == cfg  # passes validation again from plain data
    assert 1 <= len(cfg.loaders) <= 4
    assert 2 <= cfg.steps <= 5
    assert all(1 <= m <= 3 for m in cfg.machines)
    who = transfer_loaders(cfg)
    assert all(who), "every transfer needs a loader"
    for i in range(len(cfg.loaders)):
        assert any(i in w for w in who), f"loader {i} has no transfer"
    # Arrivals are not absurdly faster than the slowest step can take them (the drawn arrival
    # load is at most 1.15 of a capacity estimate that is never below the machines').
    iv = cfg.arrival_interval
    mean_iv = (iv[0] + iv[1]) / 2 if isinstance(iv, tuple) else iv
    cycle = max(
        (cfg.unload_time + p + cfg.load_time) / m
        for p, m in zip(cfg.step_processing_times, cfg.machines, strict=True)
    )
    assert mean_iv >= cycle / 1.15 - 0.01


@settings(max_examples=150, deadline=None)
@given(
    seed=seeds,
    loaders=st.integers(1, 4),
    stochastic=st.booleans(),
    failures=st.booleans(),
    overlap=st.booleans(),
    overhead=st.booleans(),
)
def test_pinned_features_are_honoured(
    seed: int, loaders: int, stochastic: bool, failures: bool, overlap: bool, overhead: bool
) -> None:
    if overlap and loaders == 1:
        with pytest.raises(ValueError, match="overlap needs at least 2 loaders"):
            generate_line(seed, loaders=1, overlap=True)
        return
    cfg = generate_line(
        seed,
        loaders=loaders,
        stochastic=stochastic,
        failures=failures,
        overlap=overlap,
        drive_overhead=overhead,
    )
    assert len(cfg.loaders) == loaders
    assert _is_stochastic(cfg) == (stochastic, stochastic)
    assert cfg.failures.enabled == failures
    assert (cfg.drive_overhead > 0) == overhead
    if loaders > 1:
        assert shares_transfer(cfg) == overlap
    assert cfg.steps >= loaders - 1


def test_pins_of_shape_and_load() -> None:
    cfg = generate_line(5, loaders=2, steps=4, machines=[1, 3, 2, 2])
    assert (len(cfg.loaders), cfg.steps, cfg.machines) == (2, 4, [1, 3, 2, 2])
    flooded = generate_line(5, arrival_load=3.0, stochastic=False)
    normal = generate_line(5, arrival_load=1.0, stochastic=False)
    assert flooded.arrival_interval == pytest.approx(normal.arrival_interval / 3, abs=0.01)
    a = generate_line(11, stochastic_arrivals=True, stochastic_processing=False)
    assert _is_stochastic(a) == (True, False)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"loaders": 4, "steps": 2}, "4 loaders need at least 3 work steps"),
        ({"loaders": 0}, "loaders must be 1..4"),
        ({"steps": 6}, "steps must be 2..5"),
        ({"machines": [1, 4]}, "machines per step must be 1..3"),
        ({"steps": 3, "machines": [1, 2]}, "2 entries for 3 steps"),
        ({"arrival_load": 0.0}, "arrival_load must be a positive number"),
        ({"arrival_load": float("inf")}, "arrival_load must be a positive number"),
    ],
)
def test_impossible_options_are_refused(options: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        generate_line(0, **options)  # type: ignore[arg-type]


def test_negative_seed_is_refused() -> None:
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_line(-1)
    with pytest.raises(ValueError, match="non-negative integer"):
        line_family(2, -3)


def test_family_covers_the_ranges() -> None:
    family = line_family(300, seed=0)
    assert {len(c.loaders) for c in family} == {1, 2, 3, 4}
    assert {c.steps for c in family} == {2, 3, 4, 5}
    assert {m for c in family for m in c.machines} == {1, 2, 3}
    assert any(len(set(c.machines)) > 1 for c in family), "unequal machine counts per step"
    multi = [c for c in family if len(c.loaders) > 1]
    assert {shares_transfer(c) for c in multi} == {True, False}, "overlapping and disjoint areas"
    assert {_is_stochastic(c)[0] for c in family} == {True, False}, "both arrival kinds"
    assert {_is_stochastic(c)[1] for c in family} == {True, False}, "both processing kinds"
    assert {c.failures.enabled for c in family} == {True, False}
    assert {c.drive_overhead > 0 for c in family} == {True, False}
    # Wide ranges: handling and processing times differ by far more than the study's line.
    loads = [c.load_time for c in family]
    procs = [p for c in family for p in c.step_processing_times]
    assert max(loads) / min(loads) > 5
    assert max(procs) / min(procs) > 10
    assert len({tuple(c.travel_times or ()) for c in family}) == len(family)


def test_family_members_do_not_depend_on_the_family_size() -> None:
    small, large = line_family(3, seed=9), line_family(8, seed=9)
    assert small == large[:3]
    assert large[5] == generate_line(family_member_seed(9, 5))
    assert line_family(4, seed=9, loaders=2) == [
        generate_line(family_member_seed(9, k), loaders=2) for k in range(4)
    ]
    assert len({c.model_dump_json() for c in large}) == len(large)


def test_fifo_finishes_parts_on_most_lines() -> None:
    family = line_family(60, seed=2024)
    finished = [Line(cfg, seed=0).run(FifoController(), until=1800.0).finished for cfg in family]
    share = sum(f > 0 for f in finished) / len(family)
    # FIFO deadlocks on some 3- and 4-loader lines (a loader with nothing to do stays on the
    # machine its neighbour needs); the family keeps those rare.
    assert share >= 0.75, finished
    few = [f for f, c in zip(finished, family, strict=True) if len(c.loaders) <= 2]
    assert sum(f > 0 for f in few) >= 0.9 * len(few), finished


@settings(max_examples=40, deadline=None)
@given(seed=seeds)
def test_config_file_round_trips(seed: int) -> None:
    cfg = generate_line(seed)
    text = yaml.safe_dump(line_file_mapping(cfg, "x"), sort_keys=False, default_flow_style=None)
    data = yaml.safe_load(text)
    assert set(data) == {"description", "line"}
    assert LineConfig(**data["line"]) == cfg


runner = CliRunner()


def test_generate_command_writes_a_file_train_accepts(tmp_path: Path) -> None:
    out = tmp_path / "line.yaml"
    res = runner.invoke(
        app,
        ["generate", "--seed", "7", "--loaders", "3", "--stochastic", "--failures", "-o", str(out)],
    )
    assert res.exit_code == 0, res.output
    cfg = load_run_config(config=out)  # the same validation as `train -c`
    assert cfg.line == generate_line(7, loaders=3, stochastic=True, failures=True)
    assert "seed 7" in cfg.description
    printed = runner.invoke(
        app, ["generate", "--seed", "7", "--loaders", "3", "--stochastic", "--failures"]
    )
    assert printed.exit_code == 0
    assert printed.stdout == out.read_text()
    assert runner.invoke(app, ["generate", "--seed", "7", "--disjoint"]).exit_code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seed", "-1"], "--seed must be 0 or more"),
        (["--seed", "1", "--loaders", "4", "--steps", "2"], "4 loaders need at least 3"),
        (["--seed", "1", "--loaders", "1", "--overlap"], "overlap needs at least 2 loaders"),
        (["--seed", "1", "--arrival-load", "nan"], "arrival_load must be a positive number"),
    ],
)
def test_generate_command_refuses_bad_input_in_one_line(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "line.yaml"
    res = runner.invoke(app, ["generate", *args, "-o", str(out)])
    assert res.exit_code == 2
    assert res.stderr.strip().count("\n") == 0 and message in res.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_generate_command_keeps_existing_files(tmp_path: Path) -> None:
    out = tmp_path / "line.yaml"
    out.write_text("mine")
    res = runner.invoke(app, ["generate", "--seed", "1", "-o", str(out)])
    assert res.exit_code == 2 and "exists" in res.stderr
    assert out.read_text() == "mine"
    res = runner.invoke(app, ["generate", "--seed", "1", "-o", str(out), "--overwrite"])
    assert res.exit_code == 0
    assert load_run_config(config=out).line == generate_line(1)
    res = runner.invoke(app, ["generate", "--seed", "1", "-o", str(tmp_path / "no" / "x.yaml")])
    assert res.exit_code == 2 and "not a directory" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["line.yaml"]
