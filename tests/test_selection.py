"""Model selection during training: best.zip by greedy validation (issue 12, item 2)."""

from __future__ import annotations

import csv
from pathlib import Path

import yaml
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.files import load_preset
from gantry_sb3.learning.recorder import EpisodeRecorder
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.sim import FifoController, LineConfig, make_line, run_episode


class _Model:
    """Stands in for an SB3 model: ``save`` writes the episode it has been trained to."""

    def __init__(self) -> None:
        self.version = 0
        self.num_timesteps = 0

    def save(self, path: Path) -> None:
        Path(path).write_text(str(self.version))


def test_validated_selection_keeps_the_maximum(tmp_path: Path) -> None:
    stats = run_episode(make_line(LineConfig(), 0), FifoController(), 600.0)
    model = _Model()
    scores = iter([10.0, 30.0, 20.0, 30.0, 25.0])  # validations at episodes 2, 4, 6, 8, 10
    run = RunDirectory(tmp_path / "run")
    run.root.mkdir()
    rec = EpisodeRecorder(
        run, [model], 2, target_episodes=10, validate=lambda: next(scores), validate_every=2,
        tensorboard=False,
    )  # fmt: skip
    for e in range(10):
        model.version = e + 1
        rec.report(0, e, stats, 0.0)
    rec.close()
    assert rec.best_score == 30.0 and rec.best_episode == 8  # the tie at 8 takes the later
    assert run.model_path(0, "best").read_text() == "8"
    assert rec.last_validation == (10, 25.0)


def test_moving_average_selection_stays_as_the_option(tmp_path: Path) -> None:
    stats = run_episode(make_line(LineConfig(), 0), FifoController(), 600.0)
    rec = EpisodeRecorder(
        RunDirectory(tmp_path), [_Model()], 2, target_episodes=3, best_window=2, tensorboard=False
    )
    for e in range(3):
        rec.report(0, e, stats, 0.0)
    rec.close()
    assert rec.validate is None and rec.best_episode == 2  # the first full window
    assert rec.best_score == stats.throughput_per_hour


def _config(tmp_path: Path, best_by: str) -> Path:
    data = load_preset("exp2-restricted")
    data["env"] = {**data.get("env", {}), "episode_minutes": 3}
    data["training"] = {**data.get("training", {}), "best_by": best_by, "validate_every": 3,
                        "validation_minutes": 10}  # fmt: skip
    path = tmp_path / f"{best_by}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]


def test_validation_picks_best_without_changing_training(tmp_path: Path) -> None:
    runner = CliRunner()
    outputs = {}
    for best_by in ("validation", "moving_average"):
        result = runner.invoke(
            app,
            ["train", "-c", str(_config(tmp_path, best_by)), "--episodes", "6",
             "--run-dir", str(tmp_path / best_by), "--no-progress"],
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        outputs[best_by] = result.output
    assert "best validated" in outputs["validation"]
    assert "best moving average" in outputs["moving_average"]
    validated = RunDirectory(tmp_path / "validation").read_state()
    assert validated["best_episode"] in (3, 6)
    assert (tmp_path / "validation" / "agent_0" / "best.zip").is_file()
    # The validations run on lines of their own: training sees exactly the same episodes.
    assert _metrics(tmp_path / "validation") == _metrics(tmp_path / "moving_average")
