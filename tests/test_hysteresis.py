"""Hysteretic Q-learning (``agent.hysteresis``): samples whose target lies below their Q-value
weigh h in the TD loss, the others 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from test_dqn import A, WorkedExampleEnv, _constant_target_net, masked_dqn

from gantry_sb3.config.run import AgentConfig
from gantry_sb3.learning.dqn import MaskedDQN


def td_loss(reward: float, hysteresis: float | None) -> float:
    """The logged TD loss of one gradient step on transitions of one reward, with Q(s, ·) = 2
    and Q(s', ·; θ⁻) = 1, γ^d = 0.9: target reward + 0.9."""
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, hysteresis=hysteresis, batch_size=8)
    model.set_logger(configure(None, [""]))
    last = model.q_net.q_net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.fill_(2.0)
    _constant_target_net(model, [1.0, 1.0, 1.0])
    obs = np.eye(4, dtype=np.float32)[[A]]
    for _ in range(4):
        model.replay_buffer.add(
            obs, obs, np.array([0]), np.array([reward]), np.array([False]), [{}],
            penalties=np.zeros((1, 3)), next_penalties=np.zeros((1, 3)), durations=np.array([1.0]),
        )  # fmt: skip
    model.train(1, 8)
    return float(model.logger.name_to_value["train/loss"])


def test_falling_targets_weigh_less() -> None:
    # Target 1.0 below Q = 2: Huber(1) = 0.5, weighed 0.25; target 3.0 above: 0.5 either way
    assert td_loss(0.1, None) == pytest.approx(0.5)
    assert td_loss(0.1, 0.25) == pytest.approx(0.125)
    assert td_loss(2.1, 0.25) == pytest.approx(0.5) == td_loss(2.1, None)


def test_refusals() -> None:
    for h in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="between 0 and 1"):
            MaskedDQN("MlpPolicy", WorkedExampleEnv(), hysteresis=h)
    with pytest.raises(ValueError, match="needs algo dqn"):
        AgentConfig(hysteresis=0.5, algo="maskable-ppo")
    with pytest.raises(ValueError, match="less than 1"):
        AgentConfig(hysteresis=1.0)
