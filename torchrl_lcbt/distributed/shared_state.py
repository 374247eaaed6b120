"""The LCBT attack state as data, and the transform through which collection workers receive it.

With many collection workers there is one attacker: the learner's :class:`~torchrl_lcbt.LCBT` is the
only copy that is ever written (its updater applies the finished episodes of every worker). Each
worker's :class:`~torchrl_lcbt.LCBTAttack` (built with ``update="external"``) only decides; its trees
are a read-only copy, replaced whenever the learner pushes a new state. That state is plain data: the
flat dict of tensors of :meth:`LCBT.state_dict` (trees, per-cell counts ``T`` and means ``Q_hat``, the
episode count ``k``) as a :class:`~tensordict.TensorDict`, the form in which TorchRL ships policy
weights to its workers.

The statistics are never merged from several writers: LCBT's expansion rule reads ``k`` and the node
count at the moment of each update, so the tree depends on the order in which episodes are applied
and per-worker trees could not be summed into docs/algorithm.md's tree. The episodes are what merges exactly:
the learner applies every finished episode once, in one order (see ``docs/multiprocess.md``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_lcbt.algorithm.lcbt import LCBT
from torchrl_lcbt.algorithm.state_checks import check_lcbt_state
from torchrl_lcbt.attacks.lcbt import LCBTAttack
from torchrl_lcbt.attacks.record import join

__all__ = [
    "AttackStateReceiver",
    "attach_receiver",
    "lcbt_state",
    "load_lcbt_state",
    "receiver_path",
]

# Keys every LCBT state_dict holds: how a pushed state is told apart from a checkpoint's extra state.
_STATE_KEYS = ("episodes", "shape", "tree_sizes", "stats_sizes")


def lcbt_state(lcbt: LCBT, *, include_generator: bool = False) -> TensorDict:
    """The trees and statistics of ``lcbt`` as a TensorDict of batch size ``[]`` (a copy).

    Args:
        lcbt: the trees and statistics.
        include_generator: also ship the state of ``lcbt.generator`` (for
            ``representative="uniform"``). Default ``False``: each worker keeps its own random stream.

    Examples:
        >>> from torchrl_lcbt import LCBT
        >>> state = lcbt_state(LCBT([-1.0], [1.0], horizon=2, num_cells=4, cell_diameter=0.5))
        >>> state["tree_sizes"].tolist(), int(state["episodes"])
        ([3, 3], 0)
        >>> copy = LCBT([-1.0], [1.0], horizon=2, num_cells=4, cell_diameter=0.5)
        >>> load_lcbt_state(copy, state)
        >>> copy.num_nodes
        6
    """
    if not isinstance(lcbt, LCBT):
        raise TypeError(f"lcbt must be an LCBT, got {type(lcbt).__name__}")
    state = lcbt.state_dict()
    if not include_generator:
        state.pop("generator_state", None)
    return TensorDict({key: value.clone() for key, value in state.items()}, batch_size=[])


def load_lcbt_state(lcbt: LCBT, state: TensorDictBase | Mapping[str, torch.Tensor]) -> None:
    """Replaces the trees and statistics of ``lcbt`` by ``state`` (from :func:`lcbt_state`).

    The state is checked in full first (:meth:`LCBT.load_state_dict`): a refused one raises
    ``ValueError`` naming the entry and leaves ``lcbt`` as it was.
    """
    lcbt.load_state_dict(state)


class AttackStateReceiver(Transform):
    """Gives a worker's :class:`~torchrl_lcbt.LCBTAttack` the latest state pushed by the learner.

    Put it in the worker's env *after* the attack (``Compose(..., attack, receiver)`` or
    ``env.append_transform(receiver)``, see :func:`attach_receiver`): TorchRL runs the inverse
    transforms from the outermost inwards, so the receiver installs a received state right before the
    attack decides, never in the middle of a decision. States arrive through :meth:`receive` (or
    ``set_extra_state``, the hook TorchRL's weight-sync schemes call), possibly from a background
    thread; only the newest one is kept until the next step.

    Each step it adds two entries to the attack record ``("next", record_key)``: ``worker`` (this
    worker's index, which the learner uses to keep every worker's episodes apart) and ``version``
    (``k``, the number of episodes in the trees that made this step's decision; the learner's ``k``
    minus ``version`` is the lag of that decision). Reset outputs carry ``worker`` and ``version = -1``.

    Args:
        attack: the worker's attack, built with ``update="external"``.
        worker: this worker's index. ``None`` (default) leaves it to be set when the learner connects
            (:class:`~torchrl_lcbt.LCBTStateScheme` and :class:`~torchrl_lcbt.AttackLearner` do).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_lcbt import LCBT, GridPartition, LCBTAttack, TargetActionSet
        >>> from torchrl_lcbt.distributed.shared_state import AttackStateReceiver, lcbt_state
        >>> from torchrl_lcbt.envs import make_env
        >>> def build():
        ...     partition = GridPartition([-1.0], [1.0], cells_per_dim=16)
        ...     lcbt = LCBT([-1.0], [1.0], 10, 16, cell_diameter=partition.diameter)
        ...     target = TargetActionSet(lambda obs: torch.zeros_like(obs), radius=0.1)
        ...     return LCBTAttack(lcbt, partition, target, update="external")
        >>> attack = build()
        >>> env = TransformedEnv(make_env("slider", seed=0), attack)
        >>> env = env.append_transform(AttackStateReceiver(attack, worker=3))
        >>> learner = build().lcbt
        >>> learner.update_episode(torch.tensor([8]), torch.tensor([1]), torch.tensor([1.0]),
        ...                        torch.tensor([True]))
        >>> env.transform[-1].receive(lcbt_state(learner))
        >>> data = env.rollout(1, lambda td: td.set("action", torch.ones(1)))
        >>> data["next", "attack", "worker"].tolist(), data["next", "attack", "version"].tolist()
        ([3], [1])
    """

    def __init__(self, attack: LCBTAttack, worker: int | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if not isinstance(attack, LCBTAttack):
            raise TypeError(f"attack must be an LCBTAttack, got {type(attack).__name__}")
        if attack.update != "external":
            raise ValueError(
                "a worker's attack must be built with update='external' (got "
                f"update={attack.update!r}): only the learner writes the trees"
            )
        if worker is not None and (isinstance(worker, bool) or not isinstance(worker, int)):
            raise TypeError(f"worker must be an int or None, got {worker!r}")
        # Kept out of the module tree: the attack is registered where it sits in the env.
        self.__dict__["_attack"] = attack
        self.worker = worker
        self.received = 0
        self._inbox: deque = deque(maxlen=1)
        self._version = -1

    @property
    def attack(self) -> LCBTAttack:
        return self.__dict__["_attack"]

    # ------------------------------------------------------------------ receiving
    def receive(self, state: TensorDictBase | Mapping[str, torch.Tensor]) -> None:
        """Keeps ``state`` (an :func:`lcbt_state`) for the next decision; thread-safe.

        The state is checked here, in full, against the attack's LCBT: a refused state raises
        ``ValueError`` naming the entry, and the attack keeps deciding with the state it has.
        """
        self._inbox.append(check_lcbt_state(self.attack.lcbt, state))

    def bind(self, worker: int) -> None:
        """Sets this worker's index (the learner calls it when it connects)."""
        if isinstance(worker, bool) or not isinstance(worker, int) or worker < 0:
            raise ValueError(f"worker must be a non-negative int, got {worker!r}")
        self.worker = worker

    def apply_received(self) -> bool:
        """Installs the newest received state in the attack's trees; ``True`` if there was one."""
        try:
            state = self._inbox.pop()
        except IndexError:
            return False
        self.attack.lcbt._install_state(state)  # checked by receive
        self.received += 1
        return True

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.apply_received()
        self._version = self.attack.lcbt.episodes
        return tensordict

    # ------------------------------------------------------------------ the record entries
    def _entries(self, batch_size: torch.Size, version: int) -> dict[str, torch.Tensor]:
        worker = -1 if self.worker is None else self.worker
        return {
            "worker": torch.full(batch_size, worker, dtype=torch.long),
            "version": torch.full(batch_size, version, dtype=torch.long),
        }

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for field, value in self._entries(next_tensordict.batch_size, self._version).items():
            next_tensordict.set(join(self.attack.record_key, field), value)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        for field, value in self._entries(tensordict_reset.batch_size, -1).items():
            tensordict_reset.set(join(self.attack.record_key, field), value)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        key = self.attack.record_key
        try:
            record = observation_spec[key]
        except KeyError:
            raise ValueError(
                f"AttackStateReceiver must come after its LCBTAttack in the env's transforms: the "
                f"observation spec has no {key!r} record yet"
            ) from None
        for field in ("worker", "version"):
            record[field] = Unbounded(
                shape=record.shape, dtype=torch.long, device=observation_spec.device
            )
        return observation_spec

    # ------------------------------------------------------------------ nn.Module extra state
    def get_extra_state(self) -> dict[str, Any]:
        return {"received": torch.tensor(self.received, dtype=torch.long)}

    def set_extra_state(self, state: Mapping[str, Any]) -> None:
        # TorchRL's weight-sync strategies deliver a module's extra state here: a pushed LCBT state
        # is staged for the next decision; anything else is this module's own checkpoint.
        if any(key in state for key in _STATE_KEYS):
            self.receive(state)  # checked in full: a damaged state is refused, not ignored
            return
        received = state.get("received") if isinstance(state, Mapping) else None
        if (
            not isinstance(received, torch.Tensor)
            or received.dtype != torch.long
            or received.ndim != 0
            or int(received) < 0
        ):
            raise ValueError(
                "AttackStateReceiver extra state must be an LCBT state (lcbt_state) or its own "
                f"checkpoint {{'received': a non-negative long scalar}}, got {state!r}"
            )
        self.received = int(received)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(worker={self.worker}, received={self.received})"


def _find(env: EnvBase, prefix: str = "env") -> tuple[AttackStateReceiver, str] | None:
    node, path = env, prefix
    while isinstance(node, TransformedEnv):
        transform = node.transform
        if isinstance(transform, AttackStateReceiver):
            return transform, f"{path}.transform"
        if isinstance(transform, Compose):
            for index, inner in enumerate(transform):
                if isinstance(inner, AttackStateReceiver):
                    return inner, f"{path}.transform[{index}]"
        node, path = node.base_env, f"{path}.base_env"
    return None


def receiver_path(env: EnvBase, prefix: str = "env") -> str:
    """The attribute path of the env's :class:`AttackStateReceiver`, from a collector (``"env..."``).

    TorchRL resolves weight-sync model ids and ``cascade_execute`` calls with such paths from each
    worker's collector; build one env with the workers' factory and pass it here.
    """
    found = _find(env, prefix)
    if found is None:
        raise ValueError(
            f"env has no AttackStateReceiver among its transforms ({type(env).__name__}); add one "
            "after the LCBTAttack, e.g. with torchrl_lcbt.attach_receiver(env)"
        )
    return found[1]


def attach_receiver(env: EnvBase, worker: int | None = None) -> TransformedEnv:
    """Appends an :class:`AttackStateReceiver` for the env's :class:`LCBTAttack`; returns the env."""
    attacks = []
    node = env
    while isinstance(node, TransformedEnv):
        transforms = node.transform if isinstance(node.transform, Compose) else [node.transform]
        attacks += [t for t in transforms if isinstance(t, LCBTAttack)]
        node = node.base_env
    if len(attacks) != 1:
        raise ValueError(
            f"attach_receiver needs an env with exactly one LCBTAttack among its transforms, "
            f"found {len(attacks)}"
        )
    return env.append_transform(AttackStateReceiver(attacks[0], worker=worker))
