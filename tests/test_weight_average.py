"""MaskedDQN's weight average (``average_episodes``): what it acts with, how it moves, what a
saved model and an export keep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from test_dqn import RandomMaskEnv, masked_dqn

from gantry_sb3.config import ConfigError, load_run_config
from gantry_sb3.learning.dqn import MaskedDQN
from gantry_sb3.learning.export import score_network
from gantry_sb3.learning.models import build_model


def _set_output_bias(net: th.nn.Module, bias: list[float]) -> None:
    """Q(s, ·) = bias for every s: zero last-layer weights."""
    last = net.q_net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor(bias))


def _weights(net: th.nn.Module) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in net.parameters()]


@pytest.mark.parametrize("fast_inference", [True, False])
def test_actions_follow_the_average_not_the_latest_weights(fast_inference: bool) -> None:
    model = masked_dqn(RandomMaskEnv(), average_episodes=10, fast_inference=fast_inference)
    assert model.acting_q_net is model.policy.q_net_average is not model.q_net
    _set_output_bias(model.q_net, [0.0, 5.0, 1.0, 0.0, 0.0])  # the latest weights pick 1
    _set_output_bias(model.acting_q_net, [3.0, 0.0, 1.0, 0.0, 0.0])  # the average picks 0
    obs = np.zeros((4, *model.observation_space.shape), dtype=np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    assert (actions == 0).all()
    masks = np.array([[False, True, True, False, False]] * 4)
    actions, _ = model.predict(obs, deterministic=True, action_masks=masks)
    assert (actions == 2).all()  # the average's best allowed action, not the latest's 1
    # Without the option the model acts with its latest weights
    plain = masked_dqn(RandomMaskEnv(), fast_inference=fast_inference)
    assert plain.acting_q_net is plain.q_net
    _set_output_bias(plain.q_net, [0.0, 5.0, 1.0, 0.0, 0.0])
    assert (plain.predict(obs, deterministic=True)[0] == 1).all()


@pytest.mark.parametrize("fast_inference", [True, False])
def test_training_explores_with_the_latest_weights(fast_inference: bool) -> None:
    model = masked_dqn(
        RandomMaskEnv(), learning_starts=20, average_episodes=10, fast_inference=fast_inference
    )
    model.learn(40)  # sets up the env's observation and restrictions
    _set_output_bias(model.q_net, [0.0, 5.0, 4.0, 3.0, 2.0])  # ranks 1, 2, 3, 4, 0
    _set_output_bias(model.acting_q_net, [5.0, 0.0, 1.0, 2.0, 3.0])  # ranks 0, 4, 3, 2, 1
    model.exploration_rate = 0.0
    model._restrictions.set_allowed(0, np.array([False, True, True, True, True]))
    actions, _ = model._sample_action(model.learning_starts)
    assert actions[0] == 1  # the latest weights' best allowed action
    chosen, _ = model.predict(
        model._last_obs,
        deterministic=True,
        action_masks=np.array([[False, True, True, True, True]]),
    )
    assert chosen[0] == 4  # the average's


def test_average_starts_at_the_first_training_call_then_moves_one_nth_per_episode() -> None:
    model = masked_dqn(
        RandomMaskEnv(episode_length=(10, 10), terminate=False),
        learning_starts=50,
        average_episodes=4,
    )
    initial = _weights(model.acting_q_net)
    model.learn(50)  # the warm-up only: nothing trained, the average untouched
    assert model._n_updates == 0
    for a, b in zip(initial, _weights(model.acting_q_net), strict=True):
        np.testing.assert_array_equal(a, b)
    model.learn(300, reset_num_timesteps=False)
    assert model._n_updates > 0
    assert any(
        not np.allclose(a, b)
        for a, b in zip(_weights(model.q_net), _weights(model.acting_q_net), strict=True)
    )
    # One step that ends two episodes: average += (1 − (1 − 1/4)²) · (latest − average)
    before_avg, latest = _weights(model.acting_q_net), _weights(model.q_net)
    model.num_timesteps = model.learning_starts + 1
    model._n_done = 2
    model._on_step()
    tau = 1 - 0.75**2
    for avg, new, now in zip(before_avg, latest, _weights(model.acting_q_net), strict=True):
        np.testing.assert_allclose(now, avg + tau * (new - avg), rtol=1e-5, atol=1e-6)
    # An env step that ends no episode leaves the average where it is
    model._n_done = 0
    held = _weights(model.acting_q_net)
    model._on_step()
    for a, b in zip(held, _weights(model.acting_q_net), strict=True):
        np.testing.assert_array_equal(a, b)


def test_saved_model_keeps_both_networks_and_acts_alike(tmp_path: Path) -> None:
    model = masked_dqn(RandomMaskEnv(), learning_starts=50, average_episodes=5)
    model.learn(400)
    model.save(tmp_path / "m.zip")
    loaded = MaskedDQN.load(tmp_path / "m.zip")
    assert loaded.average_episodes == 5 and loaded._n_updates > 0
    for mine, theirs in (
        (model.q_net, loaded.q_net),
        (model.acting_q_net, loaded.acting_q_net),
    ):
        for a, b in zip(_weights(mine), _weights(theirs), strict=True):
            np.testing.assert_array_equal(a, b)
    obs = np.random.default_rng(0).random((32, *model.observation_space.shape), np.float32)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    # An export scores with the average too
    net, name = score_network(loaded, "dqn")
    with th.no_grad():
        np.testing.assert_allclose(
            net(th.as_tensor(obs)).numpy(), loaded.acting_q_net(th.as_tensor(obs)).numpy()
        )
    assert name == "q_values"


def test_config_builds_and_checks_the_average() -> None:
    line = load_run_config(preset="exp2-restricted")
    assert line.agent.average_episodes is None
    env = DummyVecEnv([lambda: RandomMaskEnv()])
    agent = line.agent.model_copy(update={"average_episodes": 50})
    built = build_model(agent, env, penalty=100.0, seed=0, tensorboard_log=None)
    assert isinstance(built, MaskedDQN) and built.average_episodes == 50
    assert built.acting_q_net is not built.q_net
    bad: list[tuple[dict[str, Any], str]] = [
        ({"average_episodes": 0}, "average_episodes"),
        ({"average_episodes": 10, "algo": "sb3-dqn"}, "average_episodes needs algo dqn"),
    ]
    for override, message in bad:
        with pytest.raises(ConfigError, match=message) as err:
            load_run_config(preset="exp2-restricted", overrides={"agent": override})
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="average_episodes must be at least 1"):
        masked_dqn(RandomMaskEnv(), average_episodes=0)
