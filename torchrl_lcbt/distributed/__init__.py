"""Multi-process and Ray collection: one attacker's trees shared with many collector workers.

- :class:`AttackLearner` (:mod:`.learner`): the single writer of the trees, fed by the workers;
- :class:`WorkerUpdater` (:mod:`.worker_updater`): rebuilds episodes from many workers' batches;
- :class:`AttackStateReceiver` and the state helpers (:mod:`.shared_state`), and
  :class:`LCBTStateScheme` (:mod:`.state_sync`), TorchRL's weight-sync scheme for the attack state.
"""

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

__all__ = [
    "AttackLearner",
    "AttackStateReceiver",
    "LCBTStateScheme",
    "WorkerLostError",
    "WorkerUpdater",
    "attach_receiver",
    "lcbt_state",
    "load_lcbt_state",
    "receiver_path",
]
