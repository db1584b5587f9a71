"""Offline-regularised SB3 algorithms that pretrain on an ``OfflineData`` and then
fine-tune online through SB3's ``learn()``.

``ALGORITHMS`` maps lower-case names to classes, ours and the stock SB3 /
sb3-contrib off-policy ones (which ``pretrain`` trains by plain off-policy updates
on the offline data).
"""

from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC, TD3

from sb3_active.offline.awac import AWAC
from sb3_active.offline.buffers import OfflineReplayBuffer, OfflineReplaySamples, shared_offline_tensors
from sb3_active.offline.calql import CalQL
from sb3_active.offline.common import OfflineAlgorithm, pretrain, set_offline_data
from sb3_active.offline.cql import CQL
from sb3_active.offline.iql import IQL
from sb3_active.offline.policies import GaussianSACPolicy, IQLPolicy, OfflineSACPolicy, OfflineTD3Policy
from sb3_active.offline.rebrac import ReBRAC
from sb3_active.offline.td3bc import TD3BC

ALGORITHMS: dict[str, type] = {
    "td3bc": TD3BC,
    "rebrac": ReBRAC,
    "iql": IQL,
    "cql": CQL,
    "calql": CalQL,
    "awac": AWAC,
    "sac": SAC,
    "td3": TD3,
    "tqc": TQC,
    "crossq": CrossQ,
}

__all__ = [
    "ALGORITHMS",
    "AWAC",
    "CQL",
    "IQL",
    "TD3BC",
    "CalQL",
    "GaussianSACPolicy",
    "IQLPolicy",
    "OfflineAlgorithm",
    "OfflineReplayBuffer",
    "OfflineReplaySamples",
    "OfflineSACPolicy",
    "OfflineTD3Policy",
    "ReBRAC",
    "pretrain",
    "set_offline_data",
    "shared_offline_tensors",
]
