"""The study's single-agent reference: one agent decides for every loader.

The state is the full line (:func:`~gantry_sb3.wrappers.observation.global_observation`) plus
the requesting loader's id (one-hot, features ``request=L<i>``); the actions are the global ones
(drive to any station, load, unload, wait); the mask holds the requesting loader's restrictions
and masks the stations outside its work area (all built by
:class:`~gantry_sb3.wrappers.decision.GlobalDecision`). The next state is the next request of *any*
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

With a ``rule`` (:class:`~gantry_sb3.wrappers.decision.RuleAdvisor`), the infos of requests also
carry ``rule_action``: the rule's global action for the requesting loader, within the mask
(see :mod:`~gantry_sb3.wrappers.info_keys`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.episode import Episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.wrappers.decision import (
    REWARD_NAMES,
    GlobalDecision,
    RuleAdvisor,
    throughput_per_hour,
)
from gantry_sb3.wrappers.info_keys import DURATION
from gantry_sb3.wrappers.rewards import RewardCalculator


class GlobalView(gym.Env):
    """One agent for all loaders of a line. See the module docstring."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        line_config: LineConfig,
        env_config: EnvConfig | None = None,
        seed: int | None = None,
        rule: RuleAdvisor | None = None,
    ) -> None:
        super().__init__()
        self.env_config = cfg = env_config if env_config is not None else EnvConfig()
        self.line = line = make_line(line_config, seed)
        self.end_time = cfg.episode_seconds
        self.episode = Episode(line, self.end_time)  # no players: every request is the agent's
        self.rewards = RewardCalculator(cfg.rewards, line.n_steps, line.n_loaders, line)
        self.decision = GlobalDecision(line, cfg)
        self.decision.rule = rule
        self.observation_space = self.decision.space
        self.action_space = spaces.Discrete(self.decision.n_actions)
        self.action_names: list[str] = list(self.decision.action_names)
        self._seeds = np.random.default_rng(seed)
        self._loader = -1  # the requesting loader, -1 at the episode end

    @property
    def n_loaders(self) -> int:
        return self.line.n_loaders

    @property
    def requesting_loader(self) -> int:
        return self._loader

    def describe(self) -> list[str]:
        """Observation feature names, in vector order."""
        return self.decision.describe()

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        self.episode.start(int(self._seeds.integers(2**63)))
        self.rewards.reset()
        self._loader = self.episode.next_decision()
        obs = self.decision.observe(self._loader)
        info = self.decision.mask_info({"sim_time": self.line.time, "loader": self._loader})
        return obs, self.decision.advise(info)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        line = self.line
        if self._loader < 0:
            raise RuntimeError("step() before reset() or after the episode ended")
        t_prev = line.time
        line.apply(self._loader, action)  # checks the id: no float, bool or negative index
        j = self._loader = self.episode.next_decision()
        t = line.time
        info: dict[str, Any] = {
            DURATION: t - t_prev,
            "sim_time": t,
            "loader": j,
            "throughput_per_hour": throughput_per_hour(line),
        }
        if j < 0:  # episode end: see the module docstring for the final reward
            ends = [(k, line.pending_completion(k)) for k in range(line.n_loaders)]
            done = [(k, c) for k, c in ends if c is not None]
            # Every loader's last step: unfinished actions earn only the line's share.
            reward = sum(self.rewards.reward(k, c) for k, c in ends)
            info.update(
                reward_type="+".join(REWARD_NAMES[c.reward_type] for _, c in done) or "NONE",
                valid=all(c.valid for _, c in done),
                loader_duration=0.0,
                episode_stats=line.stats(),
            )
            obs = self.decision.observe(-1)
            return obs, float(reward), False, True, self.decision.mask_info(info)
        c = line.completion[j]
        reward = self.rewards.reward(j, c)
        info.update(
            reward_type=REWARD_NAMES[c.reward_type],
            valid=c.valid,
            loader_duration=c.step_seconds,
        )
        obs = self.decision.observe(j)
        return obs, reward, False, False, self.decision.advise(self.decision.mask_info(info))

    # ------------------------------------------------------------------ masks
    def action_masks(self) -> np.ndarray:
        """Allowed global actions of the requesting loader (MaskablePPO convention)."""
        return self.decision.action_mask()

    def exploration_mask(self) -> np.ndarray:
        return self.decision.exploration_mask()

    def penalty_vector(self) -> np.ndarray:
        """P(s): the penalty for each restricted action, 0 for allowed ones (float32)."""
        return self.decision.penalty_vector()
