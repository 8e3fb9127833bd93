"""
A guard on learned control: follow the guide rule's advice unless the learned Q-values prefer
another action by more than a threshold, the threshold chosen on validation episodes.

Safe policy improvement over a baseline (in the spirit of SPIBB, Laroche et al. 2019): a learned
greedy policy may find a better cycle than the rule (exp2's 168/h against 166), or lose to it
by stalling loaders on lines it learned badly. The guard keeps the rule's action wherever the
learned lead Q(s, a*) − Q(s, a_rule) is at most ``threshold``, so it runs from the learned
policy (threshold 0: deviate wherever the learned action leads) to the rule (threshold inf). The
rule's action is read from the observation's advice block (``env.rule_hint``), so a guarded
model decides from its observation alone, in ``predict``, evaluation and ``serve`` alike.

The threshold is chosen by :mod:`gantry_sb3.learning.guard_calibration`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RuleGuard:
    """The guard of one model: where its observation's advice block starts, and the threshold.

    :param offset: index of the guide rule's first advice feature (``"<rule> advises ..."``)
    :param threshold: the lead (in Q units) the learned action needs over the advised one
    """

    offset: int
    threshold: float = float("inf")
    # Counted at every guarded choice where the rule advises; the leads of deviations are kept
    # only while calibrating (a list), so a deployed guard stores no history.
    advised: int = 0
    deviations: int = 0
    leads: list[float] | None = field(default=None, repr=False)

    def choose(self, obs: np.ndarray, scores: np.ndarray, greedy: np.ndarray) -> np.ndarray:
        """The guarded actions, given the allowed actions' scores (−inf elsewhere) and their
        argmax ``greedy``, one row per observation."""
        n = scores.shape[1]
        advice = obs[:, self.offset : self.offset + n]
        advised = advice.argmax(axis=1)
        rows = np.arange(scores.shape[0])
        advised_score = scores[rows, advised]
        # No advice (an all-zero block) or a barred one: the learned action
        has = (advice[rows, advised] > 0.5) & np.isfinite(advised_score)
        lead = scores[rows, greedy] - advised_score
        deviate = has & (lead > self.threshold)
        self.advised += int(has.sum())
        self.deviations += int(deviate.sum())
        if self.leads is not None:
            self.leads.extend(lead[has & (greedy != advised)].tolist())
        return np.where(has & ~deviate, advised, greedy)


__all__ = ["RuleGuard"]
