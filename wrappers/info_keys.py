"""
The info keys through which an env tells a learner about action restrictions and durations.

The contract between the envs (``AgentView``, ``GlobalView``, the PettingZoo env) and
``gantry_sb3.learning.dqn.MaskedDQN``; every key is optional, and an env without them is a plain
Gymnasium env (MaskedDQN then behaves like SB3's DQN). All of them describe the state the info
comes with: the first state in ``reset`` infos, the state reached in ``step`` infos (for the
last step of an episode, the terminal state, not the next episode's first one).

- ``ACTION_MASK``: bool array of shape (n_actions,), True = allowed. Greedy selection never
  picks a disallowed action. Default: derived from ``PENALTY`` (allowed where it is 0), else
  the env's ``action_masks()``, else all actions allowed.
- ``EXPLORATION_MASK``: bool array of shape (n_actions,), the actions random exploration may
  pick, a subset of the allowed ones. Default (also when it allows none): the action mask.
- ``PENALTY``: float array P(s) of shape (n_actions,), a large finite value for each restricted
  action and 0 for allowed ones; the learner uses Q(s, ·) − P(s). Default: the learner's
  ``penalty`` times ``~ACTION_MASK``.
- ``DURATION``: float, the simulated time the step took, from the agent's request to its next
  one (step infos only); the learner discounts the transition by γ^duration. Default: 1.
- ``RULE_ACTION``: int, the action a hand-written rule (a FIFO or heuristic controller) takes in
  this state, in the env's action ids and allowed by the action mask: a drive the mask bars
  becomes the allowed drive on the way nearest to its target, else wait; -1 where a load or
  unload of the rule is barred. Only envs with a rule attached send it, and only for decision
  states (reset infos, step infos that end at a request; not an episode's end). A learner
  guided by the rule (warm-up, exploration, margin loss) needs it. Default: no rule action.

This module imports nothing, so envs and learners can share it without depending on each other.
"""

from __future__ import annotations

ACTION_MASK = "action_mask"
EXPLORATION_MASK = "exploration_mask"
PENALTY = "penalty"
DURATION = "duration"
RULE_ACTION = "rule_action"

__all__ = ["ACTION_MASK", "DURATION", "EXPLORATION_MASK", "PENALTY", "RULE_ACTION"]
