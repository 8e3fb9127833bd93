"""gantry-sb3: cooperative multi-agent RL for gantry loaders, on Stable-Baselines3."""

__version__ = "0.1.0"
