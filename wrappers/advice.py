"""A hand-written rule's advice at a loader's request, for learners that start from what it knows.

* :class:`RuleAdvisor`: a FIFO or heuristic controller asked at every request of the loaders of
  one line, whether the agent then follows it or not.
* :func:`advised_local_action` / :func:`advised_global_action`: the rule's choice within the
  loader's mask (a drive the mask bars becomes the allowed drive on the way, else wait; a
  barred load or unload is no advice, -1).
* :class:`HintedObservation`: an observation followed by one one-hot block per rule, the
  advised action (``env.rule_hint``). The agent sees what the rule would do, so following the
  rule is one feature away and learning decides where to deviate; the rules' reservations
  (FIFO's jobs) are state the study's observation cannot show.

Hint advisors are shared by every decision over the same line (:meth:`RuleAdvisor.shared`), so
the rule coordinates the loaders as in a run where it plays them all, in training views and in
evaluation's per-loader players alike.
"""

from __future__ import annotations

from collections.abc import Callable
from weakref import WeakKeyDictionary

import numpy as np
from gymnasium import spaces

from gantry_sb3.sim.backend import Controller, LineBackend
from gantry_sb3.sim.controllers import FifoController, HeuristicController
from gantry_sb3.wrappers.observation import Observation

# The hand-written rules a learner can be guided by, by the names of ``agent.guide_rule``.
GUIDE_RULES: dict[str, type[FifoController]] = {
    "fifo": FifoController,
    "heuristic": HeuristicController,
}

NO_ADVICE = -1

_SHARED: WeakKeyDictionary[LineBackend, dict[str, RuleAdvisor]] = WeakKeyDictionary()


class RuleAdvisor:
    """A hand-written controller's decisions for the agents' loaders of one line: the rule's advice.

    One advisor serves every view of a line (as one FIFO co-player serves all its loaders), so
    the rule's job reservations coordinate the loaders as in a run where it plays them all. It
    is asked at every decision of an advised loader, whether the agent then follows it or not,
    and resets the controller once per episode: when the line's clock went back, or at the first
    request of a loader it already advised since the last reset. Asked again for the same
    request, it repeats its answer (the rule reserves a job once).
    """

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self._advised: set[int] = set()  # loaders seen at their first request since the reset
        self._time = 0.0
        self._last: tuple[int, int] | None = None  # (loader, action) of the last request asked

    @classmethod
    def named(cls, name: str) -> RuleAdvisor:
        """The advisor of a rule of :data:`GUIDE_RULES` (``fifo``, ``heuristic``)."""
        try:
            return cls(GUIDE_RULES[name]())
        except KeyError:
            raise ValueError(f"unknown rule {name!r}; known: {', '.join(GUIDE_RULES)}") from None

    @classmethod
    def shared(cls, line: LineBackend, name: str) -> RuleAdvisor:
        """The one advisor of rule ``name`` for every hinted decision over ``line``."""
        by_name = _SHARED.setdefault(line, {})
        if name not in by_name:
            by_name[name] = cls.named(name)
        return by_name[name]

    def decide(self, line: LineBackend, loader: int) -> int:
        """The rule's global action for ``loader``, which requests now."""
        t = line.time
        first = line.completion[loader].action < 0  # its first request of an episode
        if t < self._time or not self._advised or (first and loader in self._advised):
            self.controller.reset(line)
            self._advised.clear()
        elif t == self._time and self._last is not None and self._last[0] == loader:
            return self._last[1]
        if first:
            self._advised.add(loader)
        self._time = t
        action = self.controller.decide(line, loader)
        self._last = (loader, action)
        return action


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


def advised_local_action(
    chosen: int, line: LineBackend, loader: int, to_local: Callable[[int], int], mask: np.ndarray
) -> int:
    """The rule's global action ``chosen`` as an allowed local action of ``loader`` (``mask``
    over its local actions: drives of its area first, then load, unload, wait); -1 if none."""
    action = to_local(chosen)
    if action >= 0 and mask[action]:
        return action
    if chosen < line.n_stations:  # a drive
        lo = line.areas[loader][0]
        n_drives = len(mask) - 3
        station = drive_on_the_way(chosen, line.loader_pos(loader), mask[:n_drives], lo)
        return station - lo if station >= 0 else n_drives + 2  # else wait
    return NO_ADVICE


def advised_global_action(chosen: int, line: LineBackend, loader: int, mask: np.ndarray) -> int:
    """As :func:`advised_local_action`, in global action ids (``mask`` over the line's actions)."""
    if mask[chosen]:
        return chosen
    n = line.n_stations
    if chosen < n:
        station = drive_on_the_way(chosen, line.loader_pos(loader), mask[:n], 0)
        return station if station >= 0 else line.actions.wait
    return NO_ADVICE


class HintedObservation:
    """``base`` followed by, per rule, the one-hot of the action it advises (all 0: no advice).

    :param advise: the advised action ids of the current request, one per rule, in the order of
        ``rules`` (called once per :meth:`build`, after the masks were refreshed)
    """

    def __init__(
        self,
        base: Observation,
        rules: list[str],
        action_names: list[str],
        advise: Callable[[], list[int]],
    ) -> None:
        self.base = base
        self.rules = list(rules)
        self._n_actions = len(action_names)
        self._names = [
            *base.describe(),
            *(f"{rule} advises {a}" for rule in self.rules for a in action_names),
        ]
        self._advise = advise
        self.size = len(self._names)
        self.space = spaces.Box(0.0, 1.0, (self.size,), dtype=np.float32)
        self._hint = np.zeros(self.size - base.size, dtype=np.float32)

    def describe(self) -> list[str]:
        """Feature names, in vector order."""
        return list(self._names)

    def build(self) -> np.ndarray:
        """The observation of the line's current state with the advice (a fresh array)."""
        hint = self._hint
        hint.fill(0.0)
        for k, action in enumerate(self._advise()):
            if action >= 0:
                hint[k * self._n_actions + action] = 1.0
        return np.concatenate((self.base.build(), hint))  # a copy of both


__all__ = [
    "GUIDE_RULES",
    "NO_ADVICE",
    "HintedObservation",
    "RuleAdvisor",
    "advised_global_action",
    "advised_local_action",
    "drive_on_the_way",
]
