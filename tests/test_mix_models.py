"""benchmarks/mix_models.py: every best/final mix of a run's loaders, on one set of episodes."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from test_suite import _load_benchmark
from test_train import tiny, train

mix_models = _load_benchmark("mix_models")


def test_every_mix_plays_the_chosen_model_of_each_loader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each mix hands evaluate_models loader i's chosen zip at position i, with the same
    episodes for all mixes (the models stand in as their paths; a tiny run's best and final
    are alike)."""
    run = train(tiny(), tmp_path / "run")
    calls: list[tuple[list[str], dict[str, Any]]] = []

    def evaluate(models: list[Path], line: Any, env: Any, **kw: Any) -> SimpleNamespace:
        calls.append(([f"{p.parent.name}/{p.stem}" for p in models], kw))
        return SimpleNamespace(throughput_per_hour=SimpleNamespace(mean=float(len(calls))))

    monkeypatch.setattr(mix_models, "load_agent", lambda path: path)
    monkeypatch.setattr(mix_models, "evaluate_models", evaluate)
    rows = mix_models.mixes(run, episodes=3, hours=0.5, seed=7)
    assert [models for models, _ in calls] == [
        ["agent_0/best", "agent_1/best"],
        ["agent_0/best", "agent_1/final"],
        ["agent_0/final", "agent_1/best"],
        ["agent_0/final", "agent_1/final"],
    ]
    assert all(kw == {"episodes": 3, "hours": 0.5, "seed": 7} for _, kw in calls)
    assert rows == [
        (("best", "best"), 1.0),
        (("best", "final"), 2.0),
        (("final", "best"), 3.0),
        (("final", "final"), 4.0),
    ]
    assert mix_models.table(rows).splitlines()[:3] == [
        "| loader 0 | loader 1 | throughput /h |",
        "|---|---|---|",
        "| best | best | 1.0 |",
    ]
