"""
Masked, duration-discounted DQN for the per-agent gantry loader envs.

The study's two changes to deep Q-learning, built on SB3's ``DQN`` by overriding a few methods:

1. Action restrictions as penalties: replay entries are (s, P(s), a, r, s', P(s'), d), where the
   penalty vector P(s) holds a large finite value for each restricted action and 0 for allowed
   ones. Prediction, greedy selection and the TD target use Q(s, a; θ) − P(s, a); exploration
   samples uniformly among the allowed actions only.
2. Duration discount: a step lasts from an agent's request to its next request, so its simulated
   duration d varies; the target is y = r + γ^d · max_a [Q(s', a; θ⁻) − P(s', a)].

Both go through SB3's own extension points: the replay buffer puts γ^d into the samples'
``discounts`` (the field SB3's n-step buffer fills), which DQN's target already applies; the
penalty is the only change to DQN's loss.

Plus the study's exploration schedule (ε multiplied by λ at each episode end once training has
begun), training cadence (a gradient step with probability p after each decision and one at each
episode end, target sync every N episodes) and a numpy fast path for single decisions.

Optionally guided by a hand-written rule (:mod:`gantry_sb3.learning.demonstrations`): warm-up
from the rule's actions, the rule in a decaying share of ε-steps, a large-margin loss on the
rule's transitions; all off by default.

Env interface (all optional; without it ``MaskedDQN`` behaves like plain SB3 DQN): the info keys
of :mod:`gantry_sb3.wrappers.info_keys` (``ACTION_MASK``, ``EXPLORATION_MASK``, ``PENALTY``,
``DURATION``; ``RULE_ACTION`` when guided by a rule) in step and reset infos;
``env.action_masks()`` is the fallback for the current state when the infos lack them.

Several models can learn in one process, each in its own thread: each has its own numpy
generators, and they can share one ε (``share_exploration``). Call ``torch.set_num_threads(1)``
in such a process: for these tiny networks intra-op threads only add overhead and contention.
"""

from __future__ import annotations

import io
import pathlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, TensorDict
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, QNetwork

from gantry_sb3.learning.demonstrations import (
    NO_RULE_ACTION,
    RuleGuidance,
    large_margin_loss,
    rule_guided_actions,
)
from gantry_sb3.learning.fast_policy import NumpyQNetwork
from gantry_sb3.learning.guard import RuleGuard
from gantry_sb3.wrappers.info_keys import (
    ACTION_MASK,
    DURATION,
    EXPLORATION_MASK,
    PENALTY,
    RULE_ACTION,
)

SelfMaskedDQN = TypeVar("SelfMaskedDQN", bound="MaskedDQN")

# Keyword arguments that switch MaskedDQN's study schedules back to SB3 DQN's step-based ones
# (then set train_freq, gradient_steps, target_update_interval, exploration_fraction as in SB3).
SB3_SCHEDULES: dict[str, Any] = {
    "gradient_step_prob": None,
    "episode_end_gradient_steps": 0,
    "target_update_episodes": None,
    "exploration_decay": None,
}


class MaskedReplayBufferSamples(NamedTuple):
    """
    ``ReplayBufferSamples`` (same leading fields, so SB3's code reads them as its own) plus the
    penalty vectors of both states and the demonstrated actions (shape (batch, 1), -1 where the
    transition is no demonstration). ``discounts`` holds γ^d when the buffer discounts by
    duration, else None (DQN then uses γ).
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    penalties: th.Tensor
    next_penalties: th.Tensor
    demo_actions: th.Tensor | None = None


class MaskedReplayBuffer(ReplayBuffer):
    """
    Replay buffer with entries (s, P(s), a, r, s', P(s'), d): the penalty vectors of both states
    and the duration of the transition, given to ``add`` by the algorithm; and, for rule-guided
    learning, which transitions are demonstrations (``demo_actions``: the rule's action where it
    chose the action, -1 elsewhere). Samples carry ``discounts`` γ^d when ``gamma`` is set
    (``MaskedDQN`` sets it from its own γ unless ``duration_discount=False``).

    Samples with its own generator ``rng`` (the model hands it one seeded from its seed), so models
    sharing a process do not draw from numpy's global stream. Same arguments as ``ReplayBuffer``,
    plus:

    :param gamma: discount per unit of duration; None: samples carry no discounts (γ per step)
    :param n_steps: n-step returns, as SB3's ``NStepReplayBuffer``: a sample's reward is
        Σ_k γ^(d_0 + … + d_(k-1)) r_k over its next ``n_steps`` entries, cut after the first
        episode end (so truncation still bootstraps), its next state and penalty those of the
        last entry taken, its discount γ^(d_0 + … + d_last); 1: one-step samples. Needs ``gamma``

    ``kept`` (0 unless set): the first ``kept`` entries are never overwritten; once full, the
    buffer wraps around to ``kept`` instead of 0 (DQfD keeps its demonstrations for the run).
    """

    penalties: np.ndarray
    next_penalties: np.ndarray
    durations: np.ndarray
    demo_actions: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        gamma: float | None = None,
        n_steps: int = 1,
    ) -> None:
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError("MaskedReplayBuffer needs a Discrete action space")
        if n_steps < 1:
            raise ValueError(f"n_steps must be at least 1, got {n_steps}")
        if n_steps > 1 and (gamma is None or optimize_memory_usage):
            raise ValueError("n_steps > 1 needs gamma and no optimize_memory_usage")
        if isinstance(observation_space, spaces.Dict):
            raise ValueError("MaskedReplayBuffer does not support Dict observation spaces")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.gamma = gamma
        self.n_steps = n_steps
        shape = (self.buffer_size, self.n_envs, int(action_space.n))
        self.penalties = np.zeros(shape, dtype=np.float32)
        self.next_penalties = np.zeros(shape, dtype=np.float32)
        self.durations = np.ones((self.buffer_size, self.n_envs), dtype=np.float32)
        self.demo_actions = np.full((self.buffer_size, self.n_envs), NO_RULE_ACTION, np.int64)
        self.rng = np.random.default_rng()
        self.kept = 0
        self.kept_cut = False  # the entry at ``kept`` was overwritten since the kept ones

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        penalties: np.ndarray | None = None,
        next_penalties: np.ndarray | None = None,
        durations: np.ndarray | None = None,
        demo_actions: np.ndarray | None = None,
    ) -> None:
        """
        As ``ReplayBuffer.add``, plus ``penalties`` P(s) and ``next_penalties`` P(s'), shape
        (n_envs, n_actions), ``durations`` and ``demo_actions``, shape (n_envs,). Missing ones
        store 0 / 0 / 1 / -1 (no demonstration).
        """
        if getattr(self, "kept", 0) and self.full and self.pos == self.kept:
            # Overwrites the write after the kept ones: their last no longer runs on into it
            self.kept_cut = True
        # Written before super().add() advances self.pos
        self.penalties[self.pos] = 0.0 if penalties is None else penalties
        self.next_penalties[self.pos] = 0.0 if next_penalties is None else next_penalties
        self.durations[self.pos] = 1.0 if durations is None else durations
        self.demo_actions[self.pos] = NO_RULE_ACTION if demo_actions is None else demo_actions
        super().add(obs, next_obs, action, reward, done, infos)
        if self.pos == 0 and getattr(self, "kept", 0):  # wrapped: keep the first entries
            self.pos = self.kept

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> MaskedReplayBufferSamples:  # type: ignore[override]
        if not self.optimize_memory_usage:
            batch_inds = self.rng.integers(0, self.size(), size=batch_size)
        elif self.full:
            # Index self.pos holds no valid transition when obs and next obs share one array
            batch_inds = (
                self.rng.integers(1, self.buffer_size, size=batch_size) + self.pos
            ) % self.buffer_size
        else:
            batch_inds = self.rng.integers(0, self.pos, size=batch_size)
        return self._get_samples(batch_inds, env=env)

    def _get_samples(
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> MaskedReplayBufferSamples:  # type: ignore[override]
        # pick(array, inds): the entries at inds, shape (batch,) or (batch, n_steps), of each
        # sample's env
        if self.n_envs == 1:
            # Nothing to draw (integers(0, 1) consumes no randomness), and take() on the one
            # env's rows copies the same data as fancy indexing at half the cost
            def pick(array: np.ndarray, inds: np.ndarray) -> np.ndarray:
                return array[:, 0].take(inds, axis=0)
        else:
            env_inds = self.rng.integers(0, self.n_envs, size=len(batch_inds))

            def pick(array: np.ndarray, inds: np.ndarray) -> np.ndarray:
                return array[inds, env_inds if inds.ndim == 1 else env_inds[:, None]]

        # The picked arrays are already copies: no second copy into torch (on CPU, from_numpy
        # is as_tensor at a third of the cost)
        if self.device.type == "cpu":
            to_torch = th.from_numpy
        else:
            to_torch = lambda array: self.to_torch(array, copy=False)  # noqa: E731
        if self.n_steps > 1:
            return self._n_step_samples(batch_inds, pick, to_torch, env)
        if self.optimize_memory_usage:
            next_obs = pick(self.observations, (batch_inds + 1) % self.buffer_size)
        else:
            next_obs = pick(self.next_observations, batch_inds)
        # Only use dones that are not due to timeouts
        dones = pick(self.dones, batch_inds) * (1 - pick(self.timeouts, batch_inds))
        rewards = self._normalize_reward(pick(self.rewards, batch_inds).reshape(-1, 1), env)
        discounts = None
        if self.gamma is not None:
            # γ ** durations, without Tensor.__rpow__'s Python wrapper (~4 µs)
            discounts = th.pow(
                self.gamma, to_torch(pick(self.durations, batch_inds).reshape(-1, 1))
            )
        return MaskedReplayBufferSamples(
            observations=to_torch(self._normalize_obs(pick(self.observations, batch_inds), env)),
            actions=to_torch(pick(self.actions, batch_inds)),
            next_observations=to_torch(self._normalize_obs(next_obs, env)),
            dones=to_torch(dones.reshape(-1, 1)),
            rewards=to_torch(rewards),
            discounts=discounts,
            penalties=to_torch(pick(self.penalties, batch_inds)),
            next_penalties=to_torch(pick(self.next_penalties, batch_inds)),
            demo_actions=to_torch(pick(self.demo_actions, batch_inds).reshape(-1, 1)),
        )

    def _n_step_samples(
        self,
        batch_inds: np.ndarray,
        pick: Callable[[np.ndarray, np.ndarray], np.ndarray],
        to_torch: Callable[[np.ndarray], th.Tensor],
        env: VecNormalize | None,
    ) -> MaskedReplayBufferSamples:
        """Samples with n-step returns (see the class); the first entry's s, a, P(s) and
        demonstration as in one-step samples."""
        rows = self._following_rows(batch_inds)  # (batch, n): each sample's next entries
        newest = (
            self.pos - 1 if self.pos > 0 and not (self.full and self.pos == self.kept) else -1
        ) % self.buffer_size
        # A run of entries ends at an episode end, at the newest entry (its successor is the
        # oldest) and, once the entry after the kept demonstrations was overwritten, at the
        # last of them
        ends = (pick(self.dones, rows) > 0) | (pick(self.timeouts, rows) > 0) | (rows == newest)
        if getattr(self, "kept_cut", False):
            ends |= rows == self.kept - 1
        n = self.n_steps
        last = np.where(ends.any(axis=1), ends.argmax(axis=1), n - 1)
        taken = np.arange(n)[None, :] <= last[:, None]
        durations = np.where(taken, pick(self.durations, rows), np.float32(0))
        before = np.cumsum(durations, axis=1) - durations  # time from the first decision
        gamma = np.float32(self.gamma)  # checked in __init__
        rewards = np.where(taken, self._normalize_reward(pick(self.rewards, rows), env), 0)
        returns = (rewards * gamma**before).sum(axis=1, keepdims=True, dtype=np.float32)
        end_rows = rows[np.arange(len(rows)), last]
        dones = pick(self.dones, end_rows) * (1 - pick(self.timeouts, end_rows))
        return MaskedReplayBufferSamples(
            observations=to_torch(self._normalize_obs(pick(self.observations, batch_inds), env)),
            actions=to_torch(pick(self.actions, batch_inds)),
            next_observations=to_torch(
                self._normalize_obs(pick(self.next_observations, end_rows), env)
            ),
            dones=to_torch(dones.reshape(-1, 1)),
            rewards=to_torch(returns),
            discounts=to_torch(gamma ** durations.sum(axis=1, keepdims=True, dtype=np.float32)),
            penalties=to_torch(pick(self.penalties, batch_inds)),
            next_penalties=to_torch(pick(self.next_penalties, end_rows)),
            demo_actions=to_torch(pick(self.demo_actions, batch_inds).reshape(-1, 1)),
        )

    def _following_rows(self, batch_inds: np.ndarray) -> np.ndarray:
        """(batch, n_steps): each index and the n_steps - 1 written after it (wrapping to
        ``kept``, where writing resumes once the buffer is full)."""
        rows = np.empty((len(batch_inds), self.n_steps), np.int64)
        rows[:, 0] = batch_inds
        for k in range(1, self.n_steps):
            following = rows[:, k - 1] + 1
            following[following == self.buffer_size] = self.kept
            rows[:, k] = following
        return rows


@dataclass
class SharedEpsilon:
    """Exploration rate ε as a mutable object, so several models can hold the same one."""

    value: float = 1.0


class ActionRestrictions:
    """
    Action restrictions of one state per env: penalty vector P(s), allowed actions (for greedy
    selection) and exploration mask (for random actions).

    :param n_envs: number of states (one per env)
    :param n_actions: size of the Discrete action space
    :param penalty: penalty of a restricted action when only a bool mask is known
    """

    def __init__(self, n_envs: int, n_actions: int, penalty: float) -> None:
        self.n_actions = n_actions
        self.penalty_value = penalty
        self.penalty = np.zeros((n_envs, n_actions), dtype=np.float32)
        self.allowed = np.ones((n_envs, n_actions), dtype=bool)
        self.explore = np.ones((n_envs, n_actions), dtype=bool)

    @classmethod
    def from_masks(
        cls, masks: np.ndarray | None, n_envs: int, n_actions: int, penalty: float
    ) -> ActionRestrictions:
        """Restrictions from bool masks (True = allowed), e.g. sb3-contrib's ``action_masks``."""
        restrictions = cls(n_envs, n_actions, penalty)
        if masks is not None:
            for i, mask in enumerate(np.asarray(masks, dtype=bool).reshape(n_envs, n_actions)):
                restrictions.set_allowed(i, mask)
        return restrictions

    def read_info(self, i: int, info: dict[str, Any]) -> bool:
        """Set state ``i`` from an info dict; False (nothing changed) if it has no restriction keys."""
        allowed = info.get(ACTION_MASK)
        penalty = info.get(PENALTY)
        if allowed is None:
            if penalty is None:
                return False
            allowed = np.asarray(penalty) == 0
        allowed = self._set_allowed(i, allowed)
        if penalty is None:
            self.penalty[i] = self.penalty_value * ~allowed
        else:
            self.penalty[i] = penalty
        explore = info.get(EXPLORATION_MASK)
        # A stricter exploration mask that leaves nothing falls back to the action mask
        # (count_nonzero: a third of any()'s cost on these small masks)
        self.explore[i] = allowed if explore is None or not np.count_nonzero(explore) else explore
        return True

    def set_allowed(self, i: int, allowed: np.ndarray) -> None:
        """Set state ``i`` from a bool mask alone."""
        allowed = self._set_allowed(i, allowed)
        self.penalty[i] = self.penalty_value * ~allowed
        self.explore[i] = allowed

    def clear(self, i: int) -> None:
        """State ``i`` is unrestricted."""
        self.penalty[i] = 0.0
        self.allowed[i] = True
        self.explore[i] = True

    def _set_allowed(self, i: int, allowed: np.ndarray) -> np.ndarray:
        row = self.allowed[i]  # a view: writing it sets state i
        row[:] = allowed
        if not np.count_nonzero(row):
            # The env should never do this; treating the state as unrestricted keeps argmax meaningful
            row[:] = True
        return row

    def random_action(self, i: int, rng: np.random.Generator) -> int:
        """Uniform among the actions exploration may pick in state ``i``."""
        choices = np.flatnonzero(self.explore[i])
        return int(choices[rng.integers(choices.size)])


def _default_policy_kwargs(policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    kwargs = {"net_arch": [32, 32, 32], **(policy_kwargs or {})}
    if (
        "optimizer_class" not in kwargs
        and "optimizer_kwargs" not in kwargs
        and th.__version__ >= "2.4"
    ):
        # Fused Adam (same algorithm): its step costs ~50 µs here instead of ~190 µs
        kwargs["optimizer_kwargs"] = {"fused": True}
    return kwargs


def action_gap(q_values: th.Tensor, allowed: th.Tensor) -> float:
    """Mean over the rows with two allowed actions or more of the best allowed Q minus the
    second best: how far greedy's choice is from its runner-up. Where it is within the
    network's own error, greedy choices follow noise (the collapsed finals of the 3- and 4-loader
    lines, docs/results-lines.md, twenty-second). NaN when no row has two allowed actions.
    """
    if q_values.shape[1] < 2:
        return float("nan")
    # In numpy from the top two on: half the cost of torch's boolean indexing (~25 µs)
    top2 = q_values.masked_fill(~allowed, -th.inf).topk(2, dim=1).values.cpu().numpy()
    gaps = top2[:, 0] - top2[:, 1]
    gaps = gaps[gaps < np.inf]  # inf: one allowed action, no choice
    return float(gaps.mean()) if gaps.size else float("nan")


def _mean(values: list[float]) -> float:
    # np.mean costs ~4 µs; one gradient step per call is the common case
    return values[0] if len(values) == 1 else float(np.mean(values))


def _innermost(env: VecEnv) -> VecEnv:
    # VecEnvWrapper keeps its own (never updated) reset_infos; the real ones are innermost
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env


# Modules whose forward does not depend on the training mode (unlike dropout or batch norm)
_MODE_FREE_MODULES: frozenset[type[th.nn.Module]] = frozenset(
    {
        QNetwork,
        FlattenExtractor,
        th.nn.Flatten,
        th.nn.Sequential,
        th.nn.Linear,
        th.nn.Identity,
        th.nn.ReLU,
        th.nn.Tanh,
        th.nn.LeakyReLU,
        th.nn.ELU,
        th.nn.SiLU,
        th.nn.GELU,
        th.nn.Sigmoid,
    }
)


class MaskedDQNPolicy(DQNPolicy):
    """
    ``DQNPolicy`` (MLP by default) whose ``set_training_mode`` skips the module walk (~25 µs):
    ``collect_rollouts`` and ``train`` switch the mode at every rollout, i.e. at every decision
    at the study's cadence. When no module of the Q-network behaves differently in training
    mode (Linear layers and activations, as the study's MLP), only the policy's own flag
    follows the mode; otherwise the walk runs when the mode changes. Do not toggle sub-modules'
    modes directly.
    """

    def __init__(self, *args: Any, average_weights: bool = False, **kwargs: Any) -> None:
        # Read by _build, which DQNPolicy.__init__ calls
        self.average_weights = average_weights
        super().__init__(*args, **kwargs)
        self._mode_matters = any(type(m) not in _MODE_FREE_MODULES for m in self.q_net.modules())

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        if self.average_weights:
            # Not in the optimizer: MaskedDQN moves it towards q_net (see ``average_episodes``)
            self.q_net_average = self.make_q_net()
            self.q_net_average.load_state_dict(self.q_net.state_dict())
            self.q_net_average.set_training_mode(False)

    @property
    def acting_q_net(self) -> QNetwork:
        """The Q-network that picks actions: the weight average where there is one."""
        return self.q_net_average if self.average_weights else self.q_net

    def _predict(self, observation: Any, deterministic: bool = True) -> th.Tensor:
        return self.acting_q_net._predict(observation, deterministic=deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "average_weights": self.average_weights}

    def set_training_mode(self, mode: bool) -> None:
        if not self._mode_matters:
            self.training = mode
        elif mode != self.training:
            super().set_training_mode(mode)


# DQN arguments whose defaults MaskedDQN changes to the study's; the others keep DQN's defaults
STUDY_DEFAULTS: dict[str, Any] = {
    "buffer_size": 100_000,
    "learning_starts": 10_000,
    "batch_size": 64,
    "train_freq": 1,
    "exploration_final_eps": 0.001,
    # A 3x32 MLP gains nothing from a GPU, and decisions run in numpy
    "device": "cpu",
}


class MaskedDQN(DQN):
    """
    DQN with action restrictions as penalties and duration-discounted targets (see module doc).

    Defaults follow the study: MLP 3x32 ReLU, batch 64, buffer 10^5, learning_starts 10^4,
    γ 0.99, ε_min 0.001; ε-decay per episode, gradient step with probability 5% per decision plus
    one per episode end, target sync every 10 episodes. ``**SB3_SCHEDULES`` restores SB3's
    step-based cadence and linear ε schedule; without the env keys it then behaves like SB3's DQN.

    All arguments but ``policy`` and ``env`` are keywords. Those not listed below go to ``DQN``
    and mean the same there, but ``n_steps``: the n-step returns of the ``MaskedReplayBuffer``
    (``replay_buffer_kwargs["n_steps"]``, discounted by the steps' durations; SB3's own n-step
    buffer would not carry the penalties), so ``model.n_steps`` stays SB3's 1; it excludes
    ``munchausen_tau`` and needs ``duration_discount``. Their defaults are DQN's, except those
    in ``STUDY_DEFAULTS``
    (buffer_size, learning_starts, batch_size, train_freq, exploration_final_eps,
    ``device="cpu"``), ``replay_buffer_class=MaskedReplayBuffer``, and ``policy_kwargs``:
    net_arch [32, 32, 32] and Adam with ``fused=True`` unless it sets an optimizer (same
    algorithm, step ~4x cheaper for these small tensors; not bit-identical to the unfused one).
    The study's own arguments:

    :param penalty: P(s, a) of a restricted action when only a bool mask is known (masks given to
        ``predict``, envs without the ``PENALTY`` info key). Finite, never inf (0·inf is NaN),
        and large against the Q-value range: 100 suits rewards of order 1. Greedy selection also
        never picks a disallowed action even if Q-values spread wider than the penalty.
    :param duration_discount: discount each transition by γ^d with d the ``DURATION`` info key
        (1 when absent); False: plain γ per step
    :param gradient_step_prob: after each decision, do one gradient step with this probability
        (study: 0.05); None: SB3's ``gradient_steps`` per ``train_freq`` rollout (e.g.
        ``train_freq=20, gradient_steps=1`` for the study's deterministic variant)
    :param episode_end_gradient_steps: extra gradient steps at each episode end (study: 1),
        done after the rollout in which the episode ended
    :param target_update_episodes: sync the target network every this many episodes (study: 10);
        None: every ``target_update_interval`` steps as in SB3
    :param target_update_episodes_final: the sync interval moves linearly from
        ``target_update_episodes`` to this over ``anneal_episodes`` episodes of training (a
        sync comes once that many episodes have ended since the last), so a rising interval
        holds the targets steadier late in the run than early; None: fixed, as in the study
    :param exploration_decay: λ: once training has begun (``num_timesteps > learning_starts``),
        ε is multiplied by λ at each episode end, floored at ``exploration_final_eps``
        (0.99311 takes 1 to 0.001 in 1000 episodes); None: SB3's linear schedule over
        ``exploration_fraction`` of the run
    :param epsilon: a ``SharedEpsilon`` to use (e.g. another model's); default: a new one at
        ``exploration_initial_eps``
    :param drive_exploration: whether this model updates ε; False for all but one of the models
        sharing an ε (or for all, if the trainer sets ``epsilon.value`` itself)
    :param fast_inference: pick actions with a numpy forward pass when the Q-network is a plain
        MLP on a Box observation (same actions as torch, several times faster per decision)
    :param double_q: Double DQN targets (the online network picks the next action, the target
        network values it), with the penalty on both; off by default, as in the study
    :param munchausen_tau: Munchausen-DQN targets (Vieillard et al. 2020) at this softmax
        temperature τ: the reward gains α · clip(τ log π(a|s), ``munchausen_clip``, 0) and the
        max over s' becomes the soft value Σ π(a'|s') (Q − τ log π)(s', a'), π the softmax of
        the target network's (Q − P) / τ (restricted actions get no weight). The log-policy
        bonus is an implicit KL penalty between successive greedy policies, so one update
        flips the policy less. None: off, as in the study; excludes ``double_q``
    :param munchausen_alpha: α, the weight of the log-policy bonus (the paper's 0.9)
    :param munchausen_clip: l₀, the lower clip of τ log π (the paper's −1)
    :param munchausen_start_episodes: DQN's (masked max) targets until this many training
        episodes have ended, Munchausen's from then on: learning moves freely first and is held
        steadier later (0: from the start)
    :param learning_rate_final: the learning rate falls linearly to this over
        ``anneal_episodes`` episodes of training (None: SB3's ``learning_rate`` schedule, which
        runs on timesteps, the study's constant)
    :param anneal_episodes: the episodes of that fall: the run's budget
    :param hysteresis: hysteretic Q-learning (Matignon et al. 2007): a sample whose target lies
        below its Q-value (a negative TD error) weighs this much (0 < h < 1) in the loss, the
        others 1, so a value falls more slowly than it rises. A cooperative loader's bad outcome
        is often another loader's exploration or change of policy, not its own action's worth;
        learning less from it keeps the loaders' coordinated policies from unlearning each
        other. None: every sample weighs 1, as in the study
    :param average_episodes: act outside training (``predict``: validation, evaluation, the
        guard, ``serve``; and ``export``) with an exponential moving average of the learned
        Q-network's weights over about this many episodes, updated at each episode end,
        instead of the latest weights (weight averaging, Nikishin et al. 2018): a late update
        that flips the greedy policy into a worse cycle moves the average only a little.
        Training's own ε-greedy steps keep the learned weights. The average starts from the
        weights of the first training call (after the pre-training). None: the latest
        weights, as in the study
    :param rule_guidance: learning guided by a hand-written rule whose actions the env sends
        (``RULE_ACTION``): warm-up, exploration share, margin loss
        (:class:`~gantry_sb3.learning.demonstrations.RuleGuidance`); default: none, the study's
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MaskedDQNPolicy,
        "CnnPolicy": CnnPolicy,
    }
    replay_buffer: MaskedReplayBuffer

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        *,
        penalty: float = 100.0,
        duration_discount: bool = True,
        gradient_step_prob: float | None = 0.05,
        episode_end_gradient_steps: int = 1,
        target_update_episodes: int | None = 10,
        target_update_episodes_final: int | None = None,
        exploration_decay: float | None = 0.99311,
        epsilon: SharedEpsilon | None = None,
        drive_exploration: bool = True,
        fast_inference: bool = True,
        double_q: bool = False,
        munchausen_tau: float | None = None,
        munchausen_alpha: float = 0.9,
        munchausen_clip: float = -1.0,
        munchausen_start_episodes: int = 0,
        learning_rate_final: float | None = None,
        anneal_episodes: int | None = None,
        average_episodes: int | None = None,
        hysteresis: float | None = None,
        rule_guidance: RuleGuidance | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if not np.isfinite(penalty):
            raise ValueError("penalty must be finite (0 * inf is NaN)")
        n_steps = kwargs.pop("n_steps", 1)
        if n_steps != 1:
            if not duration_discount:
                raise ValueError("n_steps needs duration_discount (no durations: each step is 1)")
            if munchausen_tau is not None:
                raise ValueError("n_steps and munchausen_tau exclude each other")
            kwargs["replay_buffer_kwargs"] = {
                **(kwargs.get("replay_buffer_kwargs") or {}),
                "n_steps": n_steps,
            }
        if (
            gradient_step_prob is None
            and kwargs.get("gradient_steps", 1) < 0
            and episode_end_gradient_steps > 0
        ):
            raise ValueError("episode_end_gradient_steps needs gradient_steps >= 0")
        if learning_rate_final is not None and (anneal_episodes is None or anneal_episodes < 1):
            raise ValueError("learning_rate_final needs anneal_episodes >= 1")
        if average_episodes is not None and average_episodes < 1:
            raise ValueError("average_episodes must be at least 1")
        if target_update_episodes_final is not None:
            if target_update_episodes is None or target_update_episodes_final < 1:
                raise ValueError(
                    "target_update_episodes_final needs target_update_episodes and must be >= 1"
                )
            if anneal_episodes is None or anneal_episodes < 1:
                raise ValueError("target_update_episodes_final needs anneal_episodes >= 1")
        if hysteresis is not None and not 0 < hysteresis < 1:
            raise ValueError(f"hysteresis must lie between 0 and 1 (exclusive), got {hysteresis}")
        if munchausen_tau is not None and not munchausen_tau > 0:
            raise ValueError("munchausen_tau must be positive")
        if munchausen_start_episodes < 0:
            raise ValueError("munchausen_start_episodes must be at least 0")
        if munchausen_tau is not None and double_q:
            raise ValueError(
                "munchausen_tau and double_q exclude each other (both replace the max)"
            )
        keeps = rule_guidance is not None and rule_guidance.keep_demonstrations
        if keeps and kwargs.get("optimize_memory_usage"):
            # There the last entry's next observation is written over the first entry
            raise ValueError("keep_demonstrations does not support optimize_memory_usage")
        kwargs = {**STUDY_DEFAULTS, **kwargs}
        kwargs["replay_buffer_class"] = kwargs.get("replay_buffer_class") or MaskedReplayBuffer
        kwargs["policy_kwargs"] = _default_policy_kwargs(kwargs.get("policy_kwargs"))
        if average_episodes is not None:
            kwargs["policy_kwargs"]["average_weights"] = True
        # DQN.__init__ resets exploration_rate to 0 through the property: give it a holder of
        # its own, replaced below (an ``epsilon`` passed in keeps its value)
        self.epsilon = SharedEpsilon()
        super().__init__(policy, env, _init_setup_model=False, **kwargs)
        self.epsilon = (
            epsilon if epsilon is not None else SharedEpsilon(self.exploration_initial_eps)
        )
        if average_episodes is not None and not issubclass(self.policy_class, MaskedDQNPolicy):
            raise ValueError("average_episodes needs a MaskedDQNPolicy (the MlpPolicy)")
        self.penalty = penalty
        self.duration_discount = duration_discount
        self.gradient_step_prob = gradient_step_prob
        self.episode_end_gradient_steps = episode_end_gradient_steps
        self.target_update_episodes = target_update_episodes
        self.target_update_episodes_final = target_update_episodes_final
        # The episode count (``_n_episodes``) at the last sync of a scheduled interval
        self._last_target_sync = 0
        self.exploration_decay = exploration_decay
        self.drive_exploration = drive_exploration
        self.fast_inference = fast_inference
        self.double_q = double_q
        self.munchausen_tau = munchausen_tau
        self.munchausen_alpha = munchausen_alpha
        self.munchausen_clip = munchausen_clip
        self.munchausen_start_episodes = munchausen_start_episodes
        self.learning_rate_final = learning_rate_final
        self.anneal_episodes = anneal_episodes
        self.average_episodes = average_episodes
        self.hysteresis = hysteresis
        self.rule_guidance = rule_guidance if rule_guidance is not None else RuleGuidance()
        # Episodes ended since training began: the clock of the rule share and the margin weight
        self._training_episodes = 0
        self._pretrained = False  # the pre-training steps are owed (once, when training begins)
        # The rule's action in the current / next state per env (None: not guided), and which
        # of the actions just sampled the rule chose
        self._rule_actions: np.ndarray | None = None
        self._next_rule_actions: np.ndarray | None = None
        self._by_rule: np.ndarray | None = None
        # Gradient steps owed to the study's cadence, consumed by the next train() call
        self._due_gradient_steps = 0
        self._n_episodes = 0
        # Episodes that ended in the last env step (set by _store_transition, used by _on_step)
        self._n_done = 0
        # The model's own generators (exploration and cadence, replay sampling): set by
        # set_random_seed, or restored by load()
        self._rng: np.random.Generator | None = None
        self._replay_rng: np.random.Generator | None = None
        self._restrictions: ActionRestrictions | None = None
        self._next_restrictions: ActionRestrictions | None = None
        self._durations: np.ndarray | None = None
        self._env_has_masks = False
        # numpy mirrors of q_net (training's collection) and of the acting network (the same
        # object unless average_episodes is set)
        self._fast_q: NumpyQNetwork | None = None
        self._fast_acting_q: NumpyQNetwork | None = None
        self._policy_parameters: list[th.nn.Parameter] = []
        # Set after training by agent.rule_guard's calibration (saved with the model); None:
        # greedy steps take the learned argmax, as in the study
        self.rule_guard: RuleGuard | None = None

        if _init_setup_model:
            self._setup_model()

    # -- ε and cadence as attributes SB3's loop already reads --------------------------------

    @property
    def exploration_rate(self) -> float:
        """ε, read from (and written to) the possibly shared ``epsilon``."""
        return self.epsilon.value

    @exploration_rate.setter
    def exploration_rate(self, value: float) -> None:
        self.epsilon.value = value

    @property
    def gradient_steps(self) -> int:
        """
        Gradient steps ``learn`` does after the current rollout: SB3's fixed number (unless
        ``gradient_step_prob`` is set) plus those owed to the study's cadence.
        """
        if self.gradient_step_prob is None:
            if self._gradient_steps < 0:
                return self._gradient_steps  # SB3: as many as steps collected
            return self._gradient_steps + self._due_gradient_steps
        return self._due_gradient_steps

    @gradient_steps.setter
    def gradient_steps(self, value: int) -> None:
        self._gradient_steps = value

    def share_exploration(self, *others: MaskedDQN) -> None:
        """Make ``others`` use this model's ε; this model keeps driving its schedule."""
        for other in others:
            other.epsilon = self.epsilon
            other.drive_exploration = False

    # -- setup, seeding, save/load ------------------------------------------------------------

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMaskedDQN],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMaskedDQN:
        """SB3's ``load``; ``exploration_rate`` and ``gradient_steps`` may be among ``kwargs``."""
        # SB3 writes kwargs straight into the instance dict, where a property never sees them
        through_properties = {
            name: kwargs.pop(name)
            for name in ("exploration_rate", "gradient_steps")
            if name in kwargs
        }
        model = super().load(
            path, env, device, custom_objects, print_system_info, force_reset, **kwargs
        )
        for name, value in through_properties.items():
            setattr(model, name, value)
        return model

    def _setup_model(self) -> None:
        if not issubclass(self.replay_buffer_class, MaskedReplayBuffer):  # type: ignore[arg-type]
            raise ValueError("MaskedDQN needs a MaskedReplayBuffer (sub)class")
        if isinstance(self.observation_space, spaces.Dict):
            raise ValueError("MaskedDQN does not support Dict observation spaces")
        # γ^d in the samples' discounts, as SB3 hands γ to its n-step buffer
        self.replay_buffer_kwargs = {
            **self.replay_buffer_kwargs,
            "gamma": self._duration_gamma(),
        }
        # Generators restored by load() must survive the reseeding in super()._setup_model()
        restored = self._rng, self._replay_rng
        super()._setup_model()
        if restored[0] is not None and restored[1] is not None:
            self._rng, self._replay_rng = restored
        self.replay_buffer.rng = self._replay_rng
        use_fast = self.fast_inference and NumpyQNetwork.supports(self.q_net)
        self._fast_q = NumpyQNetwork(self.q_net) if use_fast else None
        self._fast_acting_q = self._fast_q
        if use_fast and self.acting_q_net is not self.q_net:
            self._fast_acting_q = NumpyQNetwork(self.acting_q_net)
        # For gradient clipping: walking the modules for them at each step costs ~25 µs
        self._policy_parameters = list(self.policy.parameters())

    @property
    def acting_q_net(self) -> QNetwork:
        """The Q-network that picks actions (``q_net``, or its weight average)."""
        return getattr(self.policy, "acting_q_net", self.q_net)  # type: ignore[no-any-return]

    def _duration_gamma(self) -> float | None:
        return self.gamma if self.duration_discount else None

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed SB3's generators and this model's own ones (exploration, cadence, replay)."""
        super().set_random_seed(seed)
        # Own generators: several models in one process must not share numpy's global stream
        self._rng, self._replay_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2)
        )
        if self.replay_buffer is not None:
            self.replay_buffer.rng = self._replay_rng

    def set_parameters(
        self,
        load_path_or_dict: str | TensorDict,
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        self._refresh_fast_q()

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        super().load_replay_buffer(path, truncate_last_traj)
        if not hasattr(self.replay_buffer, "demo_actions"):  # pickled before it held them
            shape = (self.replay_buffer.buffer_size, self.replay_buffer.n_envs)
            self.replay_buffer.demo_actions = np.full(shape, NO_RULE_ACTION, np.int64)
        # Sampling continues the model's generator (saved with the model), not the pickled copy
        self.replay_buffer.rng = self._replay_rng
        # The model's γ and n decide the discounts (buffers pickled before they held γ lack it)
        self.replay_buffer.gamma = self._duration_gamma()
        self.replay_buffer.n_steps = self.replay_buffer_kwargs.get("n_steps", 1)

    def _excluded_save_params(self) -> list[str]:
        # The numpy mirrors and the parameter list only refer to the policy's weights; all are
        # rebuilt on load
        return [
            *super()._excluded_save_params(),
            "_fast_q",
            "_fast_acting_q",
            "_policy_parameters",
        ]

    def _refresh_fast_q(self, only_copies: bool = False) -> None:
        """Re-bind the numpy mirrors to the weights (``only_copies``: those that hold a copy,
        off the CPU; on it they view the weights and see in-place updates)."""
        for fast in {self._fast_q, self._fast_acting_q} - {None}:
            if not (only_copies and fast.views_parameters):
                fast.refresh()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        resets_env = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.env is not None
        self._env_has_masks = self.env.has_attr("action_masks")
        n_envs, n_actions = self.env.num_envs, int(self.action_space.n)
        if (
            resets_env
            or self._restrictions is None
            or self._restrictions.penalty.shape != (n_envs, n_actions)
        ):
            self._restrictions = ActionRestrictions(n_envs, n_actions, self.penalty)
            self._next_restrictions = ActionRestrictions(n_envs, n_actions, self.penalty)
            self._durations = np.ones(n_envs, dtype=np.float32)
            self._rule_actions = self._next_rule_actions = self._by_rule = None
            if self.rule_guidance.active:
                self._rule_actions = np.full(n_envs, NO_RULE_ACTION, np.int64)
                self._next_rule_actions = self._rule_actions.copy()
                self._by_rule = np.zeros(n_envs, dtype=bool)
                if not any(RULE_ACTION in info for info in _innermost(self.env).reset_infos):
                    raise ValueError(
                        f"rule guidance needs the env to send the rule's actions (info key "
                        f"{RULE_ACTION!r}); give the views a rule (AgentView(..., rule=...))"
                    )
            self._read_current_restrictions(list(range(n_envs)))
        return result

    # -- collecting experience ------------------------------------------------------------------

    def _read_current_restrictions(self, indices: list[int]) -> None:
        """Current-state restrictions of freshly reset envs: reset infos, else ``action_masks()``."""
        assert self.env is not None and self._restrictions is not None
        reset_infos = _innermost(self.env).reset_infos
        unknown = []
        rule_actions = self._rule_actions
        for i in indices:
            if not self._restrictions.read_info(i, reset_infos[i]):
                self._restrictions.clear(i)
                unknown.append(i)
            if rule_actions is not None:
                rule_actions[i] = reset_infos[i].get(RULE_ACTION, NO_RULE_ACTION)
        self._ask_env_masks(self._restrictions, unknown)

    def _ask_env_masks(self, restrictions: ActionRestrictions, indices: list[int]) -> None:
        # Slow path (one env_method call): only for envs whose infos lack the restriction keys
        if indices and self._env_has_masks:
            assert self.env is not None
            for i, mask in zip(
                indices, self.env.env_method("action_masks", indices=indices), strict=True
            ):
                restrictions.set_allowed(i, mask)

    def _select_actions(
        self,
        obs: np.ndarray,
        restrictions: ActionRestrictions,
        eps: float,
        learned: bool = False,
    ) -> np.ndarray:
        """ε-greedy on Q − P: random actions among the exploration mask, greedy among allowed ones
        (of the learned weights if ``learned``, else of the acting network)."""
        n = obs.shape[0]
        if n == 1:
            # One env, the per-decision case: a scalar draw, no batch bookkeeping
            if eps > 0 and self._rng.random() < eps:
                return np.array([restrictions.random_action(0, self._rng)])
            return self._greedy_actions(obs, restrictions, learned)
        explore = self._rng.random(n) < eps if eps > 0 else np.zeros(n, dtype=bool)
        actions = np.empty(n, dtype=np.int64)
        if not explore.all():
            actions[:] = self._greedy_actions(obs, restrictions, learned)
        for i in np.flatnonzero(explore):
            actions[i] = restrictions.random_action(i, self._rng)
        return actions

    def _greedy_actions(
        self, obs: np.ndarray, restrictions: ActionRestrictions, learned: bool = False
    ) -> np.ndarray:
        """argmax of Q − P over the allowed actions, one per observation."""
        # Q − P already ranks restricted actions last unless Q spreads exceed the penalty;
        # the hard mask makes "never a disallowed action" hold regardless
        scores = self._q_values(obs, learned) - restrictions.penalty
        scores = np.where(restrictions.allowed, scores, -np.inf)
        greedy = scores.argmax(axis=1)
        guard = self.rule_guard
        return greedy if guard is None else guard.choose(obs, scores, greedy)

    def _q_values(self, obs: np.ndarray, learned: bool = False) -> np.ndarray:
        """Q(s, ·) of the acting network (of the learned weights if ``learned``) for a batch of
        observations, as numpy."""
        fast_q = self._fast_q if learned else self._fast_acting_q
        if fast_q is not None:
            return fast_q(obs)
        net = self.q_net if learned else self.acting_q_net
        with th.no_grad():
            return net(th.as_tensor(obs, device=self.device)).cpu().numpy()

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: Any = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        # Warm-up explores too, but unlike SB3 only among the allowed actions
        warmup = self.num_timesteps < learning_starts
        eps = 1.0 if warmup else self.exploration_rate
        obs, restrictions = self._last_obs, self._restrictions
        assert obs is not None and restrictions is not None
        share = 0.0
        if self._rule_actions is not None:
            share = self.rule_guidance.exploration_share(warmup, self._training_episodes)
        if share == 0.0:  # not guided, or no rule actions now: the study's choice
            if self._by_rule is not None:
                self._by_rule[:] = False
            # Training explores with the learned weights; only acting outside it uses the average
            actions = self._select_actions(obs, restrictions, eps, learned=True)  # type: ignore[arg-type]
            return actions, actions
        assert self._rule_actions is not None
        actions, self._by_rule = rule_guided_actions(
            self._rng,  # type: ignore[arg-type]
            eps,
            share,
            self._rule_actions,
            restrictions,
            lambda: self._greedy_actions(obs, restrictions, learned=True),  # type: ignore[arg-type]
        )
        return actions, actions

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``_store_transition`` (non-Dict observations) plus P(s), P(s'), durations and,
        when guided by a rule, the demonstrated actions."""
        assert self._restrictions is not None and self._next_restrictions is not None
        assert self._durations is not None
        current, following = self._restrictions, self._next_restrictions
        next_rule_actions = self._next_rule_actions
        demo_actions = None
        if self._by_rule is not None:
            demo_actions = np.where(self._by_rule, buffer_action, NO_RULE_ACTION)
        # P(s'): for an env whose episode ended, its step info still describes the terminal state
        unknown = []
        for i, info in enumerate(infos):
            self._durations[i] = info.get(DURATION, 1.0)
            if next_rule_actions is not None:
                next_rule_actions[i] = info.get(RULE_ACTION, NO_RULE_ACTION)
            if not following.read_info(i, info):
                following.clear(i)
                if not dones[i]:
                    unknown.append(i)
        if unknown:
            self._ask_env_masks(following, unknown)

        if self._vec_normalize_env is not None:
            new_obs_ = self._vec_normalize_env.get_original_obs()
            reward_ = self._vec_normalize_env.get_original_reward()
        else:
            self._last_original_obs, new_obs_, reward_ = self._last_obs, new_obs, reward
        done_envs = [i for i, done in enumerate(dones.tolist()) if done]
        next_obs = new_obs_
        if done_envs:
            # The VecEnv auto-reset put the new episode's first observation there
            next_obs = np.copy(new_obs_)
            for i in done_envs:
                terminal = infos[i].get("terminal_observation")
                if terminal is not None:
                    next_obs[i] = terminal
                    if self._vec_normalize_env is not None:
                        next_obs[i] = self._vec_normalize_env.unnormalize_obs(next_obs[i, :])
        replay_buffer.add(
            self._last_original_obs,  # type: ignore[arg-type]
            next_obs,  # type: ignore[arg-type]
            buffer_action,
            reward_,
            dones,
            infos,
            penalties=current.penalty,  # type: ignore[call-arg]
            next_penalties=following.penalty,
            durations=self._durations,
            demo_actions=demo_actions,
        )
        self._last_obs = new_obs  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = new_obs_

        # s' is the new current state, except where an episode ended: there it is the reset state
        self._restrictions, self._next_restrictions = following, current
        if next_rule_actions is not None:
            self._rule_actions, self._next_rule_actions = next_rule_actions, self._rule_actions
        if done_envs:
            self._read_current_restrictions(done_envs)
        self._n_done = len(done_envs)

    def _on_step(self) -> None:
        """Target sync, the study's cadence and ε schedule; called after each env step."""
        self._n_calls += 1
        n_done = self._n_done
        if self.target_update_episodes is None:
            if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
                self._sync_target()
        elif n_done:
            before, self._n_episodes = self._n_episodes, self._n_episodes + n_done
            if self.target_update_episodes_final is not None:
                if self._n_episodes - self._last_target_sync >= self.target_update_interval_now():
                    self._last_target_sync = self._n_episodes
                    self._sync_target()
            elif (
                self._n_episodes // self.target_update_episodes
                > before // self.target_update_episodes
            ):
                self._sync_target()

        if self.num_timesteps > self.learning_starts:  # training has begun (as in SB3's learn)
            if not self._pretrained:
                # DQfD's pre-training: the buffer holds the warm-up alone, so these steps learn
                # from it before the first learned action
                self._pretrained = True
                self._due_gradient_steps += self.rule_guidance.pretrain_steps
                if self.rule_guidance.keep_demonstrations and not self.replay_buffer.full:
                    self.replay_buffer.kept = self.replay_buffer.pos  # the warm-up stays
            self._training_episodes += n_done
            if self.gradient_step_prob is not None:
                p = self.gradient_step_prob
                # One Bernoulli draw per decision (a scalar draw is much cheaper than binomial)
                due = (
                    self._rng.random() < p
                    if self.n_envs == 1
                    else self._rng.binomial(self.n_envs, p)
                )
                self._due_gradient_steps += int(due)
            self._due_gradient_steps += self.episode_end_gradient_steps * n_done
            # The average starts at the first training call (below), i.e. once updates exist
            if self.average_episodes is not None and n_done and self._n_updates > 0:
                # Each episode end moves the average 1/N of the way, n_done times
                tau = 1.0 - (1.0 - 1.0 / self.average_episodes) ** n_done
                polyak_update(self.q_net.parameters(), self.acting_q_net.parameters(), tau)
                self._refresh_fast_q(only_copies=True)
            if self.drive_exploration and self.exploration_decay is not None and n_done:
                self.exploration_rate = max(
                    self.exploration_final_eps,
                    self.exploration_rate * self.exploration_decay**n_done,
                )
        if self.drive_exploration and self.exploration_decay is None:
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)
        if self.rule_guidance.share > 0:
            share = self.rule_guidance.exploration_share(False, self._training_episodes)
            self.logger.record("rollout/rule_share", share)

    def _sync_target(self) -> None:
        polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
        # Copy running stats, see SB3 GH issue #996
        polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

    # -- learning -------------------------------------------------------------------------------

    def _td_target(self, replay_data: MaskedReplayBufferSamples) -> th.Tensor:
        """
        y = r + γ' · max_a [Q(s', a; θ⁻) − P(s', a)]: DQN's target with the penalty in the max;
        γ' is the sample's discount γ^d, or γ per step when the buffer gives none (as in DQN).
        With ``double_q`` the max becomes Q(s', a*; θ⁻) − P(s', a*), a* = argmax_a [Q(s', a; θ)
        − P(s', a)]; with ``munchausen_tau``, Munchausen's target (see the class).
        """
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad():
            next_q_values = (
                self.q_net_target(replay_data.next_observations) - replay_data.next_penalties
            )
            rewards = replay_data.rewards
            if (
                self.munchausen_tau is not None
                and self._training_episodes >= self.munchausen_start_episodes
            ):
                bonus, next_q_values = self._munchausen_terms(replay_data, next_q_values)
                rewards = rewards + bonus
            elif self.double_q:
                # Double DQN: the online network picks a*, the target network values it; both
                # on Q − P, so a restricted action is never the one bootstrapped from.
                online = self.q_net(replay_data.next_observations) - replay_data.next_penalties
                best = online.argmax(dim=1, keepdim=True)
                next_q_values = th.gather(next_q_values, dim=1, index=best)
            else:
                next_q_values = next_q_values.amax(dim=1, keepdim=True)
            # th.rsub: 1 − dones without Tensor.__rsub__'s Python wrapper (~4 µs)
            not_done = th.rsub(replay_data.dones, 1)
            return rewards + not_done * discounts * next_q_values

    def _munchausen_terms(
        self, replay_data: MaskedReplayBufferSamples, next_q_values: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Munchausen's bonus α·clip(τ log π(a|s), l₀, 0) and soft value Σ_a' π(a'|s') [Q − P −
        τ log π](s', a'), π = softmax((Q(·; θ⁻) − P) / τ): the penalty sends a restricted
        action's weight to 0. The target is then y = r + bonus + γ' · soft value."""
        tau = self.munchausen_tau
        assert tau is not None
        next_log_pi = th.log_softmax(next_q_values / tau, dim=1)
        soft_value = (next_log_pi.exp() * (next_q_values - tau * next_log_pi)).sum(1, keepdim=True)
        q_values = self.q_net_target(replay_data.observations) - replay_data.penalties
        log_pi = th.log_softmax(q_values / tau, dim=1).gather(1, replay_data.actions.long())
        bonus = self.munchausen_alpha * (tau * log_pi).clamp(self.munchausen_clip, 0.0)
        return bonus, soft_value

    def target_update_interval_now(self) -> int:
        """Episodes between target syncs now: ``target_update_episodes``, moving linearly to
        ``target_update_episodes_final`` over ``anneal_episodes`` episodes of training."""
        start = self.target_update_episodes
        if start is None:
            raise ValueError("this model syncs every target_update_interval steps, not episodes")
        final = self.target_update_episodes_final
        if final is None or self.anneal_episodes is None:
            return start
        return round(start + (final - start) * self._budget_done(self.anneal_episodes))

    def _budget_done(self, anneal_episodes: int) -> float:
        """The share of the budget's training episodes that have ended, at most 1: the clock of
        the schedules that run over the budget (learn() runs on an unbounded step budget, so
        SB3's own progress stays at 1)."""
        return min(self._training_episodes / anneal_episodes, 1.0)

    def current_learning_rate(self) -> float:
        """The learning rate of the next update: ``learning_rate_final`` reached linearly after
        ``anneal_episodes`` episodes of training, else SB3's schedule."""
        if self.learning_rate_final is None or self.anneal_episodes is None:
            return float(self.lr_schedule(self._current_progress_remaining))
        left = 1.0 - self._budget_done(self.anneal_episodes)
        start = float(self.lr_schedule(1.0))
        return self.learning_rate_final + (start - self.learning_rate_final) * left

    def _update_learning_rate(
        self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer
    ) -> None:
        rate = self.current_learning_rate()
        self.logger.record("train/learning_rate", rate)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            update_learning_rate(optimizer, rate)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        DQN's ``train`` with the penalty on both sides of the loss. DQN computes its target and
        Q(s, a) inline, with no hook between the networks and the loss, and the penalty enters
        both: max over Q(s', ·; θ⁻) − P(s') in the target, and Q(s, a) − P(s, a) compared with
        it. The discounts come from the samples, as in DQN.
        """
        self._due_gradient_steps = 0
        if gradient_steps <= 0:
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        losses, q_max, gaps, margin_losses = [], [], [], []
        margin_weight = self.rule_guidance.margin_weight(self._training_episodes)
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            target_q_values = self._td_target(replay_data)
            # The penalised Q − P is compared with the target, as in the study
            q_values = self.q_net(replay_data.observations) - replay_data.penalties
            current_q_values = th.gather(q_values, dim=1, index=replay_data.actions.long())
            if self.hysteresis is None:
                loss = th.nn.functional.smooth_l1_loss(current_q_values, target_q_values)
            else:
                per_sample = th.nn.functional.smooth_l1_loss(
                    current_q_values, target_q_values, reduction="none"
                )
                falls = target_q_values < current_q_values.detach()
                loss = (th.where(falls, self.hysteresis, 1.0) * per_sample).mean()
            losses.append(loss.item())  # the TD loss; the margin loss is logged apart
            if margin_weight > 0 and replay_data.demo_actions is not None:
                # On the allowed actions Q − P is Q: the max of J_E runs over those only
                margin_loss = large_margin_loss(
                    q_values,
                    replay_data.demo_actions,
                    replay_data.penalties == 0,
                    self.rule_guidance.margin,
                )
                margin_losses.append(margin_loss.item())
                loss = loss + margin_weight * margin_loss
            q_max.append(q_values.detach().amax(dim=1).mean().item())
            gaps.append(action_gap(q_values.detach(), replay_data.penalties == 0))

            # What optimizer.zero_grad() does (set_to_none), without its profiler scope (~25 µs)
            for param in self._policy_parameters:
                param.grad = None
            loss.backward()
            th.nn.utils.clip_grad_norm_(self._policy_parameters, self.max_grad_norm)
            self.policy.optimizer.step()

        if self.average_episodes is not None and self._n_updates == 0:
            # The first training call holds the pre-training: the average starts from its
            # weights, not from the untrained initial ones
            polyak_update(self.q_net.parameters(), self.acting_q_net.parameters(), 1.0)
        self._n_updates += gradient_steps
        self._refresh_fast_q(only_copies=True)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", _mean(losses))
        self.logger.record("train/q_max_mean", _mean(q_max))
        gaps = [g for g in gaps if g == g]  # NaN: a batch without a choice
        if gaps:
            self.logger.record("train/action_gap", _mean(gaps))
        if margin_losses:
            self.logger.record("train/margin_loss", _mean(margin_losses))
            self.logger.record("train/margin_weight", margin_weight)

    # -- acting ---------------------------------------------------------------------------------

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        ε-greedy action on Q − P (sb3-contrib's signature, so its maskable ``evaluate_policy``
        and ``MaskableEvalCallback`` work). ``action_masks`` (True = allowed) of shape
        (n_actions,) or (n_envs, n_actions); without them, SB3 DQN's behaviour.
        """
        # As SB3's policy.predict: dropout or batch norm act as in evaluation
        self.policy.set_training_mode(False)
        vectorized = self.policy.is_vectorized_observation(observation)
        obs = np.asarray(observation).reshape((-1, *self.observation_space.shape))  # type: ignore[misc]
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        restrictions = ActionRestrictions.from_masks(
            action_masks, obs.shape[0], n_actions, self.penalty
        )
        actions = self._select_actions(
            obs, restrictions, 0.0 if deterministic else self.exploration_rate
        )
        return (actions if vectorized else actions.squeeze(axis=0)), state

    def learn(
        self: SelfMaskedDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MaskedDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMaskedDQN:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


__all__ = [
    "SB3_SCHEDULES",
    "STUDY_DEFAULTS",
    "ActionRestrictions",
    "MaskedDQN",
    "MaskedDQNPolicy",
    "MaskedReplayBuffer",
    "MaskedReplayBufferSamples",
    "SharedEpsilon",
]
