"""Sweeps: grid parsing and trial configs, one trial without Ray, a tiny sweep on Ray Tune.

The Ray test (a local runtime, 2 seeds x 2 values of tiny trials, one of which crashes, then a
resume) is skipped where Ray is not installed (``pip install 'gantry-sb3[ray]'``).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import typer
import yaml
from typer.testing import CliRunner, Result

from gantry_sb3 import cli
from gantry_sb3.cli.sweep import sweep_command
from gantry_sb3.cli.sweep_results import episodes_to_fraction
from gantry_sb3.cli.sweep_trial import (
    EVALUATION_FILE,
    FAULT_ENV,
    SWEEP_FILE,
    TUNE_METRIC,
    Validation,
    run_trial,
)
from gantry_sb3.config.files import ConfigError, load_preset
from gantry_sb3.config.grid import build_trials, parse_axis, parse_grid
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.rundir import RunDirectory, read_metrics

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs Ray Tune: pip install 'gantry-sb3[ray]'"
)

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000},
    "training": {"episodes": 3, "best_window": 2},
}
QUICK_VALIDATION = ["--val-episodes", "2", "--val-hours", "0.1"]


def sweep(*args: str) -> Result:
    """``gantry-sb3 sweep ARGS`` on an app registered the way cli/app.py does it."""
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.callback()(lambda: None)  # a command group, so the command is called by its name
    app.command("sweep")(sweep_command)
    return CliRunner().invoke(app, ["sweep", *args])


# ---- grid and trials ------------------------------------------------------------------------
def test_grid_values_are_yaml_scalars() -> None:
    assert parse_axis("agent.learning_rate=1e-3,5e-4").values == (0.001, 0.0005)
    assert parse_axis("agent.net_arch=[64,64],[32]").values == ([64, 64], [32])
    assert parse_axis("training.sarl=true,false").values == (True, False)
    assert parse_axis("agent.epsilon_decay=null,0.9").values == (None, 0.9)
    assert parse_axis("rewards.function=default,graduated").labels == ("default", "graduated")


def test_keys_resolve_into_their_section() -> None:
    assert parse_axis("rewards.function=default").path == ("env", "rewards", "function")
    assert parse_axis("learning_rate=1e-3").path == ("agent", "learning_rate")
    assert parse_axis("env.rewards.function=default").path == ("env", "rewards", "function")


def test_nested_values_merge_into_the_preset() -> None:
    trials = build_trials(
        "exp4-drive-penalty", None, parse_grid(["rewards.function=default,graduated"]), seeds=2
    )
    assert [(t.config.env.rewards.function, t.seed) for t in trials] == [
        ("default", 0), ("default", 1), ("graduated", 0), ("graduated", 1),
    ]  # fmt: skip
    # The preset's other reward settings survive the override.
    assert {t.config.env.rewards.drive_penalty for t in trials} == {"consecutive"}
    assert len({t.name for t in trials}) == 4
    assert trials[0].name == "rewards.function=default_s0"


def test_line_preset_switches_the_base_preset() -> None:
    axes = parse_grid(["line.preset=exp1-all-stations,exp2-restricted", "agent.gamma=0.9"])
    trials = build_trials(None, None, axes, seeds=1, episodes=7)
    areas = [t.config.line.loaders[0].area for t in trials]
    assert areas == [
        tuple(load_preset(p)["line"]["loaders"][0]["area"])
        for p in ("exp1-all-stations", "exp2-restricted")
    ]
    assert {(t.config.agent.gamma, t.config.training.episodes) for t in trials} == {(0.9, 7)}
    assert trials[0].name == "line.preset=exp1-all-stations_s0"  # single values stay out of names
    with pytest.raises(ConfigError, match="use it with --preset"):
        build_trials(None, Path("x.yaml"), axes, seeds=1)


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (["nosuchkey=1"], "nosuchkey is in no section"),
        (["seed=1,2"], "the seeds come from --seeds"),
        (["agent.learning_rate"], "expected KEY=VALUE"),
        (["agent.learning_rate=1e-3,-1"], "agent.learning_rate: Input should be greater than 0"),
        (["env.rewards.functon=default"], "env.rewards.functon: Extra inputs"),
        (["agent.gamma=0.9,0.9"], "repeated"),
        (["env.rewards={function: graduated}", "rewards.function=default"], "overlaps"),
    ],
)
def test_bad_grids_fail_before_any_training(grid: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build_trials(None, None, parse_grid(grid), seeds=1)


def test_episodes_to_95_percent_of_the_best_moving_average() -> None:
    # Moving averages over 2 episodes: 5, 15, 20, 20 (episodes 2..5); 95% of 20 first at episode 4.
    assert episodes_to_fraction([0, 10, 20, 20, 20], window=2) == 4
    assert episodes_to_fraction([0.0, 0.0], window=10) is None  # nothing finished
    assert episodes_to_fraction([], window=10) is None


def test_without_ray_the_command_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # what find_spec sees without the extra
    res = sweep("--seeds", "1")
    assert res.exit_code == 2
    assert "pip install 'gantry-sb3[ray]'" in res.output
    assert len(res.output.strip().splitlines()) == 1


# ---- one trial, without Ray ------------------------------------------------------------------
def test_a_trial_reports_every_episode_and_writes_its_evaluation(tmp_path: Path) -> None:
    cfg = load_run_config("exp2-restricted", overrides=TINY)
    reports: list[dict[str, float]] = []
    out = run_trial(cfg, tmp_path / "run", Validation(episodes=2, hours=0.1), report=reports.append)
    assert [r["episode"] for r in reports] == [1, 2, 3]
    tput = [r["throughput_per_hour"] for r in reports]
    assert reports[-1][TUNE_METRIC] == pytest.approx(sum(tput[-2:]) / 2)
    saved = json.loads((tmp_path / "run" / EVALUATION_FILE).read_text())
    assert saved == json.loads(json.dumps(out))
    assert saved["episodes"] == 2 and saved["seed"] == 10_000
    assert len(saved["best"]["actions_per_hour"]) == 2
    assert saved["final"]["throughput_per_hour"]["n"] == 2


# ---- a tiny sweep on Ray Tune ----------------------------------------------------------------
def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@needs_ray
def test_tiny_sweep_reports_a_failed_trial_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    base = {"line": load_preset("exp2-restricted")["line"], **TINY}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(base))
    args = [
        "-c", str(tmp_path / "tiny.yaml"), "--seeds", "2", "--grid", "agent.learning_rate=1e-3,5e-4",
        *QUICK_VALIDATION, "--out", str(tmp_path / "runs"), "--name", "tiny",
    ]  # fmt: skip
    root = tmp_path / "runs" / "tiny"
    broken = "agent.learning_rate=5e-4_s1"
    monkeypatch.setenv(FAULT_ENV, broken)  # Ray's workers inherit it from this process

    res = sweep(*args)
    assert res.exit_code == 1, res.output
    assert f"{broken} FAILED" in res.output
    assert f"`{broken}`: RuntimeError: fault injected" in res.output
    done = [
        "agent.learning_rate=1e-3_s0",
        "agent.learning_rate=1e-3_s1",
        "agent.learning_rate=5e-4_s0",
    ]
    for name in done:  # ordinary run directories, plus the evaluation
        run = RunDirectory(root / name)
        assert [r["episode"] for r in read_metrics(run.metrics_path)] == [1, 2, 3]
        assert run.read_state()["episode"] == 3
        for i in (0, 1):
            assert run.model_path(i, "best").is_file() and run.model_path(i, "final").is_file()
        ev = json.loads((run.root / EVALUATION_FILE).read_text())
        assert ev["episodes"] == 2 and set(ev) >= {"best", "final"}
    assert not (root / broken / EVALUATION_FILE).exists()
    seeds = {
        yaml.safe_load((root / n / "config.yaml").read_text())["training"]["seed"] for n in done
    }
    assert seeds == {0, 1}

    points = {r["agent.learning_rate"]: r for r in _rows(root / "results.csv")}
    assert (points["1e-3"]["done"], points["1e-3"]["failed"]) == ("2", "0")
    assert (points["5e-4"]["done"], points["5e-4"]["failed"]) == ("1", "1")
    assert "fault injected" in points["5e-4"]["errors"]
    assert all(points[v]["best_mean"] != "" and points[v]["final_mean"] != "" for v in points)
    assert [r["status"] for r in _rows(root / "trials.csv")] == ["done", "done", "done", "failed"]
    assert "| 5e-4 | 1/2 |" in (root / "results.md").read_text()

    # The existing evaluate command reads a trial's run directory.
    ev = CliRunner().invoke(
        cli.app, ["evaluate", str(root / done[0]), "--episodes", "1", "--hours", "0.05", "--json"]
    )
    assert ev.exit_code == 0, ev.output

    # Same name without --resume, or --resume with other options: refused before Ray starts.
    again = sweep(*args)
    assert again.exit_code == 2 and "--resume it" in again.output
    other = sweep(*args, "--resume", "--episodes", "4")
    assert other.exit_code == 2 and "other trials" in other.output

    # Resume: only the failed trial runs again.
    monkeypatch.delenv(FAULT_ENV)
    before = {n: (root / n / EVALUATION_FILE).stat().st_mtime_ns for n in done}
    res = sweep(*args, "--resume")
    assert res.exit_code == 0, res.output
    assert "3 of 4 trials finished already" in res.output
    assert "1 trial(s)" in res.output
    assert before == {n: (root / n / EVALUATION_FILE).stat().st_mtime_ns for n in done}
    assert (root / broken / EVALUATION_FILE).is_file()
    assert [r["done"] for r in _rows(root / "results.csv")] == ["2", "2"]
    assert json.loads((root / SWEEP_FILE).read_text())["validation"]["episodes"] == 2
