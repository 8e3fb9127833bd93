"""Model selection during training: best.zip by greedy validation (issue 12, item 2)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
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


class _RollbackModel(_Model):
    """A model whose ``set_parameters`` takes back the episode a saved file names."""

    def set_parameters(self, path: str) -> None:
        self.version = int(Path(path).read_text())


def test_rollback_puts_the_best_models_back_but_not_at_the_end(tmp_path: Path) -> None:
    stats = run_episode(make_line(LineConfig(), 0), FifoController(), 600.0)
    models = [_RollbackModel(), _RollbackModel()]
    # validations at episodes 2, 4, 6, 8, 10: 6 falls below 0.9 × 30, 8 only below 30, and
    # 10 (the last) below 0.9 × 30 too
    scores = iter([10.0, 30.0, 20.0, 28.0, 5.0])
    run = RunDirectory(tmp_path / "run")
    run.root.mkdir()
    rec = EpisodeRecorder(
        run, models, 2, target_episodes=10, validate=lambda: next(scores), validate_every=2,
        rollback_below=0.9, tensorboard=False,
    )  # fmt: skip
    seen = []
    for e in range(10):
        for m in models:
            m.version += 1  # one episode of training
        seen.append(models[0].version)
        rec.report(0, e, stats, 0.0)
        rec.report(1, e, stats, 0.0)
    rec.close()
    # After episode 6 both models went back to episode 4's, then trained on from there.
    assert seen == [1, 2, 3, 4, 5, 6, 5, 6, 7, 8]
    assert [m.version for m in models] == [8, 8]  # the last validation rolls nothing back
    assert rec.rollbacks == 1 and rec.state()["rollbacks"] == 1
    assert rec.best_score == 30.0 and rec.best_episode == 4


def test_rollback_restores_the_masked_dqn(tmp_path: Path) -> None:
    import gymnasium as gym
    import numpy as np

    from gantry_sb3.learning.dqn import MaskedDQN

    model = MaskedDQN("MlpPolicy", gym.make("CartPole-v1"), learning_starts=0, train_freq=4, seed=0)
    run = RunDirectory(tmp_path / "run")
    run.root.mkdir()
    scores = iter([50.0, 10.0])
    rec = EpisodeRecorder(
        run, [model], 1, target_episodes=10, validate=lambda: next(scores), validate_every=1,
        rollback_below=0.5, tensorboard=False,
    )  # fmt: skip
    obs = np.linspace(-0.05, 0.05, 4 * 16, dtype=np.float32).reshape(16, 4)
    rec._validate(1)  # the best: saved
    best_q = model.q_net(model.q_net.obs_to_tensor(obs)[0]).detach().numpy().copy()
    model.learn(400)  # the weights move on
    moved_q = model.q_net(model.q_net.obs_to_tensor(obs)[0]).detach().numpy()
    assert not np.allclose(moved_q, best_q)
    rec._validate(2)  # 10 < 0.5 × 50: back to the best
    rec.close()
    back_q = model.q_net(model.q_net.obs_to_tensor(obs)[0]).detach().numpy()
    np.testing.assert_allclose(back_q, best_q, rtol=1e-6)
    target_q = model.q_net_target(model.q_net.obs_to_tensor(obs)[0]).detach().numpy()
    assert np.isfinite(target_q).all() and rec.rollbacks == 1
    if model._fast_q is not None:  # the numpy mirror decides on the restored weights too
        np.testing.assert_allclose(model._fast_q(obs), best_q, rtol=1e-5, atol=1e-6)


def test_rollback_needs_validated_selection() -> None:
    from gantry_sb3.config.run import TrainingConfig

    with pytest.raises(ValueError, match="rollback_below needs best_by: validation"):
        TrainingConfig(best_by="moving_average", rollback_below=0.9)
    assert TrainingConfig(rollback_below=0.9).rollback_below == 0.9
