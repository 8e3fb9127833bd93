"""
Rule-guided learning for :class:`~gantry_sb3.learning.dqn.MaskedDQN`: start from what a
hand-written rule (FIFO, the heuristic) already knows.

The env sends the rule's action for each decision state (info key ``RULE_ACTION``, see
:mod:`gantry_sb3.wrappers.info_keys`); three additions use it, each switchable:

1. Warm-up from the rule: during ``learning_starts`` the agent takes the rule's action instead
   of a uniform random one (where the mask allows it; elsewhere a uniform masked random one).
2. The rule in exploration: an ε-step takes the rule's action with probability ``rule_share``
   (multiplied by ``rule_share_decay`` at each episode end once training has begun), else a
   uniform masked random one. Greedy steps are untouched.
3. A large-margin loss on the rule's transitions (DQfD, Hester et al. 2018):
   J_E = max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), with l = ``margin`` for a ≠ a_E and 0 for
   a = a_E, the max only over the actions allowed in s. It is 0 exactly when Q(s, a_E) leads
   every other allowed action by at least the margin. Its weight falls linearly from
   ``margin_loss_weight`` to ``margin_loss_final`` over ``margin_anneal_episodes`` episodes
   once training has begun.
4. Pre-training (DQfD's): ``pretrain_steps`` gradient steps on the warm-up's transitions
   alone, when training begins, before the first learned action; with
   ``keep_demonstrations`` the warm-up's transitions stay in the replay buffer for the whole
   run (DQfD keeps its demonstration data), so the margin loss keeps anchoring Q on them.

A transition is a *demonstration* when the rule chose its action (1. or 2.), not when a greedy
or random action merely coincides with the rule's; the replay buffer keeps the demonstrated
action (−1 for the others) as a field beside the penalties.

This module holds the pieces that do not need the model: the action choice, the schedules and
the loss.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch as th

NO_RULE_ACTION = -1  # the rule has no allowed action in that state, or no rule was asked


class ExplorationMasks(Protocol):
    """What the action choice needs of :class:`~gantry_sb3.learning.dqn.ActionRestrictions`."""

    allowed: np.ndarray

    def random_action(self, i: int, rng: np.random.Generator) -> int: ...


@dataclass(frozen=True)
class RuleGuidance:
    """The rule-guided options of one model (all off: the study's DQN)."""

    warmup: bool = False  # the warm-up takes the rule's actions
    share: float = 0.0  # share of ε-steps that take the rule's action
    share_decay: float = 1.0  # per episode once training has begun
    margin_loss_weight: float = 0.0
    margin: float = 0.8
    margin_anneal_episodes: int = 200
    margin_loss_final: float = 0.0
    pretrain_steps: int = 0
    keep_demonstrations: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"rule_share must be in [0, 1], got {self.share}")
        if not 0.0 < self.share_decay <= 1.0:
            raise ValueError(f"rule_share_decay must be in (0, 1], got {self.share_decay}")
        if self.margin_loss_weight < 0 or self.margin < 0:
            raise ValueError("margin_loss_weight and margin must be >= 0")
        if self.margin_anneal_episodes < 1:
            raise ValueError("margin_anneal_episodes must be >= 1")
        if not 0 <= self.margin_loss_final <= self.margin_loss_weight:
            raise ValueError("margin_loss_final must be in [0, margin_loss_weight]")
        if self.pretrain_steps < 0:
            raise ValueError("pretrain_steps must be >= 0")

    @property
    def active(self) -> bool:
        """Whether any addition is on (then the env must send the rule's actions)."""
        return self.warmup or self.share > 0 or self.margin_loss_weight > 0

    def exploration_share(self, warmup: bool, training_episodes: int) -> float:
        """Probability that an ε-step takes the rule's action: 1 in a rule warm-up, else the
        decayed ``share`` after ``training_episodes`` episodes of training."""
        if warmup and self.warmup:
            return 1.0
        if self.share == 0.0:
            return 0.0
        return self.share * self.share_decay**training_episodes

    def margin_weight(self, training_episodes: int) -> float:
        """The margin loss's weight after ``training_episodes`` episodes of training
        (``margin_loss_final`` from ``margin_anneal_episodes`` on)."""
        left = 1.0 - training_episodes / self.margin_anneal_episodes
        final = self.margin_loss_final
        return final + (self.margin_loss_weight - final) * left if left > 0 else final


def rule_guided_actions(
    rng: np.random.Generator,
    eps: float,
    rule_share: float,
    rule_actions: np.ndarray,
    masks: ExplorationMasks,
    greedy: Callable[[], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """
    ε-greedy whose ε-steps take the rule's action with probability ``rule_share`` (where the
    rule has one the mask allows), else a uniform random one among the exploration mask.

    :param rule_actions: the rule's action per env, ``NO_RULE_ACTION`` where it has none
    :param greedy: the greedy actions of all envs (called only if some env acts greedily)
    :return: the actions and, per env, whether the rule chose it (a demonstration)
    """
    n = rule_actions.shape[0]
    if n == 1:
        # One env, the per-decision case: scalar draws (the array path costs ~15 µs a decision)
        if eps > 0 and rng.random() < eps:
            rule = int(rule_actions[0])
            if (
                rule >= 0
                and masks.allowed[0, rule]
                and (rule_share >= 1 or rng.random() < rule_share)
            ):
                return np.array([rule]), np.ones(1, dtype=bool)
            return np.array([masks.random_action(0, rng)]), np.zeros(1, dtype=bool)
        return greedy(), np.zeros(1, dtype=bool)
    explore = rng.random(n) < eps if eps > 0 else np.zeros(n, dtype=bool)
    rule = rule_actions.clip(min=0)
    by_rule = explore & (rule_actions >= 0) & masks.allowed[np.arange(n), rule]
    if rule_share < 1.0:
        by_rule &= rng.random(n) < rule_share
    actions = greedy() if not explore.all() else np.empty(n, dtype=np.int64)
    actions[by_rule] = rule_actions[by_rule]
    for i in np.flatnonzero(explore & ~by_rule):
        actions[i] = masks.random_action(int(i), rng)
    return actions, by_rule


def large_margin_loss(
    q_values: th.Tensor, demo_actions: th.Tensor, allowed: th.Tensor, margin: float
) -> th.Tensor:
    """
    DQfD's supervised loss, averaged over the batch (0 for rows that are no demonstration, so
    the loss fades as demonstrations leave the buffer; on a batch of demonstrations only it is
    their mean J_E).

    :param q_values: Q(s, ·), shape (batch, n_actions)
    :param demo_actions: the demonstrated action a_E, shape (batch, 1); ``NO_RULE_ACTION`` for
        rows that are no demonstration
    :param allowed: bool, shape (batch, n_actions): the actions allowed in s (the max runs over
        these only; a_E must be one of them)
    :param margin: l(a_E, a) for a ≠ a_E
    """
    is_demo = demo_actions.squeeze(1) >= 0
    a_e = demo_actions.clamp(min=0)
    margins = th.full_like(q_values, margin).scatter_(1, a_e, 0.0)
    best = (q_values + margins).masked_fill(~allowed, -th.inf).amax(dim=1)
    j_e = best - q_values.gather(1, a_e).squeeze(1)
    # where, not a product: a non-demonstration row's a_E placeholder may be masked (then j_e
    # is -inf there, and -inf * 0 is NaN)
    return th.where(is_demo, j_e, th.zeros_like(j_e)).mean()


__all__ = [
    "NO_RULE_ACTION",
    "RuleGuidance",
    "large_margin_loss",
    "rule_guided_actions",
]
