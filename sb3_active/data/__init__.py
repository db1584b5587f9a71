"""Minari datasets in and out: loading, env recovery, observation flattening, collection."""

from sb3_active.data.envs import FixedResetSeed, make_env
from sb3_active.data.errors import DatasetError
from sb3_active.data.offline_data import OfflineData, fill_replay_buffer

__all__ = ["DatasetError", "FixedResetSeed", "OfflineData", "fill_replay_buffer", "make_env"]
