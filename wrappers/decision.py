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
from gantry_sb3.sim.backend import Completion, LineBackend, RewardType
from gantry_sb3.wrappers.advice import (
    HintedObservation,
    RuleAdvisor,
    advised_global_action,
    advised_local_action,
)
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
        self.observation: Observation | HintedObservation = make_observation(
            cfg.observation, line, loader
        )
        # The rules' advice as features (see gantry_sb3.wrappers.advice)
        self._hints = [RuleAdvisor.shared(line, name) for name in cfg.rule_hint]
        if self._hints:
            self.observation = HintedObservation(
                self.observation,
                list(cfg.rule_hint),
                self.actions.names,
                lambda: self._refresh_and_advise(self._hints),
            )
        self.penalty = float(cfg.penalty)
        self.rule: RuleAdvisor | None = None  # see advise()

    def _refresh_and_advise(self, advisors: list[RuleAdvisor]) -> list[int]:
        # The masks are refreshed here, also when a player builds the observation without
        # asking for them. A hinted rule's action is always allowed: the restrictions may bar
        # a move the rule makes (a drive behind a neighbour, which then gives way), and
        # following the advice must be able to do what the rule does.
        rules = self.rules
        rules.update()
        to_local = self.actions.to_local
        advised = []
        for advisor in advisors:
            action = to_local(advisor.decide(self.line, self.loader))
            if action >= 0:
                rules.mask[action] = rules.explore[action] = True
            advised.append(action)
        return advised

    def _advised(self, advisor: RuleAdvisor) -> int:
        """The local action ``advisor`` gives this loader now, within the current mask."""
        chosen = advisor.decide(self.line, self.loader)
        return advised_local_action(
            chosen, self.line, self.loader, self.actions.to_local, self.rules.mask
        )

    def update(self) -> None:
        """Refresh the masks for the line's current state (with hints, the advised actions
        allowed, as in the observation)."""
        if self._hints:
            self._refresh_and_advise(self._hints)
        else:
            self.rules.update()

    def observe(self) -> np.ndarray:
        """The observation of the line's current state; refreshes the masks too."""
        if not isinstance(self.observation, HintedObservation):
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
        info[RULE_ACTION] = self._advised(self.rule)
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
        # The rules' advice as features (see gantry_sb3.wrappers.advice), for the requester
        self._hints = [RuleAdvisor.shared(line, name) for name in cfg.rule_hint]
        self._hint = np.zeros(len(self._hints) * self.n_actions, dtype=np.float32)
        self._hint_names = [f"{r} advises {a}" for r in cfg.rule_hint for a in self.action_names]
        self.size += self._hint.size
        self.space = spaces.Box(0.0, 1.0, (self.size,), dtype=np.float32)

    def _advised(self, advisor: RuleAdvisor) -> int:
        """The global action ``advisor`` gives the requesting loader, within the mask."""
        chosen = advisor.decide(self.line, self._loader)
        return advised_global_action(chosen, self.line, self._loader, self._mask)

    def describe(self) -> list[str]:
        """Observation feature names, in vector order."""
        who = [f"request=L{i + 1}" for i in range(self.line.n_loaders)]
        return [*self._state.describe(), *who, *self._hint_names]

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
        if not self._hints:
            return np.concatenate((self._state.build(), self._who[loader]))
        hint = self._hint
        hint.fill(0.0)
        if loader >= 0:  # the advised actions are allowed, as in LoaderDecision
            for k, advisor in enumerate(self._hints):
                action = advisor.decide(self.line, loader)
                m[action] = e[action] = True
                hint[k * self.n_actions + action] = 1.0
        return np.concatenate((self._state.build(), self._who[loader], hint))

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
        info[RULE_ACTION] = self._advised(self.rule)
        return info

    def mask_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with the masks and the penalty vector added."""
        info[ACTION_MASK] = self._mask.copy()
        info[EXPLORATION_MASK] = self._explore.copy()
        info[PENALTY] = self.penalty_vector()
        return info
