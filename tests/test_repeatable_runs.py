"""A fixed seed gives the same run (the trainer's promise for threaded learning): every
comparison of options in docs/results-lines.md pairs runs on the same line and seed, which
only measures the option if a run repeats without it."""

from __future__ import annotations

import csv
from pathlib import Path

import torch as th

from gantry_sb3.config import load_run_config
from gantry_sb3.learning.models import load_model
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer


def _train(root: Path, seed: int) -> tuple[list[dict[str, str]], list[dict[str, th.Tensor]]]:
    # The benchmark's learner (rule warm-up, pre-training, margin loss, rule share) on three
    # loaders, with validation choosing best.zip: each draws from the run's generators.
    agent = {
        "learning_starts": 200,
        "buffer_size": 5_000,
        "epsilon_decay": 0.8,
        "guide_rule": "auto",
        "pretrain_steps": 50,
        "margin_loss_weight": 1.0,
        "rule_share": 0.5,
    }
    training = {"episodes": 6, "validate_every": 2, "validation_episodes": 2, "seed": seed}
    cfg = load_run_config(
        "products-three-loaders",
        overrides={
            "env": {"episode_minutes": 4.0, "rule_hint": ["fifo", "heuristic"]},
            "agent": agent,
            "training": training,
        },
    )
    run = RunDirectory(root)
    run.create()
    Trainer(cfg, run).run()
    with (root / "metrics.csv").open() as f:
        rows = [{k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(f)]
    weights = [
        load_model("dqn", run.model_path(i, name)).q_net.state_dict()
        for i in range(len(cfg.line.loaders))
        for name in ("best", "final")
    ]
    return rows, weights


def _same(a: list[dict[str, th.Tensor]], b: list[dict[str, th.Tensor]]) -> bool:
    return all(th.equal(x[k], y[k]) for x, y in zip(a, b, strict=True) for k in x)


def test_a_fixed_seed_repeats_the_run(tmp_path: Path) -> None:
    rows, weights = _train(tmp_path / "a", seed=3)
    again_rows, again_weights = _train(tmp_path / "b", seed=3)
    assert len(rows) == 6 and rows == again_rows
    assert _same(weights, again_weights)
    other_rows, other_weights = _train(tmp_path / "c", seed=4)
    assert other_rows != rows and not _same(weights, other_weights)
