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

_POLL = 0.5  # seconds between two looks at a worker's process while waiting for its ack


class LCBTStateScheme(MultiProcessWeightSyncScheme):
    """Sends the attack state (a TensorDict) to every worker's :class:`AttackStateReceiver`.

    Register it in the collector's ``weight_sync_schemes`` under the receiver's path and push with
    ``collector.update_policy_weights_(state, model_id=path)`` where ``state`` is
    ``TensorDict({"__extra_state__": lcbt_state(lcbt)})``; :class:`~torchrl_lcbt.AttackLearner`
    does both. ``send`` blocks until every worker has acknowledged the state (staged for its next
    decision), so with a synchronous collector every decision of the next batch uses it.

    Waiting for an acknowledgement is waiting on an event, not on a clock: ``send`` returns when the
    worker acknowledges and raises as soon as the worker's process is found dead, however slow a
    loaded machine makes the worker (its start included).

    Args:
        timeout: seconds after which a worker that is alive but has not acknowledged is declared
            stuck. Default ``None``: wait while the worker's process lives (60 s where the
            collector does not expose its processes).
    """

    def __init__(self, timeout: float | None = None) -> None:
        super().__init__(strategy="tensordict", sync=True)
        self.timeout = None if timeout is None else float(timeout)
        self._processes = None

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
        # The collector's worker processes (started before the first send), to tell a slow worker
        # from a dead one while waiting.
        self._processes = getattr(context, "procs", None)
        for transport in self._iterate_transports():
            transport.timeout = self.timeout

    def __getstate__(self):
        state = super().__getstate__()
        state["_processes"] = None  # the sender's process handles stay in the sender
        return state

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
        processes = self._processes
        if timeout is None and processes is None:
            timeout = 60.0  # no process to watch: a clock is the only way to see a dead worker
        if worker_ids is None:
            targets = list(self._ack_queues)
        else:
            targets = [worker_ids] if isinstance(worker_ids, int) else list(worker_ids)
        for worker in targets:
            process = (
                processes[worker] if processes is not None and worker < len(processes) else None
            )
            waited = 0.0
            while True:
                # Short waits on the acknowledgement, each followed by a look at the worker's
                # process: the answer is the ack, or the worker's death, whichever comes first.
                step = _POLL if timeout is None else min(_POLL, max(timeout - waited, 0.0))
                try:
                    self._ack_queues[worker].get(timeout=step)
                    break
                except queue.Empty:
                    waited += step
                if process is not None and not process.is_alive():
                    raise TimeoutError(
                        f"collection worker {worker} exited (code {process.exitcode}) before "
                        "acknowledging the attack state: it is dead"
                    ) from None
                if timeout is not None and waited >= timeout:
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
