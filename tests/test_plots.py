"""`plot`: training curve, time between deliveries, action frequencies; its one-line errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from gantry_sb3.cli.figures import (
    delivery_intervals,
    load_training_run,
    moving_average,
    plot_training,
    run_labels,
    validate,
)
from gantry_sb3.cli.options import Which
from gantry_sb3.cli.plot import plot_command
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

TINY = {
    "env": {"episode_minutes": 2.0},
    "agent": {"learning_starts": 100, "buffer_size": 5_000},
    "training": {"episodes": 4, "best_window": 2},
}

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.callback()
def _root() -> None:
    """Subcommands, as in the real CLI."""


app.command("plot")(plot_command)
runner = CliRunner()


def invoke(*args: str | Path) -> tuple[int, str, str]:
    res = runner.invoke(app, ["plot", *map(str, args)])
    return res.exit_code, res.stdout, res.stderr


def train(root: Path, **training: object) -> Path:
    over = {k: dict(v) for k, v in TINY.items()}
    over["training"].update(training)
    run = RunDirectory(root)
    run.create()
    Trainer(load_run_config("exp2-restricted", overrides=over), run).run()
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("runs")
    return {
        "threaded": train(base / "threaded"),
        "replay": train(base / "replay", seed=1, save_replay=True),
        "sarl": train(base / "sarl", sarl=True),
    }


def assert_png(path: Path, min_bytes: int = 5_000) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > min_bytes, (path, len(data))


def test_one_run_writes_three_figures_into_its_plots_dir(runs: dict[str, Path]) -> None:
    run = runs["threaded"]
    code, out, err = invoke(run)
    assert code == 0, err
    for name in ("training_throughput.png", "deliveries.png", "actions_threaded.png"):
        assert_png(run / "plots" / name)
        assert f"wrote {run / 'plots' / name}" in out
    assert err == ""


def test_runs_overlaid(runs: dict[str, Path], tmp_path: Path) -> None:
    code, _, err = invoke(runs["threaded"], runs["replay"], "-o", tmp_path, "--model", "final")
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "actions_replay.png",
        "actions_threaded.png",
        "deliveries.png",
        "training_throughput.png",
    ]
    for p in tmp_path.iterdir():
        assert_png(p)
    loaded = [load_training_run(runs[k]) for k in ("threaded", "replay")]
    fig = plot_training(loaded, tmp_path / "again.png")
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend[0] == "threaded" and "replay" in legend
    assert any(s.startswith('threaded: "best" saved at episode ') for s in legend)


def test_single_agent_run(runs: dict[str, Path], tmp_path: Path) -> None:
    code, _, err = invoke(runs["sarl"], "-o", tmp_path)
    assert code == 0, err
    for name in ("training_throughput.png", "deliveries.png", "actions_sarl.png"):
        assert_png(tmp_path / name)
    v = validate(load_training_run(runs["sarl"]), Which.best, seed=0, episodes=1, hours=0.1)
    assert len(v.actions.per_agent) == 2  # one model, counted per loader it decided for
    assert all(sum(c.values()) > 0 for c in v.actions.per_agent)


def test_action_counts_from_replay_memory_or_greedy_play(runs: dict[str, Path]) -> None:
    with_replay = validate(load_training_run(runs["replay"]), Which.best, seed=0, hours=0.1)
    assert with_replay.actions.source.startswith("replay memory")
    greedy = validate(load_training_run(runs["threaded"]), Which.best, seed=0, hours=0.1)
    assert greedy.actions.source.startswith("greedy best models")
    for v in (with_replay, greedy):
        names = [list(c) for c in v.actions.per_agent]
        assert names[0][0] == "drive Conveyor_In" and names[1][-4] == "drive Conveyor_Out"
        assert [n[-3:] for n in names] == [["load", "unload", "wait"]] * 2


def test_not_a_run_directory(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    for path, why in ((tmp_path / "empty", "no config.yaml or metrics.csv"),
                      (tmp_path / "missing", "no such directory")):  # fmt: skip
        code, out, err = invoke(path, "-o", tmp_path / "out")
        assert code != 0
        assert err.strip() == f"error: {path} is not a run directory ({why})"
        assert out == ""


def test_empty_metrics(runs: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(runs["threaded"] / "config.yaml", run)
    for content in ("", "episode,throughput_per_hour\n"):
        (run / "metrics.csv").write_text(content)
        code, _, err = invoke(run)
        assert code != 0
        assert err.strip() == f"error: {run / 'metrics.csv'} has no episodes"
    assert not (run / "plots" / "training_throughput.png").exists()


def test_missing_models_still_give_the_training_curve(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    run = tmp_path / "copy"
    run.mkdir()
    for name in ("config.yaml", "metrics.csv", "checkpoint/state.json"):
        (run / name).parent.mkdir(exist_ok=True)
        shutil.copy(runs["threaded"] / name, run / name)
    code, out, err = invoke(run)
    assert code == 0
    assert err.strip().splitlines() == [
        f"warning: {run} has no agent_0/best.zip and no agent_1/best.zip; "
        "skipping its delivery and action plots"
    ]
    assert_png(run / "plots" / "training_throughput.png")
    assert sorted(p.name for p in (run / "plots").iterdir()) == ["training_throughput.png"]
    assert out.strip() == f"wrote {run / 'plots' / 'training_throughput.png'}"


def test_moving_average_and_intervals() -> None:
    assert moving_average(np.array([2.0, 4.0, 6.0, 8.0]), 2).tolist() == [2.0, 3.0, 5.0, 7.0]
    t, gap = delivery_intervals([70.0, 80.0, 110.0, 700.0], until=600.0)
    assert t.tolist() == [80.0, 110.0] and gap.tolist() == [10.0, 30.0]
    assert delivery_intervals([], until=600.0)[0].size == 0


def test_labels_name_repeated_run_dirs_by_their_parent(tmp_path: Path) -> None:
    assert run_labels([tmp_path / "a", tmp_path / "b"]) == ["a", "b"]
    assert run_labels([tmp_path / "x" / "run", tmp_path / "y" / "run"]) == ["x/run", "y/run"]


def test_unreadable_model_zip_is_a_one_line_error(runs: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "broken"
    shutil.copytree(runs["threaded"], run)
    (run / "agent_0" / "best.zip").write_bytes(b"not a zip")
    code, _, err = invoke(run, "-o", tmp_path / "out")
    assert code != 0
    assert len(err.strip().splitlines()) == 1
    assert err.startswith(f"error: cannot load the models of {run}: ")
