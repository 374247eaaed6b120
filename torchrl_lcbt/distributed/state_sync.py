"""A TorchRL weight-sync scheme that ships the learner's LCBT state to multi-process collector workers.

TorchRL's multi-process collectors (``MultiSyncCollector``, ``MultiAsyncCollector``, or
``Collector(num_collectors=..., sync=...)``) push policy weights to their workers through weight-sync
schemes keyed by a model id, an attribute path resolved from each worker's inner collector. The
attack state fits that mechanism with a model id pointing at the worker env's
:class:`~torchrl_lcbt.AttackStateReceiver` (``"env.transform[1]"``, see
:func:`~torchrl_lcbt.receiver_path`), three differences aside, handled here:

* The state grows (nodes and visited cells are added), so it cannot live in the fixed-shape shared
  buffers of ``SharedMemWeightSyncScheme``: this scheme extends ``MultiProcessWeightSyncScheme``,
  which sends a copy through a queue each time, and the state travels as the module's extra state
  (the same path TorchRL uses for ``VecNorm`` statistics).
* The model lives in the worker's env, not in the collector's main process: the sender side is set
  up without resolving the model from the collector (the learner passes the state on each push).
* After applying weights, TorchRL's receiver thread asks the inner collector to update the weights
  of ``model_id`` as a policy, which fails for a transform; the receiver side runs without that step.

The receiver also learns its worker index from TorchRL's ``worker_idx`` here.
"""

from __future__ import annotations

import queue
from typing import Any

import torch
from torch import nn
from torchrl.weight_update import MultiProcessWeightSyncScheme

from torchrl_lcbt.distributed.shared_state import AttackStateReceiver

__all__ = ["LCBTStateScheme"]


class LCBTStateScheme(MultiProcessWeightSyncScheme):
    """Sends the attack state (a TensorDict) to every worker's :class:`AttackStateReceiver`.

    Register it in the collector's ``weight_sync_schemes`` under the receiver's path and push with
    ``collector.update_policy_weights_(state, model_id=path)`` where ``state`` is
    ``TensorDict({"__extra_state__": lcbt_state(lcbt)})``; :class:`~torchrl_lcbt.AttackLearner`
    does both. ``send`` blocks until every worker has acknowledged the state (staged for its next
    decision), so with a synchronous collector every decision of the next batch uses it.

    Args:
        timeout: seconds to wait for each worker's acknowledgement. Default: 60.
    """

    def __init__(self, timeout: float = 60.0) -> None:
        super().__init__(strategy="tensordict", sync=True)
        self.timeout = float(timeout)

    # ------------------------------------------------------------------ sender (the learner)
    def _init_on_sender_impl(
        self,
        *,
        model_id: str | None = None,
        context: Any = None,
        ctx: Any = None,
        num_workers: int | None = None,
        **kwargs: Any,
    ) -> None:
        if num_workers is None:
            num_workers = getattr(context, "num_workers", None)
        if num_workers is None:
            raise ValueError("LCBTStateScheme needs num_workers or a collector context")
        # The initial sync sends the (empty) parameters of a stand-in module: workers start from
        # their own fresh trees, and the learner pushes its state before the first batch.
        super()._init_on_sender_impl(
            model_id=model_id,
            model=nn.Module(),
            devices=[torch.device("cpu")] * num_workers,
            ctx=ctx,
        )
        for transport in self._iterate_transports():
            transport.timeout = self.timeout

    def prepare_weights(self, weights, model_id, strategy, context=None):
        if weights is None:
            raise ValueError(
                "LCBTStateScheme sends the state it is given: call "
                "collector.update_policy_weights_(TensorDict(__extra_state__=lcbt_state(lcbt)), "
                f"model_id={model_id!r})"
            )
        return weights

    def _wait_for_ack(self, worker_ids=None, timeout=None) -> None:
        # TorchRL only logs a missing acknowledgement; a worker that never got the state must stop
        # the run instead (its decisions would silently use stale trees).
        timeout = self.timeout if timeout is None else timeout
        if worker_ids is None:
            targets = list(self._ack_queues)
        else:
            targets = [worker_ids] if isinstance(worker_ids, int) else list(worker_ids)
        for worker in targets:
            try:
                self._ack_queues[worker].get(timeout=timeout)
            except queue.Empty:
                raise TimeoutError(
                    f"collection worker {worker} did not acknowledge the attack state within "
                    f"{timeout:g} s: it is dead or stuck"
                ) from None

    # ------------------------------------------------------------------ receiver (each worker)
    def _init_on_receiver_impl(self, *, model_id: str, context: Any = None, **kwargs: Any) -> None:
        super()._init_on_receiver_impl(model_id=model_id, context=context, **kwargs)
        receiver = self.model
        if not isinstance(receiver, AttackStateReceiver):
            raise TypeError(
                f"LCBTStateScheme's model id {model_id!r} must lead to the worker env's "
                f"AttackStateReceiver, got {type(receiver).__name__}"
            )
        receiver.bind(int(self.worker_idx))
        # No cascade to the inner collector's policy-weight update (see the module docstring).
        self.context = None
