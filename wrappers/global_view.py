"""The study's single-agent reference: one agent decides for every loader.

The state is the full line (:func:`~gantry_sb3.wrappers.observation.global_observation`) plus
the requesting loader's id (one-hot, features ``request=L<i>``); the actions are the global ones
(drive to any station, load, unload, wait); the mask holds the requesting loader's restrictions
and masks the stations outside its work area. The next state is the next request of *any*
loader. The reward reported at a request is the one of the requesting loader's just-completed
action (its previous decision), as in the study.

``info`` as in :class:`~gantry_sb3.wrappers.agent_view.AgentView`, plus ``loader`` (who
requests) and ``loader_duration`` (time since that loader's previous request); ``duration`` is
the time since the agent's previous decision, i.e. the transition's length. At the episode end
(``truncated=True``, with ``episode_stats``) no loader requests: the id part of the observation
is zero and only wait is allowed. Actions completed exactly at the end keep their rewards: the
final transition carries their sum (requests at the end are not served, so there is no step of
length 0 after it); actions still running are cut off and earn nothing.

Actions are global ids: Python or numpy integers, or a 0-d or one-element integer array;
anything else raises ValueError or TypeError.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.line import Line, RewardType
from gantry_sb3.wrappers.restrictions import ActionRules
from gantry_sb3.wrappers.rewards import RewardCalculator

from .observation import global_observation

_REWARD_NAMES = [r.name for r in RewardType]


class GlobalView(gym.Env):
    """One agent for all loaders of a line. See the module docstring."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        line_config: LineConfig,
        env_config: EnvConfig | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self.env_config = cfg = env_config if env_config is not None else EnvConfig()
        self.line = line = Line(line_config, seed)
        self.end_time = cfg.episode_seconds
        self.rewards = RewardCalculator(cfg.rewards, line.n_steps, line.n_loaders)
        self._rules = [ActionRules(line, i, cfg.restrictions) for i in range(line.n_loaders)]
        self._to_global = [np.asarray(r.actions.to_global) for r in self._rules]
        self._obs = global_observation(line)
        n_loaders = line.n_loaders
        self._who = np.eye(n_loaders + 1, n_loaders, dtype=np.float32)  # last row: nobody
        size = self._obs.size + n_loaders
        self.observation_space = spaces.Box(0.0, 1.0, (size,), dtype=np.float32)
        acts = line.actions
        self.action_space = spaces.Discrete(acts.n)
        self.action_names: list[str] = [
            *(f"drive {s}" for s in line.station_names),
            "load",
            "unload",
            "wait",
        ]
        self._wait = acts.wait
        self._penalty = np.float32(cfg.penalty)
        self._seeds = np.random.default_rng(seed)
        self._loader = -1  # the requesting loader, -1 at the episode end
        self._mask = np.zeros(acts.n, dtype=bool)
        self._explore = np.zeros(acts.n, dtype=bool)

    @property
    def n_loaders(self) -> int:
        return self.line.n_loaders

    @property
    def requesting_loader(self) -> int:
        return self._loader

    def describe(self) -> list[str]:
        """Observation feature names, in vector order."""
        return [*self._obs.describe(), *(f"request=L{i + 1}" for i in range(self.line.n_loaders))]

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        self.line.reset(int(self._seeds.integers(2**63)))
        self.rewards.reset()
        self._loader = self.line.next_request(self.end_time)
        obs = self._observe()
        return obs, self._mask_info({"sim_time": self.line.time, "loader": self._loader})

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        line = self.line
        if self._loader < 0:
            raise RuntimeError("step() before reset() or after the episode ended")
        t_prev = line.time
        line.apply(self._loader, action)  # checks the id: no float, bool or negative index
        j = self._loader = line.next_request(self.end_time)
        t = line.time
        info: dict[str, Any] = {
            "duration": t - t_prev,
            "sim_time": t,
            "loader": j,
            "throughput_per_hour": line.finished * 3600.0 / t if t > 0 else 0.0,
        }
        if j < 0:  # episode end: see the module docstring for the final reward
            done = [
                (k, c)
                for k in range(line.n_loaders)
                if (c := line.pending_completion(k)) is not None
            ]
            reward = sum(self.rewards.reward(k, c) for k, c in done)
            info.update(
                reward_type="+".join(_REWARD_NAMES[c.reward_type] for _, c in done) or "NONE",
                valid=all(c.valid for _, c in done),
                loader_duration=0.0,
                episode_stats=line.stats(),
            )
            return self._observe(), float(reward), False, True, self._mask_info(info)
        c = line.completion[j]
        reward = self.rewards.reward(j, c)
        info.update(
            reward_type=_REWARD_NAMES[c.reward_type],
            valid=c.valid,
            loader_duration=c.step_seconds,
        )
        return self._observe(), reward, False, False, self._mask_info(info)

    # ------------------------------------------------------------------ masks
    def action_masks(self) -> np.ndarray:
        """Allowed global actions of the requesting loader (MaskablePPO convention)."""
        return self._mask.copy()

    def exploration_mask(self) -> np.ndarray:
        return self._explore.copy()

    def penalty_vector(self) -> np.ndarray:
        """P(s): the penalty for each restricted action, 0 for allowed ones (float32)."""
        return np.logical_not(self._mask) * self._penalty

    # ------------------------------------------------------------------ internals
    def _observe(self) -> np.ndarray:
        j = self._loader
        m, e = self._mask, self._explore
        m.fill(False)
        e.fill(False)
        if j >= 0:
            rules = self._rules[j]
            rules.update()
            idx = self._to_global[j]
            m[idx] = rules.mask
            e[idx] = rules.explore
        else:
            m[self._wait] = e[self._wait] = True
        return np.concatenate((self._obs.build(), self._who[j]))

    def _mask_info(self, info: dict[str, Any]) -> dict[str, Any]:
        info["action_mask"] = self._mask.copy()
        info["exploration_mask"] = self._explore.copy()
        info["penalty"] = self.penalty_vector()
        return info
