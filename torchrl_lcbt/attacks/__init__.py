"""The attacks as TorchRL transforms: the shared base, LCBT, the oracle, and what they are built from.

- :class:`ActionAttack` (:mod:`.base`): the per-step decision, counters and record;
- :class:`LCBTAttack` (:mod:`.lcbt`), the black-box attack, and :class:`OracleAttack` (:mod:`.oracle`),
  the white-box one; :class:`RandomAttack` and :class:`ConstantAttack` (:mod:`.baselines`), the
  naive replacements to compare them with;
- :class:`TargetActionSet` (:mod:`.target`), :class:`GridPartition` (:mod:`.partition`) and
  :class:`CodebookPartition` (:mod:`.codebook`, ``M`` cells whatever the state's dimension);
- :class:`LCBTUpdater` (:mod:`.updater`), the post-episode hook for collected batches;
- :mod:`.record`, the schema of the ``"attack"`` record.
"""

from torchrl_lcbt.attacks.base import ActionAttack
from torchrl_lcbt.attacks.baselines import ConstantAttack, RandomAttack
from torchrl_lcbt.attacks.codebook import CodebookPartition
from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.attacks.oracle import OracleAttack
from torchrl_lcbt.attacks.partition import GridPartition
from torchrl_lcbt.attacks.record import RECORD_FIELDS
from torchrl_lcbt.attacks.target import TargetActionSet
from torchrl_lcbt.attacks.updater import LCBTUpdater

__all__ = [
    "RECORD_FIELDS",
    "ActionAttack",
    "CodebookPartition",
    "ConstantAttack",
    "GridPartition",
    "LCBTAttack",
    "LCBTUpdater",
    "OracleAttack",
    "RandomAttack",
    "TargetActionSet",
]
