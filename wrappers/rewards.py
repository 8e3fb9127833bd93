"""Reward functions: numbers for what a loader's completed action achieved.

The simulator reports *what* an action achieved (:class:`~gantry_sb3.sim.backend.RewardType` in the
action's :class:`~gantry_sb3.sim.backend.Completion`); this module turns that into a reward.

Functions (``RewardConfig.function``):
  ``default``    deliver 5, correct unload into a machine 2, correct load 1, waiting while
                 blocking a neighbour -3, anything else 0 (invalid actions: ``invalid``, 0).
  ``graduated``  an unload at work step k (1-based) gives k, a delivery gives steps + 1; load and
                 blocking wait as in ``default``. Rewards grow along the line, so finishing
                 workpieces pays more than starting new ones.
Drive penalty (``drive_penalty``), added on top:
  ``consecutive`` ``drive_penalty_value`` when this action and the loader's previous one are both
                 drives (a detour the agent could have driven in one go);
  ``every``      ``drive_penalty_value`` for every drive;
  ``none``       no penalty.
"""

from __future__ import annotations

from gantry_sb3.config.env import RewardConfig
from gantry_sb3.sim.backend import Completion, Kind, RewardType


class RewardCalculator:
    """Reward of each loader's completed actions on one line (remembers each loader's last kind)."""

    def __init__(self, config: RewardConfig, n_steps: int, n_loaders: int) -> None:
        self.config = config
        by_type = [config.other] * len(RewardType)
        by_type[RewardType.LOAD] = config.load
        by_type[RewardType.UNLOAD] = config.unload
        by_type[RewardType.DELIVER] = config.deliver
        by_type[RewardType.WAIT_BLOCKING] = config.blocking_wait
        by_type[RewardType.INVALID] = config.invalid
        if config.function == "graduated":
            by_type[RewardType.DELIVER] = float(n_steps + 1)
        self._by_type = by_type
        self._graduated = config.function == "graduated"
        self._penalty = config.drive_penalty
        self._penalty_value = config.drive_penalty_value
        self._last_kind = [Kind.IDLE] * n_loaders

    def reset(self) -> None:
        """A new episode: no loader has a previous action."""
        self._last_kind = [Kind.IDLE] * len(self._last_kind)

    def reward(self, loader: int, completion: Completion) -> float:
        """Reward for ``loader``'s action reported in ``completion`` (0 before the first action)."""
        if completion.action < 0:
            return 0.0
        rtype = completion.reward_type
        if self._graduated and rtype == RewardType.UNLOAD:
            r = float(completion.step + 1)
        else:
            r = self._by_type[rtype]
        kind = completion.kind
        if kind == Kind.DRIVE and (
            self._penalty == "every"
            or (self._penalty == "consecutive" and self._last_kind[loader] == Kind.DRIVE)
        ):
            r += self._penalty_value
        self._last_kind[loader] = kind
        return r
