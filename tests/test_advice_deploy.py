"""Models trained with the rules' advice (``env.rule_hint``) see it, and export to ONNX with it.
(Served over HTTP, they play as in ``evaluate``: tests/test_bridge.py, the rule-hints case.)"""

from __future__ import annotations

from pathlib import Path

import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from gantry_sb3.config.run import RunConfig, load_run_config
from gantry_sb3.learning.models import build_model
from gantry_sb3.wrappers import AgentView, SharedLine

HINTED = {"env": {"rule_hint": ["fifo", "heuristic"]}, "agent": {"buffer_size": 100}}


def _models(cfg: RunConfig) -> list:
    shared = SharedLine(cfg.line, cfg.env, seed=0)
    views = [AgentView(shared, i) for i in range(len(cfg.line.loaders))]
    return [
        build_model(
            cfg.agent,
            DummyVecEnv([lambda v=views[i]: v]),
            penalty=cfg.env.penalty,
            seed=i,
            tensorboard_log=None,
        )
        for i in range(len(cfg.line.loaders))
    ]


def test_hinted_models_see_the_advice() -> None:
    cfg = load_run_config("exp2-restricted", None, HINTED)
    plain = load_run_config("exp2-restricted", None, {"agent": {"buffer_size": 100}})
    hinted, base = _models(cfg), _models(plain)
    n_actions = int(hinted[0].action_space.n)
    assert (
        hinted[0].observation_space.shape[0] == base[0].observation_space.shape[0] + 2 * n_actions
    )


def test_exported_hinted_models_agree_with_torch(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    from gantry_sb3.learning.export import export_run

    cfg = load_run_config("exp2-restricted", None, HINTED)
    models = _models(cfg)
    run = tmp_path / "run"
    for i, model in enumerate(models):
        (run / f"agent_{i}").mkdir(parents=True)
        model.save(run / f"agent_{i}" / "best.zip")
    (run / "config.yaml").write_text(cfg.to_yaml())
    result = export_run(run, tmp_path / "onnx", which="best", n_states=200)
    names = result.agents[0].observation_features
    assert (
        names[-1] == "heuristic advises wait" and len(names) == models[0].observation_space.shape[0]
    )
    for agent in result.agents:
        assert agent.verification.agreement == 1.0
