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
Line share (``line_share`` w, 0 by default): each loader's reward becomes
  (1 - w) * its own reward above + w * (the delivery reward * workpieces the line delivered since
  the loader's previous request), so with w = 1 every loader earns the same line output and the
  independent learners play one common-payoff game instead of each scoring its own handling.
  The output counts every loader's deliveries, co-players' too; a loader's final, cut-off step
  (no completion of its own) still earns its share of what the line delivered during it.
Team share (``team_share`` w, 0 by default; excludes the line share): each loader's reward
  becomes (1 - w) * its own reward + w * the own rewards of every loader, its own included, that
  came in since its previous request. With w = 1 the loaders again play one common-payoff game,
  but the payoff is as dense as the own rewards (a load pays every loader at once, not only the
  delivery several hand-overs later). Only the loaders whose rewards this calculator computes
  count: on a shared line, the views, not the co-players.
"""

from __future__ import annotations

from gantry_sb3.config.env import RewardConfig
from gantry_sb3.sim.backend import Completion, Kind, LineBackend, RewardType


class RewardCalculator:
    """Reward of each loader's completed actions on one line (remembers each loader's last kind).

    ``line`` is read for the line share (its delivered count) and is needed when it is on.
    """

    def __init__(
        self,
        config: RewardConfig,
        n_steps: int,
        n_loaders: int,
        line: LineBackend | None = None,
    ) -> None:
        if config.line_share > 0 and line is None:
            raise ValueError("a line share needs the line (its delivered count)")
        self.config = config
        self._line = line
        self._share = config.line_share
        self._finished_at = [0] * n_loaders  # the line's delivered count at each loader's request
        self._team = config.team_share
        self._team_total = 0.0  # every own reward computed this episode
        self._team_at = [0.0] * n_loaders  # that total at each loader's previous request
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
        self._finished_at = [0] * len(self._finished_at)
        self._team_total = 0.0
        self._team_at = [0.0] * len(self._team_at)

    def reward(self, loader: int, completion: Completion | None) -> float:
        """Reward for ``loader``'s step ending now, whose own action reported ``completion``.

        ``completion`` None: the episode ended with the loader's action unfinished (it earns
        nothing of its own). Without a line share, 0 before the first action.
        """
        own = self._own(loader, completion)
        if self._team > 0:
            self._team_total += own
            team = self._team_total - self._team_at[loader]
            self._team_at[loader] = self._team_total
            return (1.0 - self._team) * own + self._team * team
        if self._share == 0:
            return own
        finished = self._line.finished  # type: ignore[union-attr]  (checked in __init__)
        output = self._by_type[RewardType.DELIVER] * (finished - self._finished_at[loader])
        self._finished_at[loader] = finished
        return (1.0 - self._share) * own + self._share * output

    def _own(self, loader: int, completion: Completion | None) -> float:
        if completion is None or completion.action < 0:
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
