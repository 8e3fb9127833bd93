"""One loader's Gymnasium view of a shared line: the per-agent MDP of the method.

``reset()`` returns loader i's first request; ``step(a)`` applies local action ``a`` to loader
i and advances the shared line until loader i requests again. Machines finishing, arrivals and
the other loaders' actions reach the agent only as a change of state between two of its own
requests: every transition (s_t, a_t, r, s_t+1) ends with a_t fully executed, and none ends at
another loader's request. The reward is that of a_t (from the simulator's reward type, through
the line's :class:`~gantry_sb3.wrappers.rewards.RewardCalculator`); ``info["duration"]`` is the simulated
time the transition took (for SMDP discounting).

Episodes last ``EnvConfig.episode_minutes`` of simulated time and end with ``truncated=True``
(never ``terminated``: the line runs on, the task is continuing). The final transition lasts
from the last request to the end: an action still running then is cut off and earns 0; one
that completed exactly at the end keeps its reward (the episode ends on that request, with no
step of length 0 after it).

Actions are local ids ``0 .. action_space.n - 1``: Python or numpy integers, or a 0-d or
one-element integer array (as SB3 passes them); anything else raises ValueError or TypeError.

``info`` keys (step; :mod:`~gantry_sb3.wrappers.info_keys` names the ones a learner reads,
:class:`~gantry_sb3.wrappers.decision.LoaderDecision` builds them): ``duration``, ``sim_time``,
``reward_type`` (RewardType name), ``valid`` (the simulator did what the action says),
``throughput_per_hour`` (running), ``action_mask``, ``exploration_mask``, ``penalty`` (float32
P(s)) for the returned state; at the episode end also ``episode_stats``
(:class:`~gantry_sb3.sim.backend.LineStats`; not when the line was closed).
``reset`` info has ``sim_time`` and the three mask entries. With a ``rule``
(:class:`~gantry_sb3.wrappers.decision.RuleAdvisor`, one shared by the views of the line), the
infos of requests (reset, and steps that end at one) also carry ``rule_action``: the rule's
local action there, within the mask (see :mod:`~gantry_sb3.wrappers.info_keys`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gantry_sb3.sim.backend import Completion, index_of
from gantry_sb3.wrappers.decision import LoaderDecision, RuleAdvisor
from gantry_sb3.wrappers.shared import SharedLine


class AgentView(gym.Env):
    """Loader ``loader``'s view of ``shared``. See the module docstring."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(self, shared: SharedLine, loader: int, rule: RuleAdvisor | None = None) -> None:
        super().__init__()
        shared.register(loader, at_end=self._episode_ended)
        self.shared = shared
        self.loader = loader
        line = shared.line
        self._line = line
        self.decision = decision = LoaderDecision(line, loader, shared.env_config)
        decision.rule = rule
        self.rules = decision.rules
        self.actions = decision.actions
        self.action_names: list[str] = list(self.actions.names)
        self.observation_space = decision.observation.space
        self.action_space = spaces.Discrete(self.actions.n)
        self._n_actions = self.actions.n
        self._to_global = self.actions.to_global
        self._rewards = shared.rewards
        self._t_request = 0.0
        self._in_episode = False
        self._end_pending = False  # reset returned without a turn (closed, or no request)
        # What the line had this view build at the episode end (_episode_ended): the final
        # step's return, or reset's if the episode ended before the loader's first request
        self._ended: tuple[Any, ...] | None = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._ended = None
        self._in_episode = self.shared.reset_turn(self.loader, seed)
        self._end_pending = not self._in_episode
        ended, self._ended = self._ended, None
        if ended is not None:
            return ended  # type: ignore[return-value]  (the episode ended before its first turn)
        return self._first_request()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        n = self._n_actions
        if type(action) is not int or not 0 <= action < n:  # cheap check first: the hot path
            action = index_of(action, n, "action")
        shared = self.shared
        if not self._in_episode:
            shared.raise_if_aborted()
            if self._end_pending or shared.stopped:  # return promptly, truncated
                self._end_pending = False
                return self.decision.observe(), 0.0, False, True, self._end_info()
            raise RuntimeError("step() before reset() or after the episode ended")
        i = self.loader
        line = self._line
        decision = self.decision
        if shared.step_turn(i, self._to_global[action]):
            c = line.completion[i]
            reward = self._rewards.reward(i, c)
            self._t_request = line.time
            obs = decision.observe()
            info = decision.advise(decision.request_info(c.step_seconds, c))
            return obs, reward, False, False, info
        self._in_episode = False
        ended, self._ended = self._ended, None
        if ended is not None:
            return ended  # type: ignore[return-value]  (built by the line at the end)
        return self._final_step()  # a stop, or another view's reset that cut the episode short

    @property
    def n_loaders(self) -> int:
        return self._line.n_loaders

    def close(self) -> None:
        """The agent is done: its loader goes to a co-player (FIFO), the other views go on.

        Call it from the thread that steps this view (at its turn or after an episode end).
        """
        self.shared.release(self.loader)
        self._in_episode = self._end_pending = False
        super().close()

    # ------------------------------------------------------------------ masks
    def action_masks(self) -> np.ndarray:
        """Allowed local actions in the current state (sb3-contrib MaskablePPO convention)."""
        return self.decision.action_mask()

    def exploration_mask(self) -> np.ndarray:
        """Actions random exploration may pick (may be stricter than :meth:`action_masks`)."""
        return self.decision.exploration_mask()

    def penalty_vector(self) -> np.ndarray:
        """P(s): the penalty for each restricted action, 0 for allowed ones (float32)."""
        return self.decision.penalty_vector()

    # ------------------------------------------------------------------ internals
    def _first_request(self) -> tuple[np.ndarray, dict[str, Any]]:
        """reset's return: the observation at the loader's first request (or at the end)."""
        line = self._line
        self._t_request = line.time
        decision = self.decision
        obs = decision.observe()
        info = decision.mask_info({"sim_time": line.time})
        return obs, decision.advise(info) if self._in_episode else info

    def _final_step(self) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """step's return at the episode end (or a stop). An action that completed exactly at
        the end keeps its reward; one still running is unfinished and earns nothing of its own
        (a line share still counts what the line delivered during the step)."""
        i = self.loader
        if self.shared.stopped:
            done, reward = None, 0.0
        else:
            done = self._line.pending_completion(i)
            reward = self._rewards.reward(i, done)
        return self.decision.observe(), reward, False, True, self._end_info(done)

    def _episode_ended(self) -> None:
        """The line's episode ended: build this view's final transition now (the line calls
        it for every view in loader order, see :meth:`SharedLine.register`)."""
        self._ended = self._final_step() if self._in_episode else self._first_request()

    def _end_info(self, done: Completion | None = None) -> dict[str, Any]:
        line = self._line
        info = self.decision.request_info(line.time - self._t_request, done)
        if not self.shared.stopped:
            # A real end (not a stop). The line is reset right after (auto-reset): its episode
            # statistics go now.
            info["episode_stats"] = line.stats()
        return info

    def describe(self) -> list[str]:
        """Observation feature names, in vector order."""
        return self.decision.observation.describe()
