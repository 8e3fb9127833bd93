"""gantry-sb3: cooperative multi-agent RL for gantry loaders, on Stable-Baselines3."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["MaskedDQN", "__version__"]

if TYPE_CHECKING:
    from gantry_sb3.learning.dqn import MaskedDQN


def __getattr__(name: str) -> Any:
    # Lazy, so that `import gantry_sb3.sim` (and the simulate command) never loads torch or SB3.
    if name == "MaskedDQN":
        from gantry_sb3.learning.dqn import MaskedDQN

        return MaskedDQN
    raise AttributeError(f"module 'gantry_sb3' has no attribute {name!r}")
