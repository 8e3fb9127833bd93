"""The module path that zips saved before the ``learning/`` layout name for MaskedDQN.

SB3 pickles a model's policy class by module and name, so those zips look for
``gantry_sb3.dqn.MaskedDQNPolicy`` when they are loaded. New code imports
:mod:`gantry_sb3.learning.dqn`.
"""

from gantry_sb3.learning.dqn import MaskedDQN, MaskedDQNPolicy, MaskedReplayBuffer

__all__ = ["MaskedDQN", "MaskedDQNPolicy", "MaskedReplayBuffer"]
