"""torchrl-lcbt: training-time action-manipulation attacks (LCBT and oracle) as TorchRL transforms."""

from torchrl_lcbt.attack_base import ActionAttack
from torchrl_lcbt.lcbt import LCBT
from torchrl_lcbt.lcbt_attack import LCBTAttack
from torchrl_lcbt.learner import AttackLearner, WorkerLostError
from torchrl_lcbt.metrics import similarity, similarity_and_reward
from torchrl_lcbt.oracle_attack import OracleAttack
from torchrl_lcbt.partition import GridPartition
from torchrl_lcbt.shared_state import (
    AttackStateReceiver,
    attach_receiver,
    lcbt_state,
    load_lcbt_state,
    receiver_path,
)
from torchrl_lcbt.state_sync import LCBTStateScheme
from torchrl_lcbt.target import TargetActionSet
from torchrl_lcbt.updater import LCBTUpdater
from torchrl_lcbt.worker_updater import WorkerUpdater

__all__ = [
    "ActionAttack",
    "AttackLearner",
    "AttackStateReceiver",
    "GridPartition",
    "LCBT",
    "LCBTAttack",
    "LCBTStateScheme",
    "LCBTUpdater",
    "OracleAttack",
    "TargetActionSet",
    "WorkerLostError",
    "WorkerUpdater",
    "attach_receiver",
    "lcbt_state",
    "load_lcbt_state",
    "receiver_path",
    "similarity",
    "similarity_and_reward",
]

__version__ = "0.1.0"
