"""What an agent sees and may do when a loader requests a decision, and what it is told after.

One place builds it for every env and every model adapter:

* :class:`LoaderDecision`: one loader's decision in its own (local) actions, for the per-agent
  views (:class:`~gantry_sb3.wrappers.agent_view.AgentView`, the PettingZoo env) and for a
  trained per-agent model playing that loader: its restrictions
  (:class:`~gantry_sb3.wrappers.restrictions.ActionRules`), its observation, the penalty P(s);
* :class:`GlobalDecision`: the single agent's decision at any loader's request, in global
  actions, for :class:`~gantry_sb3.wrappers.global_view.GlobalView` and a single-agent model.

Both build the observation, the masks and the info the learner reads, under the keys of
:mod:`gantry_sb3.wrappers.info_keys`. Masks describe the state last observed. With a
:class:`RuleAdvisor` attached (``rule``), the info of each decision also holds the rule's action
(``RULE_ACTION``), for learners guided by a hand-written rule.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from gantry_sb3.config.env import EnvConfig
from gantry_sb3.sim.backend import Completion, Controller, LineBackend, RewardType
from gantry_sb3.sim.controllers import FifoController, HeuristicController
from gantry_sb3.wrappers.info_keys import (
    ACTION_MASK,
    DURATION,
    EXPLORATION_MASK,
    PENALTY,
    RULE_ACTION,
)
from gantry_sb3.wrappers.observation import Observation, global_observation, make_observation
from gantry_sb3.wrappers.restrictions import ActionRules, LocalActions

REWARD_NAMES = [r.name for r in RewardType]  # enum .name is slow on the hot path


def throughput_per_hour(line: LineBackend) -> float:
    """Finished workpieces per hour of the episode so far."""
    t = line.time
    return line.finished * 3600.0 / t if t > 0 else 0.0


# The hand-written rules a learner can be guided by, by the names of ``agent.guide_rule``.
GUIDE_RULES: dict[str, type[FifoController]] = {
    "fifo": FifoController,
    "heuristic": HeuristicController,
}


class RuleAdvisor:
    """A hand-written controller's decisions for the agents' loaders of one line: the rule's advice.

    One advisor serves every view of a line (as one FIFO co-player serves all its loaders), so
    the rule's job reservations coordinate the loaders as in a run where it plays them all. It
    is asked at every decision of an advised loader, whether the agent then follows it or not,
    and resets the controller once per episode: when the line's clock went back, or at the first
    request of a loader it already advised since the last reset.
    """

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self._advised: set[int] = set()  # loaders seen at their first request since the reset
        self._time = 0.0

    @classmethod
    def named(cls, name: str) -> RuleAdvisor:
        """The advisor of a rule of :data:`GUIDE_RULES` (``fifo``, ``heuristic``)."""
        try:
            return cls(GUIDE_RULES[name]())
        except KeyError:
            raise ValueError(f"unknown rule {name!r}; known: {', '.join(GUIDE_RULES)}") from None

    def decide(self, line: LineBackend, loader: int) -> int:
        """The rule's global action for ``loader``, which requests now."""
        t = line.time
        first = line.completion[loader].action < 0  # its first request of an episode
        if t < self._time or not self._advised or (first and loader in self._advised):
            self.controller.reset(line)
            self._advised.clear()
        if first:
            self._advised.add(loader)
        self._time = t
        return self.controller.decide(line, loader)


def drive_on_the_way(target: int, pos: int, allowed: np.ndarray, first: int) -> int:
    """The allowed drive between station ``pos`` and ``target`` (excluded; ``target`` included
    only if allowed) nearest to ``target``, as a station; -1 if none. ``allowed[s - first]``
    says whether the drive to station ``s`` is allowed.

    A rule drives straight to its target and relies on a neighbour in the way giving way once
    it blocks the drive; the mask bars drives behind a neighbour, so within the mask the rule's
    drive goes up to the neighbour (which then gives way, as the rule intends).
    """
    way = 1 if target > pos else -1
    for s in range(target, pos, -way):
        if 0 <= s - first < len(allowed) and allowed[s - first]:
            return s
    return -1


class LoaderDecision:
    """Loader ``loader``'s decision on ``line``: rules, observation and penalty of its agent.

    ``env_config`` must be the one the agent trains (or was trained) with: observation kind,
    restrictions, penalty.
    """

    def __init__(self, line: LineBackend, loader: int, env_config: EnvConfig | None = None) -> None:
        cfg = env_config if env_config is not None else EnvConfig()
        self.line = line
        self.loader = loader
        self.rules = ActionRules(line, loader, cfg.restrictions)
        self.actions: LocalActions = self.rules.actions
        self.observation: Observation = make_observation(cfg.observation, line, loader)
        self.penalty = float(cfg.penalty)
        self.rule: RuleAdvisor | None = None  # see advise()

    def update(self) -> None:
        """Refresh the masks for the line's current state."""
        self.rules.update()

    def observe(self) -> np.ndarray:
        """The observation of the line's current state; refreshes the masks too."""
        self.rules.update()
        return self.observation.build()

    def action_mask(self) -> np.ndarray:
        """Allowed local actions (a copy)."""
        return self.rules.mask.copy()

    def exploration_mask(self) -> np.ndarray:
        """Local actions random exploration may pick (a copy)."""
        return self.rules.explore.copy()

    def penalty_vector(self) -> np.ndarray:
        """P(s): the penalty for each restricted action, 0 for allowed ones (float32, new array)."""
        return self.rules.penalty(self.penalty)

    def mask_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with the masks and the penalty vector added."""
        rules = self.rules
        info[ACTION_MASK] = rules.mask.copy()
        info[EXPLORATION_MASK] = rules.explore.copy()
        info[PENALTY] = rules.penalty(self.penalty)
        return info

    def advise(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with the rule's local action for the current request, within the mask
        (``RULE_ACTION``, see :mod:`~gantry_sb3.wrappers.info_keys`), when a rule is attached.
        Call it once per request, after :meth:`observe`: the rule keeps its reservations from
        one decision to the next."""
        if self.rule is None:
            return info
        acts, mask = self.actions, self.rules.mask
        chosen = self.rule.decide(self.line, self.loader)
        action = acts.to_local(chosen)
        if action < 0 or not mask[action]:
            if chosen < self.line.n_stations:  # a drive
                pos = self.line.loader_pos(self.loader)
                station = drive_on_the_way(chosen, pos, mask[: acts.n_drives], acts.lo)
                action = station - acts.lo if station >= 0 else acts.wait
            else:
                action = -1
        info[RULE_ACTION] = action
        return info

    def request_info(self, duration: float, done: Completion | None) -> dict[str, Any]:
        """The info of a transition that lasted ``duration`` and ends at a request of this loader
        (or at the episode end): what the previous action ``done`` achieved (None: nothing
        completed), the time, the running throughput, the masks."""
        rules = self.rules
        return {
            DURATION: duration,
            "sim_time": self.line.time,
            "reward_type": REWARD_NAMES[done.reward_type] if done is not None else "NONE",
            "valid": done.valid if done is not None else True,
            "throughput_per_hour": throughput_per_hour(self.line),
            ACTION_MASK: rules.mask.copy(),
            EXPLORATION_MASK: rules.explore.copy(),
            PENALTY: rules.penalty(self.penalty),
        }


class GlobalDecision:
    """The single agent's decision at a request of any loader of ``line`` (the study's reference).

    The observation is the full line (:func:`~gantry_sb3.wrappers.observation.global_observation`,
    with its times when ``env_config.observation`` is ``anticipating``) plus the requesting
    loader's id, one-hot (zero when nobody requests: the episode end). The
    actions are the line's global ones; the mask holds the requesting loader's restrictions (its
    :class:`LoaderDecision`'s rules) and bars the stations outside its work area. With nobody
    requesting, only wait is allowed.
    """

    def __init__(self, line: LineBackend, env_config: EnvConfig | None = None) -> None:
        cfg = env_config if env_config is not None else EnvConfig()
        self.line = line
        n = line.n_loaders
        self.loaders = [LoaderDecision(line, i, cfg) for i in range(n)]
        self._to_global = [np.asarray(d.actions.to_global) for d in self.loaders]
        self._state = global_observation(line, anticipating=cfg.observation == "anticipating")
        self._who = np.eye(n + 1, n, dtype=np.float32)  # last row: nobody
        self.size = self._state.size + n
        self.space = spaces.Box(0.0, 1.0, (self.size,), dtype=np.float32)
        acts = line.actions
        self.n_actions = acts.n
        self.action_names: list[str] = [
            *(f"drive {s}" for s in line.station_names),
            "load",
            "unload",
            "wait",
        ]
        self._wait = acts.wait
        self._penalty = np.float32(cfg.penalty)
        self._mask = np.zeros(acts.n, dtype=bool)
        self._explore = np.zeros(acts.n, dtype=bool)
        self._loader = -1  # the requesting loader last observed
        self.rule: RuleAdvisor | None = None  # see advise()

    def describe(self) -> list[str]:
        """Observation feature names, in vector order."""
        return [*self._state.describe(), *(f"request=L{i + 1}" for i in range(self.line.n_loaders))]

    def observe(self, loader: int) -> np.ndarray:
        """The observation at ``loader``'s request (-1: nobody requests); refreshes the masks."""
        m, e = self._mask, self._explore
        self._loader = loader
        m.fill(False)
        e.fill(False)
        if loader >= 0:
            rules = self.loaders[loader].rules
            rules.update()
            idx = self._to_global[loader]
            m[idx] = rules.mask
            e[idx] = rules.explore
        else:
            m[self._wait] = e[self._wait] = True
        return np.concatenate((self._state.build(), self._who[loader]))

    def action_mask(self) -> np.ndarray:
        """Allowed global actions of the requesting loader (a copy)."""
        return self._mask.copy()

    def exploration_mask(self) -> np.ndarray:
        return self._explore.copy()

    def penalty_vector(self) -> np.ndarray:
        """P(s): the penalty for each restricted action, 0 for allowed ones (float32)."""
        return np.logical_not(self._mask) * self._penalty

    def advise(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with the rule's global action for the loader last observed, within the mask
        (``RULE_ACTION``, as :meth:`LoaderDecision.advise`), when a rule is attached and a loader
        requests. Once per request, after :meth:`observe`."""
        if self.rule is None or self._loader < 0:
            return info
        line, mask = self.line, self._mask
        action = self.rule.decide(line, self._loader)
        if not mask[action]:
            if action < line.n_stations:  # a drive
                pos = line.loader_pos(self._loader)
                station = drive_on_the_way(action, pos, mask[: line.n_stations], 0)
                action = station if station >= 0 else self._wait
            else:
                action = -1
        info[RULE_ACTION] = action
        return info

    def mask_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with the masks and the penalty vector added."""
        info[ACTION_MASK] = self._mask.copy()
        info[EXPLORATION_MASK] = self._explore.copy()
        info[PENALTY] = self.penalty_vector()
        return info
