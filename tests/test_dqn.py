"""Tests of MaskedDQN: the study's worked example, masked targets, masks in every action path,
the numpy fast path, own generators, cadence and ε schedule, save/load, SB3 compatibility."""

from __future__ import annotations

import csv
import itertools
import threading
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback
from sb3_contrib.common.maskable.evaluation import evaluate_policy
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from gantry_sb3.learning.dqn import (
    SB3_SCHEDULES,
    MaskedDQN,
    MaskedDQNPolicy,
    MaskedReplayBuffer,
    MaskedReplayBufferSamples,
    action_gap,
)
from gantry_sb3.learning.fast_policy import NumpyQNetwork

th.set_num_threads(1)

# -- test envs ------------------------------------------------------------------------------

A, B, C, END = range(4)
DRIVE_B, DRIVE_C, UNLOAD = range(3)


class WorkedExampleEnv(gym.Env):
    """
    The study's example: from A, drive b (1.25 s) to B or drive c (3 s) to C; from B, drive c
    (1.75 s) to C; unloading at C gives 2 and terminates. B is only reached by driving, so the
    optional reward on B→C ("second consecutive drive") keeps the env Markov.
    """

    observation_space = spaces.Box(0.0, 1.0, (4,), np.float32)
    action_space = spaces.Discrete(3)
    MASKS: ClassVar[dict[int, list[int]]] = {
        A: [1, 1, 0],
        B: [0, 1, 0],
        C: [0, 0, 1],
        END: [0, 0, 0],
    }

    def __init__(self, second_drive_reward: float = 0.0) -> None:
        self.second_drive_reward = second_drive_reward
        self.state = A

    def action_masks(self) -> np.ndarray:
        return np.array(self.MASKS[self.state], dtype=bool)

    def _obs(self) -> np.ndarray:
        return np.eye(4, dtype=np.float32)[self.state]

    def _info(self, duration: float | None = None) -> dict[str, Any]:
        mask = self.action_masks()
        info: dict[str, Any] = {
            "action_mask": mask,
            "penalty": np.where(mask, 0.0, 100.0).astype(np.float32),
        }
        if duration is not None:
            info["duration"] = duration
        return info

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.state = A
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.MASKS[self.state][action], f"masked action {action} in state {self.state}"
        reward, terminated = 0.0, False
        if self.state == A:
            self.state, duration = (B, 1.25) if action == DRIVE_B else (C, 3.0)
        elif self.state == B:
            self.state, duration, reward = C, 1.75, self.second_drive_reward
        else:  # unloading takes time too, but it terminates: its discount never matters
            self.state, duration, reward, terminated = END, 0.5, 2.0, True
        return self._obs(), reward, terminated, False, self._info(duration)


class RandomMaskEnv(gym.Env):
    """
    Random states with random action masks and stricter exploration masks; refuses any
    disallowed action and logs (action, action mask, exploration mask) of every step.
    """

    def __init__(
        self,
        n_actions: int = 5,
        obs_dim: int = 6,
        episode_length: tuple[int, int] = (3, 8),
        info_keys: bool = True,
        terminate: bool = True,
    ) -> None:
        self.observation_space = spaces.Box(-5.0, 5.0, (obs_dim,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.episode_length = episode_length
        self.info_keys = info_keys
        self.terminate = terminate
        self.log: list[tuple[int, np.ndarray, np.ndarray]] = []

    def _new_state(self) -> np.ndarray:
        rng, n = self.np_random, self.action_space.n
        self.mask = rng.random(n) < 0.5
        self.mask[rng.integers(n)] = True
        self.explore = self.mask & (rng.random(n) < 0.5)
        self.explore[rng.choice(np.flatnonzero(self.mask))] = True
        return rng.normal(size=self.observation_space.shape).astype(np.float32)

    def _info(self, duration: float | None = None) -> dict[str, Any]:
        info: dict[str, Any] = {}
        if self.info_keys:
            info = {
                "action_mask": self.mask.copy(),
                "exploration_mask": self.explore.copy(),
                "penalty": np.where(self.mask, 0.0, 100.0).astype(np.float32),
            }
        if duration is not None:
            info["duration"] = duration
        return info

    def action_masks(self) -> np.ndarray:
        return self.mask.copy()

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        self.length = int(
            self.np_random.integers(self.episode_length[0], self.episode_length[1] + 1)
        )
        return self._new_state(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = int(action)
        assert self.mask[action], f"masked action {action}, mask {self.mask}"
        self.log.append((action, self.mask.copy(), self.explore.copy()))
        reward = float(action == np.flatnonzero(self.mask)[0])
        self.t += 1
        done = self.t >= self.length
        obs = self._new_state()
        return (
            obs,
            reward,
            done and self.terminate,
            done and not self.terminate,
            self._info(1.0 + self.t % 3),
        )


def masked_dqn(env: Any, **kwargs: Any) -> MaskedDQN:
    defaults: dict[str, Any] = {"buffer_size": 5_000, "learning_starts": 100, "seed": 0}
    return MaskedDQN("MlpPolicy", env, **{**defaults, **kwargs})


def q_values(model: MaskedDQN, obs: np.ndarray) -> np.ndarray:
    with th.no_grad():
        return model.q_net(th.as_tensor(obs)).numpy()


# -- the study's worked example ---------------------------------------------------------------

G = 0.99


@pytest.mark.parametrize(
    ("duration_discount", "second_drive_reward", "q_a_b", "q_a_c"),
    [
        (True, 0.0, 2 * G**3, 2 * G**3),  # 1.9406 both: equal total drive time
        (False, 0.0, 2 * G**2, 2 * G),  # 1.9602, 1.98
        (True, -1.0, -(G**1.25) + 2 * G**3, 2 * G**3),  # 0.9531
        (False, -1.0, -G + 2 * G**2, 2 * G),  # 0.9702
    ],
)
def test_worked_example(
    duration_discount: bool, second_drive_reward: float, q_a_b: float, q_a_c: float
) -> None:
    model = masked_dqn(
        WorkedExampleEnv(second_drive_reward),
        **SB3_SCHEDULES,
        duration_discount=duration_discount,
        gamma=G,
        learning_rate=lambda progress: 1e-4 + 3e-3 * progress,
        learning_starts=200,
        exploration_initial_eps=1.0,  # Q-learning is off-policy: uniform data over allowed actions
        exploration_final_eps=1.0,
        train_freq=1,
        target_update_interval=50,
    )
    model.learn(1_500)  # converges to ~1e-6 (checked on seeds 0-3)
    q = q_values(model, np.eye(4, dtype=np.float32))
    # The discounts differ by >= 0.0196 in these values: 0.005 tells them apart
    assert abs(q[A, DRIVE_B] - q_a_b) < 0.005
    assert abs(q[A, DRIVE_C] - q_a_c) < 0.005
    assert abs(q[C, UNLOAD] - 2.0) < 0.005


def test_replay_buffer_stores_penalties_of_both_states_and_durations() -> None:
    model = masked_dqn(WorkedExampleEnv(), learning_starts=1_000)
    model.learn(60)
    buf = model.replay_buffer
    assert isinstance(buf, MaskedReplayBuffer)
    penalty_of = {s: np.where(WorkedExampleEnv.MASKS[s], 0.0, 100.0) for s in (A, B, C, END)}
    for i in range(buf.pos):
        s, s_next = int(buf.observations[i, 0].argmax()), int(buf.next_observations[i, 0].argmax())
        np.testing.assert_array_equal(buf.penalties[i, 0], penalty_of[s])
        np.testing.assert_array_equal(buf.next_penalties[i, 0], penalty_of[s_next])
        expected = {(A, B): 1.25, (A, C): 3.0, (B, C): 1.75, (C, END): 0.5}[(s, s_next)]
        assert buf.durations[i, 0] == pytest.approx(expected)
    assert buf.dones[: buf.pos, 0].sum() > 0


# -- the masked, duration-discounted target ---------------------------------------------------


def _constant_target_net(model: MaskedDQN, values: list[float]) -> None:
    last = model.q_net_target.q_net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor(values))


@pytest.mark.parametrize("duration_discount", [True, False])
def test_target_uses_masked_max(duration_discount: bool) -> None:
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, duration_discount=duration_discount)
    _constant_target_net(model, [5.0, 1.0, 3.0])  # Q(s', ·; θ⁻) = [5, 1, 3] for every s'
    obs = th.eye(4)[[A, B, C]]
    batch = MaskedReplayBufferSamples(
        observations=obs,
        actions=th.tensor([[0], [1], [2]]),
        next_observations=obs,
        dones=th.tensor([[0.0], [0.0], [1.0]]),
        rewards=th.tensor([[0.5], [0.5], [2.0]]),
        # γ^d of durations 2, 1, 4, as the buffer gives them; None: γ per step
        discounts=th.tensor([[0.81], [0.9], [0.9**4]]) if duration_discount else None,
        penalties=th.zeros(3, 3),
        # action 0 (the unmasked argmax, Q = 5) is restricted in s' of the first two rows
        next_penalties=th.tensor([[100.0, 0.0, 0.0], [100.0, 0.0, 100.0], [100.0, 100.0, 100.0]]),
    )
    y = model._td_target(batch).squeeze(1).numpy()
    g0 = 0.9**2 if duration_discount else 0.9
    np.testing.assert_allclose(y, [0.5 + g0 * 3.0, 0.5 + 0.9 * 1.0, 2.0], rtol=1e-6)
    assert abs(y[0] - (0.5 + g0 * 5.0)) > 1.0  # what an unmasked max would give


def test_double_q_target_values_the_online_networks_masked_choice() -> None:
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, double_q=True)
    _constant_target_net(model, [5.0, 1.0, 3.0])  # Q(s', ·; θ⁻) = [5, 1, 3]
    online = model.q_net.q_net[-1]
    with th.no_grad():
        online.weight.zero_()
        online.bias.copy_(th.tensor([9.0, 4.0, 2.0]))  # Q(s', ·; θ): picks 0, else 1
    obs = th.eye(4)[[A, B]]
    batch = MaskedReplayBufferSamples(
        observations=obs,
        actions=th.tensor([[0], [1]]),
        next_observations=obs,
        dones=th.zeros(2, 1),
        rewards=th.tensor([[0.5], [0.5]]),
        discounts=th.tensor([[0.9], [0.9]]),
        penalties=th.zeros(2, 3),
        # row 0: nothing restricted, the online net picks 0; row 1: 0 restricted, it picks 1
        next_penalties=th.tensor([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]),
    )
    y = model._td_target(batch).squeeze(1).numpy()
    # The target network values the online choice: 5 for action 0, 1 for action 1, where the
    # plain masked max would take 5 and 3.
    np.testing.assert_allclose(y, [0.5 + 0.9 * 5.0, 0.5 + 0.9 * 1.0], rtol=1e-6)
    model.double_q = False
    np.testing.assert_allclose(
        model._td_target(batch).squeeze(1).numpy(), [0.5 + 0.9 * 5.0, 0.5 + 0.9 * 3.0], rtol=1e-6
    )


def _add_transition(buf: MaskedReplayBuffer, duration: float) -> None:
    obs = np.eye(4, dtype=np.float32)[[A]]
    buf.add(
        obs,
        obs,
        np.array([0]),
        np.array([0.5]),
        np.array([False]),
        [{}],
        penalties=np.zeros((1, 3)),
        next_penalties=np.array([[100.0, 0.0, 0.0]]),
        durations=np.array([duration]),
    )


@pytest.mark.parametrize("duration_discount", [True, False])
def test_target_through_the_buffer(duration_discount: bool) -> None:
    model = masked_dqn(WorkedExampleEnv(), gamma=0.9, duration_discount=duration_discount)
    _constant_target_net(model, [5.0, 1.0, 3.0])
    buf = model.replay_buffer
    assert buf.gamma == (0.9 if duration_discount else None)
    _add_transition(buf, 2.0)
    sample = buf.sample(8)
    if duration_discount:
        assert sample.discounts is not None
        np.testing.assert_allclose(sample.discounts.numpy(), 0.81, rtol=1e-6)
    else:
        assert sample.discounts is None  # DQN's γ per step
    y = model._td_target(sample).numpy()
    np.testing.assert_allclose(y, 0.5 + (0.81 if duration_discount else 0.9) * 3.0, rtol=1e-6)


def test_penalty_free_train_is_sb3s_train() -> None:
    # Without penalties, MaskedDQN's train is SB3's DQN.train on the same samples, γ^d included:
    # the buffer's discounts are the field SB3's own target reads
    ours, sb3, per_step = (masked_dqn(RandomMaskEnv(), gamma=0.9, batch_size=16) for _ in range(3))
    per_step.replay_buffer.gamma = None  # what duration_discount=False gives
    for model in (ours, sb3, per_step):
        rows = np.random.default_rng(1)
        for _ in range(50):
            obs, next_obs = rows.normal(size=(2, 1, 6)).astype(np.float32)
            model.replay_buffer.add(
                obs,
                next_obs,
                rows.integers(5, size=1),
                rows.normal(size=1),
                rows.random(1) < 0.2,
                [{}],
                durations=rows.uniform(0.5, 30.0, size=1),
            )
        model.set_logger(configure(None, [""]))
    MaskedDQN.train(ours, 20, ours.batch_size)
    DQN.train(sb3, 20, sb3.batch_size)
    DQN.train(per_step, 20, per_step.batch_size)
    assert ours._n_updates == sb3._n_updates == 20
    for p_ours, p_sb3 in zip(ours.policy.parameters(), sb3.policy.parameters(), strict=True):
        assert th.equal(p_ours, p_sb3)
    # The durations (0.5 to 30) made a difference: γ per step learns something else
    assert not th.equal(next(ours.policy.parameters()), next(per_step.policy.parameters()))


# -- masks in every action path ---------------------------------------------------------------

_PREDICT_MODEL: list[MaskedDQN] = []


def _predict_model() -> MaskedDQN:
    if not _PREDICT_MODEL:
        _PREDICT_MODEL.append(masked_dqn(RandomMaskEnv()))
    return _PREDICT_MODEL[0]


@st.composite
def _obs_and_masks(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 4))
    obs = draw(hnp.arrays(np.float32, (n, 6), elements=st.floats(-5, 5, width=32)))
    masks = draw(hnp.arrays(np.bool_, (n, 5)))
    masks[np.arange(n), draw(hnp.arrays(np.int64, (n,), elements=st.integers(0, 4)))] = True
    return obs, masks


@settings(max_examples=200, deadline=None)
@given(_obs_and_masks(), st.booleans(), st.floats(0.0, 1.0), st.booleans())
def test_predict_never_picks_masked_actions(
    obs_masks: tuple[np.ndarray, np.ndarray], deterministic: bool, eps: float, vectorized: bool
) -> None:
    model = _predict_model()
    model.exploration_rate = eps
    obs, masks = obs_masks
    if not vectorized:
        obs, masks = obs[0], masks[0]
    actions, _ = model.predict(obs, deterministic=deterministic, action_masks=masks)
    assert actions.shape == (() if not vectorized else (len(obs),))
    assert np.take_along_axis(masks.reshape(-1, 5), actions.reshape(-1, 1), axis=1).all()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(0, 2**16),
    st.sampled_from([0, 60, 400]),  # all after, partly within, all within warm-up
    st.sampled_from([0.0, 0.3, 1.0]),
    st.booleans(),
)
def test_exploration_and_warmup_never_pick_masked_actions(
    seed: int, learning_starts: int, eps: float, info_keys: bool
) -> None:
    env = RandomMaskEnv(info_keys=info_keys)
    model = masked_dqn(
        env,
        seed=seed,
        learning_starts=learning_starts,
        exploration_initial_eps=eps,
        exploration_decay=1.0,
        gradient_step_prob=0.2,
    )
    model.learn(200)  # RandomMaskEnv raises on any disallowed action
    if eps == 1.0 or learning_starts >= 200:
        # All actions were random: they stay within the stricter exploration masks
        explore_masks = (
            np.array([e for _, _, e in env.log])
            if info_keys
            else np.array([m for _, m, _ in env.log])
        )
        actions = np.array([a for a, _, _ in env.log])
        assert explore_masks[np.arange(len(actions)), actions].all()


def test_masks_with_several_envs_and_vecnormalize() -> None:
    envs = [RandomMaskEnv(), RandomMaskEnv(info_keys=False)]
    venv = VecNormalize(DummyVecEnv([lambda e=e: e for e in envs]), norm_reward=False)
    model = masked_dqn(venv, learning_starts=50, exploration_initial_eps=0.3, exploration_decay=1.0)
    model.learn(400)
    assert all(len(e.log) == 200 for e in envs)
    assert model._n_updates > 0


# -- numpy fast path --------------------------------------------------------------------------


@pytest.mark.parametrize("activation_fn", [th.nn.ReLU, th.nn.Tanh])
def test_numpy_forward_matches_torch(activation_fn: type[th.nn.Module]) -> None:
    env = RandomMaskEnv(n_actions=8, obs_dim=24)
    model = masked_dqn(
        env,
        learning_starts=50,
        gradient_step_prob=0.5,
        policy_kwargs={"activation_fn": activation_fn},
    )
    assert isinstance(model._fast_q, NumpyQNetwork)
    states = np.random.default_rng(0).normal(scale=3.0, size=(10_000, 24)).astype(np.float32)
    for _ in range(2):  # fresh weights, then after gradient steps
        fast = np.concatenate(
            [model._fast_q(s[None]).copy() for s in states[:2_000]]
            + [model._fast_q(states[2_000:])]
        )
        torch_q = q_values(model, states)
        np.testing.assert_allclose(fast, torch_q, rtol=1e-5, atol=1e-5)
        top2 = np.sort(torch_q, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-4  # ties aside
        assert clear.mean() > 0.99
        np.testing.assert_array_equal(fast.argmax(1)[clear], torch_q.argmax(1)[clear])
        model.learn(300)
    assert model._n_updates > 0


def test_fast_and_torch_predict_pick_the_same_actions() -> None:
    fast = masked_dqn(RandomMaskEnv(), seed=3)
    slow = masked_dqn(RandomMaskEnv(), seed=3, fast_inference=False)
    assert fast._fast_q is not None and slow._fast_q is None
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(2_000, 6)).astype(np.float32)
    masks = rng.random((2_000, 5)) < 0.6
    masks[:, 0] = True
    a_fast, _ = fast.predict(obs, deterministic=True, action_masks=masks)
    a_slow, _ = slow.predict(obs, deterministic=True, action_masks=masks)
    assert (a_fast == a_slow).mean() > 0.999


def test_discrete_observations_fall_back_to_torch() -> None:
    model = MaskedDQN(
        "MlpPolicy", gym.make("FrozenLake-v1"), buffer_size=1_000, learning_starts=50, seed=0
    )
    assert model._fast_q is None
    model.learn(200)
    action, _ = model.predict(
        np.int64(3), deterministic=True, action_masks=np.array([0, 0, 1, 0], bool)
    )
    assert action == 2


def test_training_mode_walks_only_networks_that_depend_on_it() -> None:
    plain = masked_dqn(RandomMaskEnv(), learning_starts=20, gradient_step_prob=0.5)
    dropout = masked_dqn(
        RandomMaskEnv(),
        learning_starts=20,
        gradient_step_prob=0.5,
        policy_kwargs={"activation_fn": th.nn.Dropout},
    )
    assert not plain.policy._mode_matters and dropout.policy._mode_matters
    for model in (plain, dropout):
        model.learn(100)
        assert model._n_updates > 0
    # Dropout's modules follow every switch; the plain MLP's keep theirs (their forward
    # ignores it), and only the policy's flag follows
    dropout.policy.set_training_mode(True)
    assert all(m.training for m in dropout.q_net.modules())
    dropout.policy.set_training_mode(False)
    assert not any(m.training for m in dropout.q_net.modules())
    dropout.policy.set_training_mode(True)  # as train() leaves it
    obs = np.random.default_rng(0).normal(size=(50, 6)).astype(np.float32)
    first, _ = dropout.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first, dropout.predict(obs, deterministic=True)[0])
    modes = [m.training for m in plain.q_net.modules()]
    plain.policy.set_training_mode(not plain.policy.training)
    assert [m.training for m in plain.q_net.modules()] == modes


# -- own generators ---------------------------------------------------------------------------


def _train_in_chunks(model: MaskedDQN, chunks: int = 4, steps: int = 150) -> None:
    for _ in range(chunks):
        model.learn(steps, reset_num_timesteps=False)


def _make_seeded() -> MaskedDQN:
    return masked_dqn(
        RandomMaskEnv(), seed=7, learning_starts=100, gradient_step_prob=0.2, exploration_decay=0.9
    )


def _same_run(a: MaskedDQN, b: MaskedDQN) -> None:
    n = a.replay_buffer.pos
    assert n == b.replay_buffer.pos == 600
    np.testing.assert_array_equal(a.replay_buffer.actions[:n], b.replay_buffer.actions[:n])
    assert a._n_updates == b._n_updates > 0
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert th.equal(pa, pb)


def test_same_seed_interleaved_models_act_like_one_alone() -> None:
    solo, first, second = _make_seeded(), _make_seeded(), _make_seeded()
    _train_in_chunks(solo)
    for _ in range(4):  # interleaved in one thread; np.random's global stream also disturbed
        first.learn(150, reset_num_timesteps=False)
        np.random.random(17)
        second.learn(150, reset_num_timesteps=False)
    _same_run(solo, first)
    _same_run(solo, second)


def test_same_seed_models_in_threads_act_like_one_alone() -> None:
    solo, first, second = _make_seeded(), _make_seeded(), _make_seeded()
    _train_in_chunks(solo)
    threads = [threading.Thread(target=_train_in_chunks, args=(m,)) for m in (first, second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    _same_run(solo, first)
    _same_run(solo, second)


# -- cadence and ε schedule -------------------------------------------------------------------


def _count_syncs(model: MaskedDQN) -> list[int]:
    calls: list[int] = []
    original = model._sync_target
    model._sync_target = lambda: (calls.append(model.num_timesteps), original())[1]  # type: ignore[method-assign]
    return calls


def test_study_cadence_and_epsilon_decay() -> None:
    # 10-step episodes; training starts after 100 steps: 2000 decisions and 200 episodes after it
    model = masked_dqn(RandomMaskEnv(episode_length=(10, 10), terminate=False), learning_starts=100)
    syncs = _count_syncs(model)
    model.learn(2_100)
    # Binomial(2000, 5%) (sd 9.7) plus one step per episode end
    assert 270 <= model._n_updates <= 330
    assert syncs == list(range(100, 2_101, 100))  # every 10 episodes (of 210)
    assert model.exploration_rate == pytest.approx(0.99311**200)  # no decay before training began


def test_target_interval_rises_over_the_run(tmp_path: Path) -> None:
    # 10-step episodes, 10 of warm-up, then 200 of training over which the interval goes 2 -> 20
    model = masked_dqn(
        RandomMaskEnv(episode_length=(10, 10), terminate=False),
        learning_starts=100,
        target_update_episodes=2,
        target_update_episodes_final=20,
        anneal_episodes=200,
    )
    syncs = _count_syncs(model)
    assert model.target_update_interval_now() == 2
    model.learn(2_100)
    episodes = [step // 10 for step in syncs]
    gaps = np.diff([0, *episodes])
    # Each gap is the interval due at the sync: it never falls, starts at 2 and ends at 20
    assert gaps[0] == 2 and all(a <= b for a, b in itertools.pairwise(gaps))
    assert gaps[-1] >= 19 and model.target_update_interval_now() == 20
    assert 15 < len(syncs) < 40  # a fixed 2 would give 105 syncs, a fixed 20 ten
    model.save(tmp_path / "model.zip")
    loaded = MaskedDQN.load(tmp_path / "model.zip")
    assert loaded.target_update_episodes_final == 20
    assert loaded._last_target_sync == model._last_target_sync == episodes[-1]
    with pytest.raises(ValueError, match="needs anneal_episodes"):
        masked_dqn(RandomMaskEnv(), target_update_episodes_final=20)
    with pytest.raises(ValueError, match="needs target_update_episodes"):
        masked_dqn(RandomMaskEnv(), target_update_episodes=None, target_update_episodes_final=20)


def test_deterministic_cadence_every_20_steps() -> None:
    model = masked_dqn(
        RandomMaskEnv(episode_length=(10, 10)),
        learning_starts=100,
        gradient_step_prob=None,
        train_freq=20,
    )
    model.learn(2_100)
    assert model._n_updates == 2_000 // 20 + 200


def test_epsilon_floor() -> None:
    model = masked_dqn(
        RandomMaskEnv(episode_length=(1, 1)), learning_starts=0, exploration_decay=0.5
    )
    model.learn(30)
    assert model.exploration_rate == 0.001


def test_sb3_schedules_are_step_based() -> None:
    model = masked_dqn(
        RandomMaskEnv(),
        **SB3_SCHEDULES,
        learning_starts=100,
        train_freq=4,
        target_update_interval=50,
        exploration_fraction=0.5,
        exploration_final_eps=0.05,
    )
    syncs = _count_syncs(model)
    model.learn(1_000)
    assert syncs == list(range(50, 1_001, 50))
    assert model._n_updates == (1_000 - 100) // 4
    assert model.exploration_rate == pytest.approx(0.05)


def test_learning_rate_falls_over_training_episodes() -> None:
    # 10-step episodes, training from step 100: 100 episodes of training in 1_100 steps
    model = masked_dqn(
        RandomMaskEnv(episode_length=(10, 10), terminate=False),
        learning_starts=100,
        learning_rate=1e-3,
        learning_rate_final=1e-4,
        anneal_episodes=200,
    )
    assert model.current_learning_rate() == pytest.approx(1e-3)
    model.learn(1_100)
    assert model._training_episodes == 100
    halfway = 1e-4 + 0.5 * (1e-3 - 1e-4)
    assert model.current_learning_rate() == pytest.approx(halfway)
    # The optimizer ran at the fallen rate (set before the last update, an episode earlier)
    lr = model.policy.optimizer.param_groups[0]["lr"]
    assert halfway <= lr <= halfway + (1e-3 - 1e-4) / 200 + 1e-12
    model.learn(2_000, reset_num_timesteps=False)
    assert model.current_learning_rate() == pytest.approx(1e-4)  # and no further
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)


def test_learning_rate_stays_the_studys_constant_by_default() -> None:
    model = masked_dqn(RandomMaskEnv(), learning_starts=50, learning_rate=5e-4)
    model.learn(500)
    assert model.current_learning_rate() == 5e-4
    assert model.policy.optimizer.param_groups[0]["lr"] == 5e-4
    with pytest.raises(ValueError, match="anneal_episodes"):
        masked_dqn(RandomMaskEnv(), learning_rate_final=1e-4)


def test_shared_epsilon_one_driver() -> None:
    driver = masked_dqn(RandomMaskEnv(), learning_starts=0, exploration_decay=0.9)
    follower = masked_dqn(RandomMaskEnv(), learning_starts=0, exploration_decay=0.9, seed=1)
    driver.share_exploration(follower)
    assert follower.epsilon is driver.epsilon and not follower.drive_exploration
    follower.learn(100)
    assert follower.exploration_rate == 1.0  # the follower does not decay the shared ε
    driver.learn(100)
    assert 0.001 < driver.exploration_rate < 0.9
    assert follower.exploration_rate == driver.exploration_rate
    driver.epsilon.value = 0.25  # a trainer can also set it
    assert follower.exploration_rate == 0.25


# -- logging, evaluation ----------------------------------------------------------------------


def test_logs_loss_exploration_rate_and_q_max(tmp_path: Path) -> None:
    model = masked_dqn(RandomMaskEnv(), learning_starts=50, gradient_step_prob=0.5)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=5)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert {"train/loss", "rollout/exploration_rate", "train/q_max_mean"} <= set(rows[-1])
    assert rows[-1]["train/q_max_mean"] != ""
    assert float(rows[-1]["train/action_gap"]) >= 0.0


def test_action_gap_is_best_allowed_minus_second_over_rows_with_a_choice() -> None:
    q = th.tensor([[5.0, 9.0, 7.0, 1.0], [3.0, 2.0, 8.0, 0.0], [4.0, 6.0, 6.0, 2.0]])
    allowed = th.tensor(
        [[True, False, True, True], [False, False, True, False], [True, True, True, False]]
    )
    # Row 0: 9 is restricted, so 7 - 5; row 1 has one allowed action (no choice); row 2: a tie
    assert action_gap(q, allowed) == pytest.approx((2.0 + 0.0) / 2)
    assert np.isnan(action_gap(q[1:2], allowed[1:2]))


def test_sb3_contrib_maskable_evaluation(tmp_path: Path) -> None:
    model = masked_dqn(RandomMaskEnv(), learning_starts=50)
    eval_env = RandomMaskEnv()
    mean, _ = evaluate_policy(model, Monitor(eval_env), n_eval_episodes=5)  # type: ignore[arg-type]
    assert np.isfinite(mean) and len(eval_env.log) > 0  # the env refuses masked actions
    callback = MaskableEvalCallback(
        Monitor(RandomMaskEnv()), eval_freq=100, n_eval_episodes=3, log_path=str(tmp_path)
    )
    model.learn(300, callback=callback)
    assert np.isfinite(callback.last_mean_reward)
    assert len(np.load(tmp_path / "evaluations.npz")["results"]) == 3


# -- save / load ------------------------------------------------------------------------------

OPTIONS = {
    "penalty": 50.0,
    "duration_discount": False,
    "gradient_step_prob": 0.1,
    "episode_end_gradient_steps": 2,
    "target_update_episodes": 3,
    "exploration_decay": 0.95,
    "exploration_final_eps": 0.02,
    "gamma": 0.95,
    "batch_size": 16,
}


def test_save_load_round_trip_and_continue(tmp_path: Path) -> None:
    # Masks from action_masks() only: the buffer then stores penalty * ~mask
    model = masked_dqn(RandomMaskEnv(info_keys=False), learning_starts=50, **OPTIONS)
    model.learn(300)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "replay.pkl")

    loaded = MaskedDQN.load(tmp_path / "model.zip", env=RandomMaskEnv(info_keys=False))
    assert type(loaded) is MaskedDQN and isinstance(loaded.policy, MaskedDQNPolicy)
    assert loaded.replay_buffer_class is MaskedReplayBuffer
    for name, value in OPTIONS.items():
        assert getattr(loaded, name) == value, name
    assert loaded.exploration_rate == model.exploration_rate < 1.0
    assert loaded.policy_kwargs == model.policy_kwargs
    assert loaded._rng.bit_generator.state == model._rng.bit_generator.state
    assert loaded.replay_buffer.rng is loaded._replay_rng
    obs = np.random.default_rng(0).normal(size=(100, 6)).astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )

    without_env = MaskedDQN.load(tmp_path / "model.zip")  # prediction only
    np.testing.assert_array_equal(
        without_env.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )

    loaded.load_replay_buffer(tmp_path / "replay.pkl")
    buf, original = loaded.replay_buffer, model.replay_buffer
    assert isinstance(buf, MaskedReplayBuffer) and buf.pos == original.pos == 300
    for name in ("observations", "actions", "penalties", "next_penalties", "durations"):
        np.testing.assert_array_equal(getattr(buf, name), getattr(original, name))
    assert (buf.penalties[:300] == 50.0).any() and (buf.durations[:300] > 1.0).any()
    assert buf.rng is loaded._replay_rng

    updates, steps = loaded._n_updates, loaded.num_timesteps
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == steps + 200 and loaded._n_updates > updates
    assert loaded.replay_buffer.pos == 500


def test_load_kwargs_and_buffer_discounts(tmp_path: Path) -> None:
    model = masked_dqn(RandomMaskEnv(), learning_starts=50, gamma=0.95)
    model.learn(100)
    model.save(tmp_path / "model.zip")
    del model.replay_buffer.gamma  # as pickled before the buffer held γ
    model.save_replay_buffer(tmp_path / "replay.pkl")

    # load()'s kwargs reach ε and the cadence, which live behind properties
    loaded = MaskedDQN.load(
        tmp_path / "model.zip",
        env=RandomMaskEnv(),
        exploration_rate=0.25,
        gradient_steps=3,
        gradient_step_prob=None,
    )
    assert loaded.exploration_rate == loaded.epsilon.value == 0.25
    assert loaded.gradient_steps == 3 and loaded.gradient_step_prob is None
    assert loaded.replay_buffer.gamma == 0.95
    loaded.load_replay_buffer(tmp_path / "replay.pkl")
    assert loaded.replay_buffer.gamma == 0.95
    assert loaded.replay_buffer.sample(4).discounts is not None

    per_step = MaskedDQN.load(tmp_path / "model.zip", duration_discount=False)
    assert per_step.replay_buffer.gamma is None


# -- SB3 compatibility ------------------------------------------------------------------------


def _fixed_index_sampling(model: DQN) -> DQN:
    """Draw replay indices from one shared-seed generator, the only randomness left in the runs."""
    indices = np.random.default_rng(123)
    buf = model.replay_buffer
    assert buf is not None
    buf.sample = lambda batch_size, env=None: buf._get_samples(
        indices.integers(0, buf.size(), batch_size), env
    )  # type: ignore[method-assign]
    return model


def test_cartpole_identical_to_sb3_dqn() -> None:
    # ε = 0 and no warm-up: greedy actions and replay sampling are all that differ in randomness
    kwargs: dict[str, Any] = {
        "learning_rate": 1e-3,
        "buffer_size": 5_000,
        "learning_starts": 0,
        "batch_size": 32,
        "train_freq": 4,
        "target_update_interval": 50,
        "exploration_initial_eps": 0.0,
        "exploration_final_eps": 0.0,
        "seed": 3,
        "policy_kwargs": {"net_arch": [32, 32, 32], "optimizer_kwargs": {}},  # same (unfused) Adam
    }
    ours = _fixed_index_sampling(
        MaskedDQN("MlpPolicy", gym.make("CartPole-v1"), **SB3_SCHEDULES, **kwargs)
    )
    sb3 = _fixed_index_sampling(DQN("MlpPolicy", gym.make("CartPole-v1"), **kwargs))
    ours.learn(600)
    sb3.learn(600)
    assert ours._n_updates == sb3._n_updates == 150
    for name in ("observations", "actions", "rewards", "dones"):
        np.testing.assert_array_equal(
            getattr(ours.replay_buffer, name), getattr(sb3.replay_buffer, name)
        )
    for p_ours, p_sb3 in zip(
        ours.policy.state_dict().values(), sb3.policy.state_dict().values(), strict=True
    ):
        assert th.equal(p_ours, p_sb3)


@pytest.mark.slow
def test_cartpole_learns_like_sb3_dqn() -> None:
    """rl-zoo's CartPole DQN settings (64x64 net, 30k steps): ~3 min on 2 cores."""
    kwargs: dict[str, Any] = {
        "learning_rate": 2.3e-3,
        "buffer_size": 100_000,
        "learning_starts": 1_000,
        "batch_size": 64,
        "train_freq": 256,
        "gradient_steps": 128,
        "target_update_interval": 10,
        "exploration_fraction": 0.16,
        "exploration_final_eps": 0.04,
        "policy_kwargs": {"net_arch": [64, 64]},
    }
    means: dict[str, list[float]] = {"ours": [], "sb3": []}
    for seed in range(4):
        for name, model in (
            (
                "ours",
                MaskedDQN(
                    "MlpPolicy", gym.make("CartPole-v1"), **SB3_SCHEDULES, seed=seed, **kwargs
                ),
            ),
            ("sb3", DQN("MlpPolicy", gym.make("CartPole-v1"), seed=seed, **kwargs)),
        ):
            model.learn(30_000)
            mean, _ = sb3_evaluate_policy(
                model, Monitor(gym.make("CartPole-v1")), n_eval_episodes=10
            )
            means[name].append(float(mean))
    print(means)  # seen: ours [176, 103, 500, 500], sb3 [168, 334, 500, 500]
    # Seed-to-seed spread is large (100 to 500): both must learn, and agree within it
    assert np.mean(means["ours"]) > 200 and np.mean(means["sb3"]) > 200
    assert abs(np.mean(means["ours"]) - np.mean(means["sb3"])) < 150
