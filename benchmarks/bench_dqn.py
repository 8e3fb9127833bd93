"""
Decisions per second of MaskedDQN vs plain SB3 DQN, same network, same masked env.

The headline pair runs at equal gradient steps: both learners do one gradient step per 20
decisions (``train_freq=20, gradient_steps=1``; MaskedDQN with ``**SB3_SCHEDULES``, so it also
syncs its target every 1000 steps and keeps ε fixed like SB3's DQN), and the benchmark checks
that their gradient-step counts are equal. The other rows show MaskedDQN's study cadence (one
step with probability 5% per decision plus one per episode end, target sync every 10 episodes),
which does about as many gradient steps but not exactly as many (their counts are printed), and
what fused Adam (MaskedDQN's default optimizer setting) gives SB3's DQN. ε is fixed at 0.05, so
nearly all decisions take the greedy path. Times are CPU time of the process (the machine is
shared): the minimum and the median over interleaved repeats. Also times single predictions.

    python benchmarks/bench_dqn.py [--steps 10000] [--repeats 5] [--threads 1]

``make_env()`` is the env factory: the real per-agent view by default (``--env synthetic``).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import VecEnv

from gantry_sb3.learning.dqn import SB3_SCHEDULES, ActionRestrictions, MaskedDQN

N_ACTIONS = 8
OBS_DIM = 24
NET_ARCH = [32, 32, 32]


class SyntheticMaskedEnv(gym.Env):
    """
    Cheap stand-in for a per-agent view: a fixed table of random states with action masks,
    penalties and durations, deterministic transitions, 100-step episodes. Any action is
    accepted (plain DQN ignores the masks); restricted ones cost a reward of -1.
    """

    observation_space = spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
    action_space = spaces.Discrete(N_ACTIONS)

    def __init__(self, n_states: int = 512, episode_length: int = 100, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self._obs = rng.uniform(-1, 1, (n_states, OBS_DIM)).astype(np.float32)
        self._masks = rng.random((n_states, N_ACTIONS)) < 0.5
        self._masks[np.arange(n_states), rng.integers(N_ACTIONS, size=n_states)] = True
        self._penalties = np.where(self._masks, 0.0, 100.0).astype(np.float32)
        self._durations = rng.uniform(1.0, 30.0, (n_states, N_ACTIONS))
        self._next = rng.integers(n_states, size=(n_states, N_ACTIONS))
        self._rewards = rng.uniform(0.0, 1.0, (n_states, N_ACTIONS))
        self._episode_length = episode_length
        self._state = 0
        self._t = 0

    def _info(self, duration: float | None = None) -> dict[str, Any]:
        info: dict[str, Any] = {
            "action_mask": self._masks[self._state],
            "penalty": self._penalties[self._state],
        }
        if duration is not None:
            info["duration"] = duration
        return info

    def action_masks(self) -> np.ndarray:
        return self._masks[self._state]

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._state = int(self.np_random.integers(len(self._obs)))
        self._t = 0
        return self._obs[self._state], self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        s, a = self._state, int(action)
        reward = self._rewards[s, a] if self._masks[s, a] else -1.0
        self._state = int(self._next[s, a])
        self._t += 1
        return (
            self._obs[self._state],
            float(reward),
            False,
            self._t >= self._episode_length,
            self._info(self._durations[s, a]),
        )


ENV_KIND = "agent-view"
VEC = "view"


def make_env() -> gym.Env | VecEnv:
    """The benchmark's env: loader 1's AgentView of the restricted 3x2 line (FIFO co-player),
    or the synthetic masked env (``--env synthetic``), which isolates the learner's cost."""
    if ENV_KIND == "synthetic":
        return SyntheticMaskedEnv()
    from gantry_sb3.config.files import load_line_config
    from gantry_sb3.wrappers import AgentView, SharedLine

    view = AgentView(SharedLine(load_line_config("exp2-restricted"), seed=0), 0)
    if VEC == "view":  # what the trainers use; both learners get the same VecEnv
        from gantry_sb3.learning.vec_env import ViewVecEnv

        return ViewVecEnv([lambda: view])
    return view


COMMON: dict[str, Any] = {
    "learning_rate": 1e-4,
    "buffer_size": 100_000,
    "learning_starts": 1_000,
    "batch_size": 64,
    "gamma": 0.99,
    "policy_kwargs": {"net_arch": NET_ARCH},
    "device": "cpu",
    "seed": 0,
}


# SB3 DQN's cadence: one gradient step per 20 decisions, target sync every 1000 steps, fixed ε
SB3_CADENCE: dict[str, Any] = {
    "train_freq": 20,
    "gradient_steps": 1,
    "target_update_interval": 1_000,
    "exploration_initial_eps": 0.05,
    "exploration_final_eps": 0.05,
}


def make_plain_dqn(**kwargs: Any) -> DQN:
    return DQN("MlpPolicy", make_env(), **{**COMMON, **SB3_CADENCE, **kwargs})


def make_masked_dqn(**kwargs: Any) -> MaskedDQN:
    # Study cadence (the defaults); ε fixed at 0.05 (decay factor 1)
    return MaskedDQN(
        "MlpPolicy",
        make_env(),
        exploration_initial_eps=0.05,
        exploration_decay=1.0,
        **{**COMMON, **kwargs},
    )


def make_masked_dqn_sb3_cadence(**kwargs: Any) -> MaskedDQN:
    # Exactly SB3 DQN's cadence and schedules: the same number of gradient steps
    return MaskedDQN(
        "MlpPolicy", make_env(), **{**COMMON, **SB3_SCHEDULES, **SB3_CADENCE, **kwargs}
    )


def time_call(fn: Callable[[], Any], n: int = 5_000) -> float:
    """Mean µs of CPU time per call."""
    for _ in range(200):
        fn()
    start = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - start) / n * 1e6


def time_predictions() -> None:
    plain, masked = make_plain_dqn(), make_masked_dqn()
    env = make_env()
    obs, info = (env.envs[0] if isinstance(env, VecEnv) else env).reset(seed=0)
    mask = info["action_mask"]
    obs_t = th.as_tensor(obs[None])

    def torch_forward() -> int:
        with th.no_grad():
            return int(masked.q_net(obs_t).argmax())

    restrictions = ActionRestrictions.from_masks(mask, 1, N_ACTIONS, masked.penalty)
    rows = [
        (
            "SB3 DQN.predict(obs, deterministic=True)",
            lambda: plain.predict(obs, deterministic=True),
        ),
        (
            "MaskedDQN.predict(obs, deterministic=True, action_masks=mask)",
            lambda: masked.predict(obs, deterministic=True, action_masks=mask),
        ),
        (
            "MaskedDQN per-decision path (_select_actions, greedy)",
            lambda: masked._select_actions(obs[None], restrictions, 0.0),
        ),
        ("  of which numpy forward pass", lambda: masked._q_values(obs[None])),
        ("torch forward + argmax under no_grad (for comparison)", torch_forward),
    ]
    print(f"\n{'single decision, 1 observation':<62} {'µs/call':>8}")
    for name, fn in rows:
        print(f"{name:<62} {time_call(fn):>8.1f}")


SB3_BASELINE = "SB3 DQN, train_freq=20"
MASKED_EQUAL = "MaskedDQN, train_freq=20"


def time_learning(steps: int, repeats: int) -> None:
    fused = {"net_arch": NET_ARCH, "optimizer_kwargs": {"fused": True}}
    models: dict[str, DQN] = {
        SB3_BASELINE: make_plain_dqn(),
        MASKED_EQUAL: make_masked_dqn_sb3_cadence(),
        "SB3 DQN, train_freq=20, fused Adam": make_plain_dqn(policy_kwargs=fused),
        "MaskedDQN, study cadence (defaults)": make_masked_dqn(),
        "MaskedDQN, study cadence, default Adam": make_masked_dqn(
            policy_kwargs={"net_arch": NET_ARCH, "optimizer_kwargs": {}}
        ),
        "MaskedDQN, study cadence, no episode-end": make_masked_dqn(episode_end_gradient_steps=0),
    }
    seconds: dict[str, list[float]] = {name: [] for name in models}
    updates: dict[str, list[int]] = {name: [] for name in models}
    for model in models.values():
        model.learn(2 * COMMON["learning_starts"])  # past learning_starts, caches warm
    # Interleaved repeats: other load on the machine hits all variants alike
    for _ in range(repeats):
        for name, model in models.items():
            before = model._n_updates
            start = time.process_time()
            model.learn(steps, reset_num_timesteps=False)
            seconds[name].append(time.process_time() - start)
            updates[name].append(model._n_updates - before)
    if updates[MASKED_EQUAL] != updates[SB3_BASELINE]:
        raise SystemExit(
            f"error: gradient steps differ: {updates[MASKED_EQUAL]} vs {updates[SB3_BASELINE]}"
        )

    def rate(name: str, pick: Callable[[list[float]], float]) -> float:
        return steps / pick(seconds[name])

    def median(values: list[float]) -> float:
        return float(np.median(values))

    print(
        f"\nlearn(), {steps} decisions x {repeats} repeats, CPU time"
        f"\n{'':<42} {'decisions/s':>17} {'vs SB3':>13} {'grad steps':>11}"
        f"\n{'':<42} {'best':>8} {'median':>8} {'best':>6} {'median':>6} {'per repeat':>11}"
    )
    for name in models:
        best, med = rate(name, min), rate(name, median)
        print(
            f"{name:<42} {best:>8.0f} {med:>8.0f} {best / rate(SB3_BASELINE, min):>5.2f}x"
            f" {med / rate(SB3_BASELINE, median):>5.2f}x {median(updates[name]):>11.0f}"
        )
    print(f"(equal gradient steps: {MASKED_EQUAL!r} and {SB3_BASELINE!r}, checked)")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--steps", type=int, default=10_000, help="timed decisions per algorithm and repeat"
    )
    parser.add_argument(
        "--repeats", type=int, default=5, help="interleaved repeats (best and median reported)"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (0: torch default)"
    )
    parser.add_argument("--env", choices=["agent-view", "synthetic"], default="agent-view")
    parser.add_argument(
        "--vec", choices=["view", "dummy"], default="view", help="ViewVecEnv or SB3's DummyVecEnv"
    )
    args = parser.parse_args()
    global ENV_KIND, VEC
    ENV_KIND, VEC = args.env, args.vec
    print(f"env: {ENV_KIND}, vec env: {VEC if ENV_KIND == 'agent-view' else 'dummy'}")
    if args.threads > 0:
        th.set_num_threads(args.threads)
    print(f"torch {th.__version__}, {th.get_num_threads()} thread(s)")
    print("load average (1, 5, 15 min): {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    time_predictions()
    time_learning(args.steps, args.repeats)
    print("load average (1, 5, 15 min): {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
