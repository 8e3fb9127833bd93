"""MaskedDQN's Munchausen targets (``munchausen_tau``): the worked target, its limit at a small
temperature, the penalty mask in the softmax, the start mid-run (``munchausen_start``), learning
with it, and the config's checks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from test_dqn import (
    DRIVE_B,
    DRIVE_C,
    UNLOAD,
    A,
    B,
    C,
    G,
    RandomMaskEnv,
    WorkedExampleEnv,
    _constant_target_net,
    masked_dqn,
)

from gantry_sb3.config import ConfigError, load_run_config
from gantry_sb3.learning.dqn import SB3_SCHEDULES, MaskedDQN, MaskedReplayBufferSamples
from gantry_sb3.learning.models import build_model


def _batch(actions: list[int], penalties: list[list[float]], next_penalties: list[list[float]]):
    n = len(actions)
    obs = th.eye(4)[[A, B, C][:n]]
    return MaskedReplayBufferSamples(
        observations=obs,
        actions=th.tensor([[a] for a in actions]),
        next_observations=obs,
        dones=th.zeros(n, 1),
        rewards=th.full((n, 1), 0.5),
        discounts=th.full((n, 1), 0.9),
        penalties=th.tensor(penalties),
        next_penalties=th.tensor(next_penalties),
    )


def _logsumexp(x: np.ndarray) -> float:
    return float(x.max() + np.log(np.exp(x - x.max()).sum()))


def test_target_adds_the_clipped_log_policy_and_the_masked_soft_value() -> None:
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, munchausen_tau=1.0)
    _constant_target_net(model, [5.0, 1.0, 3.0])  # Q(s, ·; θ⁻) = [5, 1, 3] in every state
    free, barred0 = [0.0, 0.0, 0.0], [100.0, 0.0, 0.0]
    # row 0 takes the greedy action 0, row 1 action 2 (its τ log π is below l₀ = −1: clipped)
    batch = _batch([0, 2], [free, free], [barred0, free])
    y = model._td_target(batch).squeeze(1).numpy()
    q = np.array([5.0, 1.0, 3.0])
    log_pi = q - _logsumexp(q)  # τ = 1
    bonus = 0.9 * np.clip(log_pi, -1.0, 0.0)
    # With τ = 1 the soft value Σ π (q − log π) is logsumexp(q) over the allowed actions
    soft = [_logsumexp(q[1:]), _logsumexp(q)]
    np.testing.assert_allclose(
        y, [0.5 + bonus[0] + 0.9 * soft[0], 0.5 + bonus[2] + 0.9 * soft[1]], rtol=1e-5
    )
    assert bonus[2] == pytest.approx(-0.9)  # clipped
    assert y[0] < 0.5 + 0.9 * 5.0  # the barred action 0 gives s' no value
    assert y[0] > 0.5 - 0.9 + 0.9 * 3.0  # the soft value exceeds the masked max (3)


def test_small_temperature_gives_the_masked_max_target() -> None:
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, munchausen_tau=1e-3)
    _constant_target_net(model, [5.0, 1.0, 3.0])
    free = [0.0, 0.0, 0.0]
    # The greedy action taken (log π ≈ 0): DQN's masked target; another action: the bonus is α·l₀
    batch = _batch([0, 1], [free, free], [[100.0, 0.0, 0.0], free])
    y = model._td_target(batch).squeeze(1).numpy()
    np.testing.assert_allclose(y, [0.5 + 0.9 * 3.0, 0.5 - 0.9 + 0.9 * 5.0], atol=1e-4)
    # A penalised action in s is never the greedy one, however large its raw Q
    barred = _batch([0], [[100.0, 0.0, 0.0]], [free])
    assert model._td_target(barred).item() == pytest.approx(0.5 - 0.9 + 0.9 * 5.0, abs=1e-4)


def test_dqn_targets_until_the_start_episode() -> None:
    model = masked_dqn(
        WorkedExampleEnv(), gamma=0.9, munchausen_tau=1.0, munchausen_start_episodes=5
    )
    _constant_target_net(model, [5.0, 1.0, 3.0])
    free = [0.0, 0.0, 0.0]
    batch = _batch([2], [free], [free])
    model._training_episodes = 4
    assert model._td_target(batch).item() == pytest.approx(0.5 + 0.9 * 5.0)  # the masked max
    model._training_episodes = 5
    q = np.array([5.0, 1.0, 3.0])
    assert model._td_target(batch).item() == pytest.approx(0.5 - 0.9 + 0.9 * _logsumexp(q))


def test_learns_the_worked_example_with_a_wider_action_gap(tmp_path: Path) -> None:
    """The study's example with −1 on the second drive: greedy values as DQN's, and the other
    drive lower by α·|l₀| (its τ log π is below l₀ at the fixed point), Munchausen's wider gap."""
    model = masked_dqn(
        WorkedExampleEnv(second_drive_reward=-1.0),
        **SB3_SCHEDULES,
        gamma=G,
        munchausen_tau=0.03,
        learning_rate=lambda progress: 1e-4 + 3e-3 * progress,
        learning_starts=200,
        exploration_initial_eps=1.0,
        exploration_final_eps=1.0,
        train_freq=1,
        target_update_interval=50,
    )
    model.learn(1_500)
    with th.no_grad():
        q = model.q_net(th.eye(4)).numpy()
    assert abs(q[C, UNLOAD] - 2.0) < 0.01
    assert abs(q[A, DRIVE_C] - 2 * G**3) < 0.01
    assert abs(q[A, DRIVE_B] - (-(G**1.25) + 2 * G**3 - 0.9)) < 0.02  # DQN: 0.953
    model.save(tmp_path / "m.zip")
    assert MaskedDQN.load(tmp_path / "m.zip").munchausen_tau == 0.03


def test_config_builds_and_checks_munchausen() -> None:
    run = load_run_config(preset="exp2-restricted")
    assert run.agent.munchausen_tau is None
    agent = run.agent.model_copy(update={"munchausen_tau": 0.03})
    built = build_model(
        agent, DummyVecEnv([lambda: RandomMaskEnv()]), penalty=100.0, seed=0, tensorboard_log=None
    )
    assert isinstance(built, MaskedDQN) and built.munchausen_tau == 0.03
    assert built.munchausen_start_episodes == 0
    late = agent.model_copy(update={"munchausen_start": 0.5})
    built = build_model(
        late,
        DummyVecEnv([lambda: RandomMaskEnv()]),
        penalty=100.0,
        seed=0,
        tensorboard_log=None,
        episodes=1200,
    )
    assert isinstance(built, MaskedDQN) and built.munchausen_start_episodes == 600
    bad: list[tuple[dict[str, Any], str]] = [
        ({"munchausen_tau": 0}, "munchausen_tau"),
        ({"munchausen_tau": 0.03, "algo": "sb3-dqn"}, "munchausen_tau needs algo dqn"),
        ({"munchausen_tau": 0.03, "double_q": True}, "exclude each other"),
        ({"munchausen_start": 0.5}, "munchausen_start needs munchausen_tau"),
        ({"munchausen_tau": 0.03, "munchausen_start": 1.0}, "munchausen_start"),
    ]
    for override, message in bad:
        with pytest.raises(ConfigError, match=message) as err:
            load_run_config(preset="exp2-restricted", overrides={"agent": override})
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="exclude each other"):
        masked_dqn(RandomMaskEnv(), munchausen_tau=0.03, double_q=True)
    with pytest.raises(ValueError, match="must be positive"):
        masked_dqn(RandomMaskEnv(), munchausen_tau=0.0)
