"""The best-model anchor (agent.best_anchor_weight): a margin loss towards the greedy actions
of the run's latest best model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.save_util import load_from_zip_file
from test_dqn import RandomMaskEnv, masked_dqn

from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import load_run_config
from gantry_sb3.learning.anchor import BestAnchor
from gantry_sb3.learning.demonstrations import NO_RULE_ACTION
from gantry_sb3.learning.dqn import MaskedDQN
from gantry_sb3.learning.models import build_model, load_model
from gantry_sb3.learning.recorder import EpisodeRecorder
from gantry_sb3.learning.rundir import RunDirectory
from gantry_sb3.learning.trainer import Trainer
from gantry_sb3.sim import FifoController, LineConfig, make_line, run_episode


def _parameters(net: th.nn.Module) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in net.parameters()]


def test_anchor_is_a_frozen_copy_with_masked_greedy_actions() -> None:
    model = masked_dqn(RandomMaskEnv(n_actions=4), best_anchor_weight=1.0)
    anchor = BestAnchor(model.q_net)
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(64, 6)).astype(np.float32))
    allowed = th.as_tensor(np.random.default_rng(1).random((64, 4)) < 0.5)
    allowed[th.arange(64), th.arange(64) % 4] = True  # one allowed action in every row
    allowed[0] = False  # nothing allowed: no demonstration
    allowed[1] = th.tensor([False, False, True, False])
    with th.no_grad():
        q = model.q_net(obs).numpy()
    expected = np.where(allowed.numpy(), q, -np.inf).argmax(axis=1)
    actions = anchor.actions(obs, allowed).squeeze(1).numpy()
    assert actions[0] == NO_RULE_ACTION and actions[1] == 2
    np.testing.assert_array_equal(actions[1:], expected[1:])
    assert all(allowed[i, a] for i, a in enumerate(actions) if i > 0)
    # The learner's updates leave the anchor where it was
    before = _parameters(anchor.q_net)
    model.learn(600)
    assert any(
        not np.array_equal(a, b) for a, b in zip(before, _parameters(model.q_net), strict=True)
    )
    for a, b in zip(before, _parameters(anchor.q_net), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not any(p.requires_grad for p in anchor.q_net.parameters())


def test_anchor_loss_teaches_the_anchors_actions() -> None:
    model = masked_dqn(RandomMaskEnv(n_actions=5), seed=0, best_anchor_weight=5.0)
    model.learn(1_000)  # fills the buffer and trains on TD alone (no anchor yet)
    # An anchor that disagrees with the model: its Q-values are the model's, negated
    model._anchor = BestAnchor(model.q_net)
    last = [m for m in model._anchor.q_net.modules() if isinstance(m, th.nn.Linear)][-1]
    with th.no_grad():
        last.weight.neg_()
        last.bias.neg_()
    data = model.replay_buffer.sample(1_000)
    allowed = data.penalties == 0
    target = model._anchor.actions(data.observations, allowed)
    choice = allowed.sum(dim=1) >= 2  # states where the two can disagree

    def agreement() -> float:
        with th.no_grad():
            q = model.q_net(data.observations).masked_fill(~allowed, -th.inf)
        same = q.argmax(dim=1, keepdim=True) == target
        return float(same[choice].float().mean())

    before = agreement()
    model.train(gradient_steps=400, batch_size=64)  # released: TD alone
    assert before < 0.05 and agreement() < 0.2
    assert "train/anchor_loss" not in model.logger.name_to_value
    model.hold_to_best()
    model.train(gradient_steps=800, batch_size=64)
    assert agreement() > 0.9
    assert model.logger.name_to_value["train/anchor_loss"] >= 0


def test_anchor_is_set_only_with_a_weight() -> None:
    off = masked_dqn(RandomMaskEnv())
    off.anchor_to_best()
    off.hold_to_best()
    assert off._anchor is None and not off._anchor_held
    on = masked_dqn(RandomMaskEnv(), best_anchor_weight=0.5)
    on.hold_to_best()
    assert not on._anchor_held  # nothing to hold to before the first best
    on.anchor_to_best()
    assert isinstance(on._anchor, BestAnchor) and not on._anchor_held
    on.hold_to_best()
    assert on._anchor_held
    on.anchor_to_best()  # a new best releases it
    assert not on._anchor_held
    for a, b in zip(_parameters(on.q_net), _parameters(on._anchor.q_net), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="best_anchor_weight"):
        masked_dqn(RandomMaskEnv(), best_anchor_weight=-1.0)


def test_anchor_is_not_saved_with_the_model(tmp_path: Path) -> None:
    model = masked_dqn(RandomMaskEnv(), best_anchor_weight=0.5)
    model.anchor_to_best()
    model.save(tmp_path / "m.zip")
    loaded = MaskedDQN.load(tmp_path / "m.zip")
    assert loaded.best_anchor_weight == 0.5 and loaded._anchor is None


class _Model:
    num_timesteps = 0

    def save(self, path: Path) -> None:
        Path(path).write_text("model")


def test_recorder_tells_each_validation_whether_it_is_the_best(tmp_path: Path) -> None:
    stats = run_episode(make_line(LineConfig(), 0), FifoController(), 600.0)
    scores = iter([10.0, 30.0, 20.0, 30.0, 25.0])
    calls: list[tuple[bool, int]] = []
    run = RunDirectory(tmp_path / "run")
    run.root.mkdir()
    rec = EpisodeRecorder(
        run, [_Model()], 2, target_episodes=10, validate=lambda: next(scores), validate_every=2,
        on_validation=lambda best: calls.append((best, rec.best_episode)), tensorboard=False,
    )  # fmt: skip
    for e in range(10):
        rec.report(0, e, stats, 0.0)
    # Called once the best models and their episode are in place; a tie is the best
    assert calls == [(True, 2), (True, 4), (False, 4), (True, 8), (False, 8)]
    state = rec.state()
    rec.close()
    assert state["last_validation"] == [10, 25.0]
    again = EpisodeRecorder(
        run, [_Model()], 2, target_episodes=12, start_episode=10, best_state=state,
        tensorboard=False,
    )  # fmt: skip
    assert again.last_validation == (10, 25.0)
    again.close()


def _anchored(episodes: int) -> Any:
    agent = {"learning_starts": 100, "buffer_size": 5_000, "best_anchor_weight": 1.0}
    training = {"episodes": episodes, "checkpoint_every": 1, "validate_every": 1,
                "validation_episodes": 1, "validation_minutes": 2}  # fmt: skip
    return load_run_config(
        "exp2-restricted",
        overrides={"env": {"episode_minutes": 2.0}, "agent": agent, "training": training},
    )


def test_resumed_run_anchors_to_its_restored_best(tmp_path: Path) -> None:
    cfg = _anchored(2)
    run = RunDirectory(tmp_path / "run")
    run.create()
    Trainer(cfg, run).run()
    assert run.read_state()["best_episode"] > 0
    resumed = Trainer(cfg, run, resume=True)
    models = [load_model("dqn", run.model_path(i, "checkpoint")) for i in range(2)]
    state = resumed.state
    # Held on resume only if the last validation was below the best
    state["last_validation"] = [2, state["best_score"]]
    assert resumed._anchor_to_best(models) is not None
    assert not any(m._anchor_held for m in models)  # type: ignore[attr-defined]
    state["last_validation"] = [2, state["best_score"] - 1.0]
    on_validation = resumed._anchor_to_best(models)
    assert on_validation is not None
    for i, model in enumerate(models):
        assert isinstance(model, MaskedDQN) and model._anchor is not None and model._anchor_held
        _, params, _ = load_from_zip_file(run.model_path(i, "best"))
        saved = {
            k[len("q_net.") :]: v for k, v in params["policy"].items() if k.startswith("q_net.")
        }
        for name, value in model._anchor.q_net.state_dict().items():
            np.testing.assert_array_equal(value.numpy(), saved[name].numpy())
    on_validation(False)
    assert all(m._anchor_held for m in models)  # type: ignore[attr-defined]
    on_validation(True)  # a new best: each model anchors to its own current network, released
    for model in models:
        assert model._anchor is not None and not model._anchor_held
        for a, b in zip(_parameters(model.q_net), _parameters(model._anchor.q_net), strict=True):
            np.testing.assert_array_equal(a, b)
    # A best.zip that cannot be read is a one-line error, not a traceback
    run.model_path(0, "best").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="cannot be loaded") as err:
        Trainer(cfg, run, resume=True)._anchor_to_best(models)
    assert "\n" not in str(err.value)


def test_config_builds_the_anchor_weight_and_refuses_other_algos() -> None:
    cfg = _anchored(2)
    assert cfg.agent.best_anchor_weight == 1.0
    assert load_run_config("exp2-restricted").agent.best_anchor_weight == 0.0
    from stable_baselines3.common.vec_env import DummyVecEnv

    built = build_model(
        cfg.agent, DummyVecEnv([lambda: RandomMaskEnv()]), penalty=100.0, seed=0,
        tensorboard_log=None,
    )  # fmt: skip
    assert isinstance(built, MaskedDQN) and built.best_anchor_weight == 1.0
    with pytest.raises(ConfigError, match=r"best_anchor_weight needs training\.best_by: valid"):
        load_run_config(
            "exp2-restricted",
            overrides={
                "agent": {"best_anchor_weight": 1.0},
                "training": {"best_by": "moving_average"},
            },
        )
    for algo in ("sb3-dqn", "maskable-ppo"):
        with pytest.raises(ConfigError, match=f"best_anchor_weight needs algo dqn, not {algo}"):
            load_run_config(
                "exp2-restricted", overrides={"agent": {"best_anchor_weight": 1.0, "algo": algo}}
            )
