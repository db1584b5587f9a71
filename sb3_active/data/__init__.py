"""Minari datasets in and out: loading, env recovery, observation flattening, collection."""

from sb3_active.data.collection import collect, dataset_exists, make_behavior_policy
from sb3_active.data.envs import FixedResetSeed, make_env
from sb3_active.data.errors import DatasetError
from sb3_active.data.loading import flatten_batch, load_dataset
from sb3_active.data.offline_data import OfflineData, fill_replay_buffer
from sb3_active.data.reference import random_policy_value
from sb3_active.data.wrappers import FrameStack1D, wrap_offline_data

__all__ = [
    "DatasetError",
    "FixedResetSeed",
    "FrameStack1D",
    "OfflineData",
    "collect",
    "dataset_exists",
    "fill_replay_buffer",
    "flatten_batch",
    "load_dataset",
    "make_behavior_policy",
    "make_env",
    "random_policy_value",
    "wrap_offline_data",
]
