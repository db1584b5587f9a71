"""sb3-active: offline-to-online RL with active policy selection for stable-baselines3."""
__version__ = "0.1.0"
