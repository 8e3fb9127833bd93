"""benchmarks/probe_values.py: action gaps on the model's own inputs, values against returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from test_suite import _load_benchmark
from test_train import tiny, train

from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.evaluation import evaluate_models, load_agent

probe = _load_benchmark("probe_values")


class _Model:
    """Q-values fixed per call; predicts the best allowed action."""

    device = th.device("cpu")

    def __init__(self, q: list[float]) -> None:
        self.q = th.tensor([q])

    def q_net(self, obs: th.Tensor) -> th.Tensor:
        return self.q

    def predict(
        self, obs: np.ndarray, deterministic: bool = True, action_masks: np.ndarray | None = None
    ) -> tuple[np.ndarray, None]:
        q = np.where(action_masks, self.q.numpy()[0], -np.inf)
        return np.array(int(q.argmax())), None


def test_gap_is_best_minus_second_allowed_and_skips_single_choices() -> None:
    records: list[tuple[float, float]] = []
    recorder = probe.GapRecorder(_Model([4.0, 9.0, 6.5, 1.0]), records)
    action, _ = recorder.predict(np.zeros(3), action_masks=np.array([1, 0, 1, 1], dtype=bool))
    assert int(action) == 2  # the model's own choice passes through
    recorder.predict(np.zeros(3), action_masks=np.array([0, 1, 0, 0], dtype=bool))
    assert records == [(pytest.approx(2.5), pytest.approx(6.5))]


def test_probing_leaves_the_greedy_episode_as_evaluate_plays_it(tmp_path: Path) -> None:
    run = train(tiny(), tmp_path / "run")
    cfg = load_run_config(config=run.config_path)
    models = [load_agent(run.model_path(i, "final")) for i in (0, 1)]
    plain = evaluate_models(models, cfg.line, cfg.env, episodes=1, hours=0.5, seed=10000)
    g = probe.gaps(run, "final", seed=10000, hours=0.5)
    assert g["throughput"] == plain.throughput_per_hour.mean
    assert g["gap"] >= 0.0 and 0.0 <= g["within_1pct"] <= 1.0
    d = probe.drift(run)
    assert np.isfinite(list(d.values())).all()
