"""
The best-model anchor of :class:`~gantry_sb3.learning.dqn.MaskedDQN`: a frozen copy of the
Q-network as it was when the run last saved its best validated model, whose greedy actions the
learner is pulled back to by DQfD's large-margin loss (``agent.best_anchor_weight``) while its
validations are below the best.

Why: a rule-guided learner's validated best can beat the rule while its later updates drift
away from it (products-three-loaders: best 158-160/h, unguarded final 134-150/h). Held to its
anchor at every update, a learner stays where its first best put it, the rule's level (measured
there: 151/h at every validation for 550 episodes), so the loss applies only after a
validation below the best, and a validation at or above the best takes the new model as the
anchor and releases it.

The loss is the margin loss of :func:`~gantry_sb3.learning.demonstrations.large_margin_loss`
with the anchor's masked argmax as the demonstrated action, on every sampled transition.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import torch as th

from gantry_sb3.learning.demonstrations import NO_RULE_ACTION


class BestAnchor:
    """A frozen Q-network and the greedy actions it takes."""

    def __init__(self, q_net: th.nn.Module) -> None:
        # A copy, not a view: the learner's own updates must not move the anchor
        self.q_net = copy.deepcopy(q_net).eval()
        for param in self.q_net.parameters():
            param.requires_grad_(False)

    @classmethod
    def from_state(cls, q_net: th.nn.Module, state: Mapping[str, th.Tensor]) -> BestAnchor:
        """An anchor of ``q_net``'s shape holding the weights ``state`` (a saved model's
        ``q_net`` parameters, keys without the ``q_net.`` prefix)."""
        anchor = cls(q_net)
        anchor.q_net.load_state_dict(state)
        return anchor

    def actions(self, observations: th.Tensor, allowed: th.Tensor) -> th.Tensor:
        """The anchor's greedy action among the ``allowed`` ones (bool, (batch, n_actions)),
        shape (batch, 1); ``NO_RULE_ACTION`` (no demonstration) where none is allowed."""
        with th.no_grad():
            q_values = self.q_net(observations).masked_fill(~allowed, -th.inf)
            actions = q_values.argmax(dim=1, keepdim=True)
            return actions.masked_fill_(~allowed.any(dim=1, keepdim=True), NO_RULE_ACTION)


__all__ = ["BestAnchor"]
