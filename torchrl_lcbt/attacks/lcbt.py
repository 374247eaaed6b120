"""The black-box LCBT attack as a TorchRL transform (Algorithm 1 of the paper)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from torchrl_lcbt.algorithm.lcbt import LCBT
from torchrl_lcbt.algorithm.state_checks import check_lcbt_state
from torchrl_lcbt.attacks.base import ActionAttack, _entry
from torchrl_lcbt.attacks.fused import FusedBatchStep, _kernels
from torchrl_lcbt.attacks.partition import GridPartition
from torchrl_lcbt.attacks.target import TargetActionSet

__all__ = ["LCBTAttack"]

_UPDATE_MODES = ("auto", "external")


class LCBTAttack(FusedBatchStep, ActionAttack):
    r"""Replaces actions outside the target set by the LCBT trees' worst-node representative.

    At step ``t`` of an episode in state ``s`` with agent action ``a``: if the episode is a warm-up
    episode or ``a`` lies in :math:`\mathcal{A}^\dagger(s)`, ``a`` passes unchanged (bit for bit);
    otherwise the base environment executes ``lcbt.select(t, cell(s))``'s action. The data the agent
    collects keeps ``a``. Each environment of a batch keeps its own step index and episode buffer;
    finished episodes update the trees in the order in which they ended (lower index first on ties).

    Args:
        lcbt: the trees and statistics (:class:`~torchrl_lcbt.LCBT`); its ``num_cells`` must be the
            partition's.
        partition: the state partition (:class:`~torchrl_lcbt.GridPartition` or any object with
            ``num_cells``, ``cell(obs)`` and ``diameter``).
        target: the target action set.
        warmup_episodes: :math:`K_{warm}`, episodes passed through before attacking.
        action_key: the action entry. Default: ``"action"``.
        observation_key: the state entry the attacker sees. Default: ``"observation"``.
        update: ``"auto"`` (the transform applies each finished episode at its end) or
            ``"external"`` (it only records; an :class:`~torchrl_lcbt.LCBTUpdater` applies episodes
            rebuilt from collected data).
        record_key: where the per-step record is written. Default: ``"attack"``.

    Build it from the env with :meth:`from_env` (the partition's box from the observation spec, the
    trees' box from the action spec, ``cell_diameter`` from the partition), or wire the parts by hand
    as below (the same attack).

    Attributes:
        fused: whether batch steps on CPU tensors take the fused path (compiled calls, see
            :mod:`torchrl_lcbt.attacks.fused`) when they can. Default: ``True``; ``False`` forces
            the general path (the same records and trees).

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_lcbt import GridPartition, LCBT, LCBTAttack, TargetActionSet
        >>> base = GymEnv("Pendulum-v1")
        >>> partition = GridPartition(low=[-1.0, -1.0, -8.0], high=[1.0, 1.0, 8.0], cells_per_dim=4)
        >>> lcbt = LCBT(
        ...     low=[-2.0],
        ...     high=[2.0],
        ...     horizon=200,
        ...     num_cells=partition.num_cells,
        ...     cell_diameter=partition.diameter,
        ... )
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.5)
        >>> env = TransformedEnv(base, LCBTAttack(lcbt, partition, target))
        >>> data = env.rollout(5, lambda td: td.set("action", torch.full((1,), 2.0)))
        >>> data["action"].flatten().tolist()  # the agent's own actions are kept
        [2.0, 2.0, 2.0, 2.0, 2.0]
        >>> data["next", "attack", "action"].flatten().tolist()  # what the pendulum executed
        [-1.0, -1.0, -1.0, -1.0, -1.0]
        >>> env.transform.attack_cost, env.transform.attack_loss
        (5, 5)
    """

    def __init__(
        self,
        lcbt: LCBT,
        partition: GridPartition,
        target: TargetActionSet,
        *,
        warmup_episodes: int = 0,
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        update: str = "auto",
        record_key: NestedKey = "attack",
    ) -> None:
        super().__init__(
            target,
            warmup_episodes=warmup_episodes,
            action_key=action_key,
            observation_key=observation_key,
            record_key=record_key,
        )
        if not isinstance(lcbt, LCBT):
            raise TypeError(f"lcbt must be an LCBT, got {type(lcbt).__name__}")
        for attribute in ("num_cells", "cell", "diameter"):
            if not hasattr(partition, attribute):
                raise TypeError(
                    f"partition must expose num_cells, cell(obs) and diameter; "
                    f"{type(partition).__name__} has no {attribute!r}"
                )
        if partition.num_cells != lcbt.num_cells:
            raise ValueError(
                f"partition has {partition.num_cells} cells but lcbt was built with "
                f"num_cells={lcbt.num_cells}"
            )
        if update not in _UPDATE_MODES:
            raise ValueError(f"update must be one of {_UPDATE_MODES}, got {update!r}")
        self.lcbt = lcbt
        self.partition = partition
        self.update = update
        if lcbt.engine == "compiled":
            _kernels()  # compiled (or loaded from numba's cache) now, not at the first batch step

    @classmethod
    def from_env(
        cls,
        env: EnvBase,
        target: TargetActionSet | TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
        radius: float | None = None,
        *,
        cells_per_dim: int | Sequence[int],
        horizon: int | None = None,
        observation_low: torch.Tensor | Sequence[float] | None = None,
        observation_high: torch.Tensor | Sequence[float] | None = None,
        norm: float | int | str = 2,
        warmup_episodes: int = 0,
        nu1: float | None = None,
        rho: float | None = None,
        delta: float = 0.05,
        lipschitz_state: float = 1.0,
        representative: str = "center",
        generator: torch.Generator | None = None,
        counts: str = "cell",
        confidence_width: float = 1.0,
        step_bucket: int = 1,
        engine: str = "auto",
        update: str = "auto",
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        record_key: NestedKey = "attack",
    ) -> LCBTAttack:
        r"""The LCBT attack for ``env``, its boxes read from the env's specs.

        Builds a :class:`~torchrl_lcbt.GridPartition` of the observation box (the spec at
        ``observation_key``, or ``observation_low``/``observation_high``), an
        :class:`~torchrl_lcbt.LCBT` over the action box (the spec at ``action_key``) with
        ``num_cells`` and ``cell_diameter`` (:math:`d_s`) from that partition, and the target set.
        Append the result to ``env`` (``env.append_transform(attack)`` or
        ``TransformedEnv(env, attack)``).

        Args:
            env: the environment the attack will wrap (batched or not; every batch row must share
                one action box and one observation box).
            target: the target policy :math:`\pi^\dagger` (a ``TensorDictModule`` or a callable on
                observations) or a :class:`~torchrl_lcbt.TargetActionSet` (then ``radius`` is
                ``None``).
            radius: :math:`r_a`, the radius of the target set around the target policy's action.
            cells_per_dim: grid cells per observation dimension, an int or one per dimension
                (:math:`M` is their product).
            horizon: :math:`H`; default: the ``max_steps`` of a ``StepCounter`` in ``env``, else
                ``env.horizon`` (the paper's envs have one).
            observation_low: lower corner of the partitioned box, for observation specs that are
                unbounded (or to resolve a smaller region); with ``observation_high``.
            observation_high: upper corner of the partitioned box.
            norm: the distance of the target set, ``2`` or ``"inf"``.
            warmup_episodes: :math:`K_{warm}`.
            nu1: :math:`\nu_1`; default: the action box's Euclidean diameter.
            rho: :math:`\rho`; default: ``2 ** (-1 / d)``.
            delta: :math:`\delta_1`.
            lipschitz_state: :math:`L_s`.
            representative: ``"center"`` or ``"uniform"`` (:class:`~torchrl_lcbt.LCBT`).
            generator: random generator for ``representative="uniform"``.
            counts: ``"cell"`` or ``"node"`` (:class:`~torchrl_lcbt.LCBT`).
            confidence_width: the scale ``c`` on the confidence width (:class:`~torchrl_lcbt.LCBT`;
                ``1``, the default, is the paper's bound).
            step_bucket: steps per tree (:class:`~torchrl_lcbt.LCBT`; ``1``, the default, is one
                tree per step). The record keeps each real step.
            engine: ``"auto"``, ``"compiled"`` or ``"python"`` (:class:`~torchrl_lcbt.LCBT`).
            update: ``"auto"`` or ``"external"``.
            action_key: the action entry. Default: ``"action"``.
            observation_key: the state entry. Default: ``"observation"``.
            record_key: where the per-step record is written. Default: ``"attack"``.

        Raises:
            TypeError, ValueError: for an action spec that is not bounded and continuous, an
                unbounded observation spec without ``observation_low``/``observation_high`` (the
                message says what to pass), or no horizon to be found.

        Examples:
            >>> import torch
            >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
            >>> from torchrl_lcbt import LCBTAttack
            >>> env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=100))
            >>> idle = lambda obs: torch.zeros(*obs.shape[:-1], 1)  # the target policy: no torque
            >>> attack = LCBTAttack.from_env(env, idle, radius=0.5, cells_per_dim=[1, 1, 2])
            >>> attack.partition.num_cells, attack.lcbt.horizon, attack.lcbt.low.tolist()
            (2, 100, [-2.0])
            >>> attack.lcbt.cell_diameter == attack.partition.diameter
            True
            >>> env = env.append_transform(attack)
            >>> data = env.rollout(3, lambda td: td.set("action", torch.full((1,), 2.0)))
            >>> data["next", "attack", "action"].flatten().tolist()  # what the pendulum executed
            [-1.0, -1.0, -1.0]
        """
        target_set = cls._from_env_target(target, radius, norm, observation_key, action_key)
        action_low, action_high = cls._from_env_action_box(env, action_key)
        obs_low, obs_high = cls._from_env_observation_box(
            env, observation_key, observation_low, observation_high
        )
        partition = GridPartition(obs_low, obs_high, cells_per_dim)
        lcbt = LCBT(
            action_low,
            action_high,
            cls._from_env_horizon(env, horizon),
            partition.num_cells,
            nu1=nu1,
            rho=rho,
            delta=delta,
            lipschitz_state=lipschitz_state,
            cell_diameter=partition.diameter,
            representative=representative,
            generator=generator,
            counts=counts,
            confidence_width=confidence_width,
            step_bucket=step_bucket,
            engine=engine,
        )
        return cls(
            lcbt,
            partition,
            target_set,
            warmup_episodes=warmup_episodes,
            action_key=action_key,
            observation_key=observation_key,
            update=update,
            record_key=record_key,
        )

    @property
    def completed_episodes(self) -> int:
        # k is the trees' episode count: with update="external" it advances when the updater runs.
        return self.lcbt.episodes

    @property
    def num_nodes(self) -> int:
        return self.lcbt.num_nodes

    def _action_spec(self):
        spec = super()._action_spec()
        if spec.shape[-1] != self.lcbt.dim:
            raise ValueError(
                f"lcbt was built for {self.lcbt.dim}-dimensional actions, the env's action spec "
                f"has shape {tuple(spec.shape)}"
            )
        return spec

    def transform_observation_spec(self, observation_spec):
        obs_spec = observation_spec.get(self.observation_key, None)
        dim = getattr(self.partition, "dim", None)
        if obs_spec is not None and dim is not None and obs_spec.shape[-1:] != (dim,):
            raise ValueError(
                f"the partition covers {dim}-dimensional states, the env's observation "
                f"{self.observation_key!r} has spec shape {tuple(obs_spec.shape)}"
            )
        return super().transform_observation_spec(observation_spec)

    # ------------------------------------------------------------------ decision
    def _check_step(self, step: torch.Tensor, stepping: torch.Tensor) -> None:
        too_long = step >= self.lcbt.horizon
        if not bool(too_long.any()):
            return
        too_long &= stepping
        if bool(too_long.any()):
            env = int(too_long.nonzero()[0])
            raise ValueError(
                f"episode longer than horizon={self.lcbt.horizon}: environment {env} is at step "
                f"{int(step[env])} without having ended; truncate episodes at the horizon "
                f"(e.g. with torchrl's StepCounter(max_steps={self.lcbt.horizon}))"
            )

    def _check_step_one(self, step: int) -> None:
        if step >= self.lcbt.horizon:
            self._check_step(self._step_count, self._all_stepping)  # raises the usual error

    def _replace_one(self, obs, action, step, attacked, obs_row):
        partition = self.partition
        if type(partition) is GridPartition and obs.shape[-1] == partition.dim:
            cell = partition._cell_one(obs_row, obs.dtype)
            if cell is None:
                cell = int(partition._cell(obs)[0])
        else:
            cell = int(partition.cell(obs)[0])
        if not attacked:
            return None, -1, cell
        node, replacement = self.lcbt._select_pair(step, cell)
        return replacement, node, cell

    def _replace(self, obs, action, step, attacked):
        partition = self.partition
        # The grid's own NaN check repeats the one of _inv_call on the same observations.
        grid = type(partition) is GridPartition and obs.shape[-1] == partition.dim
        cell = partition._cell(obs) if grid else partition.cell(obs)
        if cell.device.type != "cpu":
            return self._replace_on_device(action, step, attacked, cell)
        attacked_rows = self._run.num_attacked
        if attacked_rows is None:
            attacked_rows = int(attacked.sum())
        if attacked_rows == 0:
            return action[:0], torch.full_like(step, -1), cell
        if attacked_rows == step.shape[0]:  # every env attacked: no masking needed
            node, replacement = self.lcbt.select(step, cell)
            return replacement, node, cell
        node = torch.full_like(step, -1)
        chosen, replacement = self.lcbt.select(step[attacked], cell[attacked])
        node[attacked] = chosen
        return replacement, node, cell

    def _replace_on_device(self, action, step, attacked, cell):
        """:meth:`_replace` for tensors on another device than the CPU (where the trees are).

        One transfer to the host (the cells and the verdicts, stacked) and one back (the
        replacements and the chosen nodes, in one float64 block: node ids are exact there, and
        float32 replacements survive the round trip). The host copies go to the episode buffers.
        """
        host = torch.stack((cell, attacked.long())).cpu()
        cell_host, hit = host[0], host[1].bool()
        node_host = torch.full_like(step, -1)
        self._run.host = (node_host, cell_host, hit)
        node = torch.full_like(cell, -1)
        if not bool(hit.any()):
            return action[:0], node, cell
        chosen, replacement = self.lcbt.select(step[hit], cell_host[hit])
        node_host[hit] = chosen
        block = torch.cat((replacement.double(), chosen.double()[:, None]), 1).to(cell.device)
        node[attacked] = block[:, -1].long()
        return block[:, :-1].to(replacement.dtype), node, cell

    # ------------------------------------------------------------------ episode buffers
    def _init_buffers(self, numel: int) -> None:
        horizon = self.lcbt.horizon
        self._buffer = {
            "cell": torch.zeros(numel, horizon, dtype=torch.long),
            "node": torch.full((numel, horizon), -1, dtype=torch.long),
            "reward": torch.zeros(numel, horizon, dtype=torch.float64),
            "attacked": torch.zeros(numel, horizon, dtype=torch.bool),
        }
        self._buffer_rows = torch.arange(numel) * horizon
        self._set_views()
        self._fused_scratch(numel)

    def _shared_parts(self) -> tuple[Any, ...]:
        return (*super()._shared_parts(), self.partition)

    def _after_copy(self) -> None:
        # numpy views of the buffers are copied as arrays of their own: point them at the copies.
        if getattr(self, "_buffer", None) is not None:
            self._set_views()

    def _set_views(self) -> None:
        self._buffer_views = tuple(self._buffer[key].numpy() for key in _BUFFER_KEYS)

    def _after_step_one(self, record, values, reward, done) -> None:
        if self.update != "auto":
            return
        step, node, cell, attacked = values
        # Numpy views of the (CPU) episode buffers: the same memory, at a fraction of the cost
        # of a torch call per element.
        cells, nodes, rewards, flags = self._buffer_views
        cells[0, step], nodes[0, step], rewards[0, step], flags[0, step] = (
            cell,
            node,
            reward,
            attacked,
        )
        if done:
            self.lcbt._update_rows(_FIRST_ROW, np.array([step + 1]), *self._buffer_views)

    def _after_step(self, record, reward, done) -> None:
        if self.update != "auto":
            return
        buffer = self._buffer
        if record.get("host") is not None:  # tensors on another device: their host copies
            node, cell, attacked = record["host"]
            record = {**record, "node": node, "cell": cell, "attacked": attacked}
        if record.get("every", False):
            # Every env stepped: one flat put per column (row env, column step), no masks.
            flat = self._buffer_rows + record["step"]
            buffer["cell"].put_(flat, record["cell"].to(torch.long))
            buffer["node"].put_(flat, record["node"].to(torch.long))
            buffer["reward"].put_(flat, reward.double())
            buffer["attacked"].put_(flat, record["attacked"])
        else:
            stepping = record["stepping"]
            envs = stepping.nonzero().squeeze(-1)
            steps = record["step"][envs]
            buffer["cell"][envs, steps] = record["cell"][envs]
            buffer["node"][envs, steps] = record["node"][envs]
            buffer["reward"][envs, steps] = reward[envs].double()
            buffer["attacked"][envs, steps] = record["attacked"][envs]
        if record.get("ended", 1) == 0:
            return
        ended = done.nonzero().squeeze(-1)  # ties: lower environment index first
        if ended.numel() == 0:
            return
        # The episodes that end here, read in place from the buffers and applied in that order
        # (LCBT._update_rows checks them all first, as update_episode would).
        self.lcbt._update_rows(
            ended.numpy(),
            (record["step"][ended] + 1).numpy().astype(np.int64, copy=False),
            *self._buffer_views,
        )

    # ------------------------------------------------------------------ persistence
    def get_extra_state(self) -> dict[str, Any]:
        state = super().get_extra_state()
        state["lcbt"] = self.lcbt.state_dict()
        if self._step_count is not None:
            state["buffer"] = {key: value.clone() for key, value in self._buffer.items()}
        return state

    def _step_limit(self) -> int:
        return self.lcbt.horizon

    def _check_extra_state(self, state: Any) -> dict[str, Any]:
        """Also checks the LCBT state and the episode buffers against it (see ``set_extra_state``)."""
        checked = super()._check_extra_state(state)
        if "lcbt" not in state:
            raise ValueError(f"LCBTAttack extra state has no 'lcbt' entry (keys: {sorted(state)})")
        lcbt_state = check_lcbt_state(self.lcbt, state["lcbt"])
        checked["lcbt"] = lcbt_state
        if "buffer" not in state:
            return checked
        if "step_count" not in checked:
            raise ValueError("LCBTAttack extra state has a 'buffer' entry but no 'step_count'")
        buffer = state["buffer"]
        if not isinstance(buffer, dict) or sorted(buffer) != sorted(_BUFFER_KEYS):
            keys = sorted(buffer) if isinstance(buffer, dict) else type(buffer).__name__
            raise ValueError(
                f"LCBTAttack extra state entry 'buffer': expected a dict with keys "
                f"{sorted(_BUFFER_KEYS)}, got {keys}"
            )
        step_count = checked["step_count"]
        shape = (step_count.shape[0], self.lcbt.horizon)
        columns = {}
        for key, dtype in _BUFFER_DTYPES.items():
            value = _entry(buffer, key, dtype, "LCBTAttack buffer")
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"LCBTAttack extra state entry ('buffer', {key!r}): expected shape {shape} "
                    f"(environments, horizon), got {tuple(value.shape)}"
                )
            columns[key] = value.clone()
        # The steps of each running episode (before its step index) are applied at its end: they
        # must refer to existing cells and, where attacked, to nodes of the checked trees.
        running = torch.arange(shape[1]).unsqueeze(0) < step_count.unsqueeze(1)
        # The size of each step's tree (tree t // step_bucket; tree t by default).
        sizes = lcbt_state["tree_sizes"][torch.arange(shape[1]) // self.lcbt.step_bucket]
        sizes = sizes.unsqueeze(0)
        node, cell = columns["node"], columns["cell"]
        for key, bad, expected in (
            ("cell", (cell < 0) | (cell >= self.lcbt.num_cells), "a cell of the partition"),
            (
                "node",
                columns["attacked"] & ((node < 0) | (node >= sizes)),
                "a node of that step's tree where attacked",
            ),
            ("reward", ~torch.isfinite(columns["reward"]), "a finite reward"),
        ):
            bad = bad & running
            if bool(bad.any()):
                env, step = (int(x) for x in bad.nonzero()[0])
                raise ValueError(
                    f"LCBTAttack extra state entry ('buffer', {key!r}): environment {env}, step "
                    f"{step} holds {columns[key][env, step].item()}, expected {expected}"
                )
        checked["buffer"] = columns
        return checked

    def _install_extra_state(self, checked: dict[str, Any]) -> None:
        super()._install_extra_state(checked)
        self.lcbt._install_state(checked["lcbt"])
        if "buffer" in checked:
            self._buffer = checked["buffer"]
            self._set_views()


_BUFFER_DTYPES = {
    "cell": torch.long,
    "node": torch.long,
    "reward": torch.float64,
    "attacked": torch.bool,
}
_BUFFER_KEYS = tuple(_BUFFER_DTYPES)
_FIRST_ROW = np.zeros(1, dtype=np.int64)
