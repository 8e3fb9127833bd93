"""Models trained with the rules' advice (``env.rule_hint``) play the same everywhere they are
deployed: ``evaluate``'s players, ``serve`` over HTTP (the advice computed on our side from the
twin's STATE), and ONNX export."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from gantry_sb3.config.run import RunConfig, load_run_config
from gantry_sb3.learning.evaluation import evaluate_models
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


def test_served_hinted_models_play_as_in_evaluate() -> None:
    pytest.importorskip("fastapi")
    from gantry_sb3.bridge.app import create_app
    from gantry_sb3.bridge.client import BuiltinLineClient
    from gantry_sb3.bridge.serve import serve_episodes, serving_controller
    from gantry_sb3.bridge.server import HttpServer, bind
    from gantry_sb3.sim.external import ExternalLink

    cfg = load_run_config("exp2-restricted", None, HINTED)
    models = _models(cfg)
    link = ExternalLink(cfg.line, timeout=10)
    controller = serving_controller(models, cfg.env, sarl=False)
    thread = threading.Thread(target=serve_episodes, args=(link, controller), daemon=True)
    thread.start()
    http = HttpServer(create_app(link), bind("127.0.0.1", 0)).start()
    try:
        with BuiltinLineClient(http.url, cfg.line) as client:
            served = client.run(episodes=2, minutes=3, seed=10_000)
    finally:
        link.close()
        http.stop()
        thread.join(5)
    expected = evaluate_models(models, cfg.line, cfg.env, episodes=2, hours=3 / 60, seed=10_000)
    assert [r.throughput_per_hour for r in served] == [
        e.throughput_per_hour for e in expected.episodes
    ]
    assert [r.sim_time for r in served] == [e.sim_time for e in expected.episodes]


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
