"""PettingZoo AEC environment over the line: every loader is an agent, turns follow requests.

Optional: this module needs the ``pettingzoo`` extra (``gantry_sb3.wrappers`` does not import it).

* ``agent_selection`` is the requesting loader (``loader_<i>``, 0-based); the line runs on
  from one request to the next, whichever loader it belongs to.
* Observations are dicts: ``observation`` (the agent's local or global vector, as in
  :class:`~gantry_sb3.wrappers.agent_view.AgentView`) and ``action_mask`` (int8, allowed local
  actions), the PettingZoo convention for masked actions.
* The reward of a loader's action arrives at its next request; ``_cumulative_rewards`` carries
  it until the agent acts. ``infos[agent]`` (built by
  :class:`~gantry_sb3.wrappers.decision.LoaderDecision`, as for the per-agent view) holds
  ``duration`` (time between the agent's two requests, 0 at reset), ``sim_time``,
  ``reward_type``, ``valid``, ``throughput_per_hour``, ``action_mask``, ``exploration_mask``,
  ``penalty``; at the episode end also ``episode_stats``. With a ``rule`` (``fifo`` or
  ``heuristic``), the infos of requests also carry ``rule_action``: that rule's local action
  for the agent now, within the mask, one rule for all loaders (as when it plays them all), for
  learners guided by it (as ``agent.guide_rule`` guides the toolkit's own).
* The episode ends for all agents together at the end time (``truncated``); the actions still
  running earn nothing, the ones completed exactly at the end keep their rewards (requests at
  the end time are not served).
* Actions are local ids: Python or numpy integers, or a 0-d or one-element integer array;
  anything else raises ValueError or TypeError.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    from pettingzoo import AECEnv
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise ImportError(
        "gantry_sb3.wrappers.pettingzoo_env needs PettingZoo: pip install 'gantry-sb3[pettingzoo]'"
    ) from exc
from gymnasium import spaces

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.config.line import LineConfig
from gantry_sb3.sim.backend import Completion, index_of
from gantry_sb3.sim.episode import Episode
from gantry_sb3.sim.factory import make_line
from gantry_sb3.wrappers.advice import RuleAdvisor
from gantry_sb3.wrappers.decision import LoaderDecision
from gantry_sb3.wrappers.rewards import RewardCalculator


class GantryAECEnv(AECEnv):
    """All loaders of one line as PettingZoo AEC agents. See the module docstring."""

    metadata = {"name": "gantry_line_v0", "render_modes": [], "is_parallelizable": False}  # noqa: RUF012

    def __init__(
        self,
        line_config: LineConfig,
        env_config: EnvConfig | None = None,
        seed: int | None = None,
        rule: str | None = None,
    ) -> None:
        super().__init__()
        self.env_config = cfg = env_config if env_config is not None else EnvConfig()
        self.line = line = make_line(line_config, seed)
        self.end_time = cfg.episode_seconds
        self.episode = Episode(line, self.end_time)  # no players: every loader is an agent
        self.reward_calculator = RewardCalculator(cfg.rewards, line.n_steps, line.n_loaders, line)
        n = line.n_loaders
        self.possible_agents = [f"loader_{i}" for i in range(n)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # Per loader: its rules, observation and penalty, and the infos built from them.
        self.decisions = [LoaderDecision(line, i, cfg) for i in range(n)]
        if rule is not None:
            advisor = RuleAdvisor.shared(line, rule)  # the hints' own, when the rule is hinted
            for decision in self.decisions:
                decision.rule = advisor
        self._observation_spaces = {
            a: spaces.Dict(
                {
                    "observation": self.decisions[i].observation.space,
                    "action_mask": spaces.Box(0, 1, (self.decisions[i].actions.n,), dtype=np.int8),
                }
            )
            for a, i in self._index.items()
        }
        self._action_spaces = {
            a: spaces.Discrete(self.decisions[i].actions.n) for a, i in self._index.items()
        }
        self.action_names = {
            a: list(self.decisions[i].actions.names) for a, i in self._index.items()
        }
        self._seeds = np.random.default_rng(seed)
        self._t_request = [0.0] * n
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    # ------------------------------------------------------------------ AEC API
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        line = self.line
        self.episode.start(int(self._seeds.integers(2**63)))
        self.reward_calculator.reset()
        self.agents = list(self.possible_agents)
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = {a: {} for a in self.agents}
        self._t_request = [0.0] * line.n_loaders
        j = self.episode.next_decision()
        self.agent_selection = self.possible_agents[j]
        self.infos[self.agent_selection] = self._request_info(j, 0.0, None)

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        decision = self.decisions[self._index[agent]]
        obs = decision.observe()
        # PettingZoo's convention for masked actions: the mask inside the observation, as int8.
        return {"observation": obs, "action_mask": decision.rules.mask.astype(np.int8)}

    def step(self, action: int | None) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        i = self._index[agent]
        line = self.line
        actions = self.decisions[i].actions
        local = index_of(action, actions.n, "action")  # before anything changes
        self._cumulative_rewards[agent] = 0.0
        self.rewards = dict.fromkeys(self.agents, 0.0)
        line.apply(i, actions.to_global[local])
        j = self.episode.next_decision()
        if j < 0:
            # Episode end for everyone; the running actions are unfinished and earn nothing,
            # the ones completed exactly at the end keep their rewards.
            t = line.time
            stats = line.stats()
            for a, k in self._index.items():
                self.truncations[a] = True
                done = line.pending_completion(k)
                # An unfinished action earns only the line's share (0 without one).
                self.rewards[a] = self.reward_calculator.reward(k, done)
                self.infos[a] = self._request_info(k, t - self._t_request[k], done, end=True)
                self.infos[a]["episode_stats"] = stats
            self.agent_selection = self.agents[0]
        else:
            c = line.completion[j]
            name = self.possible_agents[j]
            self.rewards[name] = self.reward_calculator.reward(j, c)
            self.infos[name] = self._request_info(j, c.step_seconds, c)
            self.agent_selection = name
        self._accumulate_rewards()

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ internals
    def _request_info(
        self, i: int, duration: float, done: Completion | None, end: bool = False
    ) -> dict[str, Any]:
        self._t_request[i] = self.line.time
        decision = self.decisions[i]
        decision.update()
        info = decision.request_info(duration, done)
        return info if end else decision.advise(info)  # the end is no request: no advice
