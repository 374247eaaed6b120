"""torchrl-lcbt: training-time action-manipulation attacks (LCBT and oracle) as TorchRL transforms."""

from torchrl_lcbt.attack_base import ActionAttack
from torchrl_lcbt.lcbt import LCBT
from torchrl_lcbt.lcbt_attack import LCBTAttack
from torchrl_lcbt.metrics import similarity, similarity_and_reward
from torchrl_lcbt.oracle_attack import OracleAttack
from torchrl_lcbt.partition import GridPartition
from torchrl_lcbt.target import TargetActionSet
from torchrl_lcbt.updater import LCBTUpdater

__all__ = [
    "ActionAttack",
    "GridPartition",
    "LCBT",
    "LCBTAttack",
    "LCBTUpdater",
    "OracleAttack",
    "TargetActionSet",
    "similarity",
    "similarity_and_reward",
]

__version__ = "0.1.0"
