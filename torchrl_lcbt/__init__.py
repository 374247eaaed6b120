"""torchrl-lcbt: training-time action-manipulation attacks (LCBT and oracle) as TorchRL transforms.

The public names are re-exported here. The sub-packages:

- :mod:`torchrl_lcbt.algorithm`: the LCBT trees, statistics, walks and engines;
- :mod:`torchrl_lcbt.attacks`: the attack transforms, target set, partition, record and updater;
- :mod:`torchrl_lcbt.distributed`: multi-process and Ray collection with one attacker;
- :mod:`torchrl_lcbt.envs`: the paper's environments and settings (the repository's ``envs/``);
- :mod:`torchrl_lcbt.trainers`: ``lcbt-train`` and ``lcbt-reproduce`` (the repository's
  ``trainers/``; they need the ``[train]`` extra).
"""

from torchrl_lcbt.algorithm.lcbt import LCBT
from torchrl_lcbt.attacks.base import ActionAttack
from torchrl_lcbt.attacks.baselines import ConstantAttack, RandomAttack
from torchrl_lcbt.attacks.codebook import CodebookPartition
from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.attacks.oracle import OracleAttack
from torchrl_lcbt.attacks.partition import GridPartition
from torchrl_lcbt.attacks.target import TargetActionSet
from torchrl_lcbt.attacks.updater import LCBTUpdater
from torchrl_lcbt.distributed.learner import AttackLearner, WorkerLostError
from torchrl_lcbt.distributed.shared_state import (
    AttackStateReceiver,
    attach_receiver,
    lcbt_state,
    load_lcbt_state,
    receiver_path,
)
from torchrl_lcbt.distributed.state_sync import LCBTStateScheme
from torchrl_lcbt.distributed.worker_updater import WorkerUpdater
from torchrl_lcbt.metrics import similarity, similarity_and_reward

__all__ = [
    "ActionAttack",
    "AttackLearner",
    "AttackStateReceiver",
    "CodebookPartition",
    "ConstantAttack",
    "GridPartition",
    "LCBT",
    "LCBTAttack",
    "LCBTStateScheme",
    "LCBTUpdater",
    "OracleAttack",
    "RandomAttack",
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
