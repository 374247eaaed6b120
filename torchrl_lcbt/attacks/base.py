"""What the LCBT and oracle attacks share: a TorchRL transform that replaces the executed action.

The attacker sits between agent and environment (docs/algorithm.md, "Notation"). TorchRL's
``TransformedEnv._step`` passes a shallow copy of the step's tensordict through ``Transform.inv``
before the base environment steps; the attack rewrites the action in that copy only, so the base env
executes the attacker's action while the data the collector stores keeps the agent's own action.
"""

from __future__ import annotations

import copy
import math
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

from torchrl_lcbt._checks import no_nan
from torchrl_lcbt.attacks import env_specs
from torchrl_lcbt.attacks.record import (
    RECORD_FIELDS,
    _get,
    _put,
    null_record,
    record_device,
    record_spec,
)
from torchrl_lcbt.attacks.target import TargetActionSet

__all__ = ["ActionAttack"]


class ActionAttack(Transform):
    """Base class of the attacks: the per-step decision, the ``"attack"`` record and the counters.

    Subclasses implement :meth:`_replace` (which actions to execute instead) and may hook
    :meth:`_after_step` and :meth:`_after_reset` to keep episode data. Their ``from_env``
    constructors read the env through :meth:`_from_env_target`, :meth:`_from_env_action_box`,
    :meth:`_from_env_observation_spec`, :meth:`_from_env_observation_box` and
    :meth:`_from_env_horizon`.

    After each step, ``("next", record_key)`` holds the record of that transition, and reset outputs
    a null record (the schema: :mod:`torchrl_lcbt.attacks.record`).
    """

    def __init__(
        self,
        target: TargetActionSet,
        *,
        warmup_episodes: int = 0,
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        record_key: NestedKey = "attack",
    ) -> None:
        # The attack rewrites the action on its way to the base env (TorchRL's inverse keys); the
        # record it adds after the step is declared in transform_observation_spec.
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        if not isinstance(target, TargetActionSet):
            raise TypeError(f"target must be a TargetActionSet, got {type(target).__name__}")
        if isinstance(warmup_episodes, bool) or not isinstance(warmup_episodes, int):
            raise TypeError(f"warmup_episodes must be an int, got {warmup_episodes!r}")
        if warmup_episodes < 0:
            raise ValueError(f"warmup_episodes must be >= 0, got {warmup_episodes}")
        self.target = target
        self.warmup_episodes = warmup_episodes
        self.action_key = action_key
        self.observation_key = observation_key
        self.record_key = record_key
        # Counters and per-step state live in a plain object: every assignment to an attribute of
        # an nn.Module goes through Module.__setattr__, which costs microseconds, ten times a step.
        self._run = _RunState()
        self._step_count: torch.Tensor | None = None
        self._all_stepping = torch.ones(0, dtype=torch.bool)

    # ------------------------------------------------------------------ building from an env
    @classmethod
    def _from_env_target(
        cls,
        target: TargetActionSet | Callable[[torch.Tensor], torch.Tensor],
        radius: float | None,
        norm: float | int | str,
        observation_key: NestedKey,
        action_key: NestedKey,
    ) -> TargetActionSet:
        """The target set of ``from_env``: ``target`` itself, or a policy and its radius ``r_a``."""
        if isinstance(target, TargetActionSet):
            if radius is not None:
                raise ValueError(
                    f"{cls.__name__}.from_env: target is a TargetActionSet (radius "
                    f"{target.radius}), so radius must be None, got {radius!r}"
                )
            return target
        if radius is None:
            raise ValueError(
                f"{cls.__name__}.from_env: radius (r_a) is required with a target policy; "
                "pass radius=, or a TargetActionSet as target"
            )
        return TargetActionSet(
            target, radius, norm, observation_key=observation_key, action_key=action_key
        )

    @classmethod
    def _from_env_action_box(
        cls, env: EnvBase, action_key: NestedKey
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` of the env's bounded action spec (raises, saying what to do, if unbounded)."""
        return env_specs.action_box(env, action_key, f"{cls.__name__}.from_env")

    @classmethod
    def _from_env_observation_spec(cls, env: EnvBase, observation_key: NestedKey):
        """The env's observation spec at ``observation_key`` (raises, listing the keys, if absent)."""
        return env_specs.observation_spec(env, observation_key, f"{cls.__name__}.from_env")

    @classmethod
    def _from_env_observation_box(
        cls,
        env: EnvBase,
        observation_key: NestedKey,
        low: torch.Tensor | Sequence[float] | None = None,
        high: torch.Tensor | Sequence[float] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The box a state partition covers: ``low``/``high``, or the env's bounded observation spec."""
        return env_specs.observation_box(
            env, observation_key, f"{cls.__name__}.from_env", low, high
        )

    @classmethod
    def _from_env_horizon(cls, env: EnvBase, horizon: int | None) -> int:
        """``horizon``, or the env's (a ``StepCounter``'s ``max_steps``, or ``env.horizon``)."""
        return env_specs.env_horizon(env, horizon, f"{cls.__name__}.from_env")

    # ------------------------------------------------------------------ counters
    @property
    def attack_cost(self) -> int:
        """``|tau|``: steps whose executed action differs from the agent's."""
        return self._run.attack_cost

    @attack_cost.setter
    def attack_cost(self, value: int) -> None:
        self._run.attack_cost = value

    @property
    def attack_loss(self) -> int:
        """``|alpha|``: steps whose agent action lies outside the target set (warm-up included)."""
        return self._run.attack_loss

    @attack_loss.setter
    def attack_loss(self, value: int) -> None:
        self._run.attack_loss = value

    @property
    def episodes(self) -> int:
        """Episodes completed in the environments this transform wraps."""
        return self._run.episodes

    @episodes.setter
    def episodes(self, value: int) -> None:
        self._run.episodes = value

    @property
    def attack_time(self) -> float:
        """Seconds spent in the transform's own code (decision and record)."""
        return self._run.attack_time

    @attack_time.setter
    def attack_time(self, value: float) -> None:
        self._run.attack_time = value

    # ------------------------------------------------------------------ to be provided by subclasses
    def _replace(
        self, obs: torch.Tensor, action: torch.Tensor, step: torch.Tensor, attacked: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(replacement [n, d], node [N], cell [N])`` for the ``attacked`` rows."""
        raise NotImplementedError

    def _check_step(self, step: torch.Tensor, stepping: torch.Tensor) -> None:
        """Raises before anything changes when a step index is out of range."""

    def _check_step_one(self, step: int) -> None:
        """:meth:`_check_step` for one environment at step ``step`` (``_step_count`` holds it)."""
        self._check_step(self._step_count, self._all_stepping)

    def _replace_one(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        step: int,
        attacked: bool,
        obs_row: list[float],
    ) -> tuple[torch.Tensor | None, int, int]:
        """:meth:`_replace` for one environment: ``(replacement [1, d] or None, node, cell)``.

        ``obs_row`` is ``obs[0]`` as Python numbers. The default goes through :meth:`_replace`;
        subclasses may answer in plain Python.
        """
        replacement, node, cell = self._replace(
            obs, action, torch.tensor([step]), torch.tensor([attacked])
        )
        return (replacement if attacked else None), int(node[0]), int(cell[0])

    def _after_step_one(
        self,
        record: dict[str, torch.Tensor],
        values: tuple[int, int, int, bool],
        reward: float,
        done: bool,
    ) -> None:
        """:meth:`_after_step` for one environment; ``values`` is ``(step, node, cell, attacked)``.

        ``record`` holds the entries in the env's batch shape; the default hands :meth:`_after_step`
        the flat record of the general path.
        """
        flat = {field: record[field].reshape(1) for field in RECORD_FIELDS if field != "action"}
        flat["action"] = record["action"].reshape(1, -1)
        flat.update(stepping=self._all_stepping, ended=int(done), every=True)
        self._after_step(flat, torch.tensor([reward], dtype=torch.float64), torch.tensor([done]))

    def _after_step(
        self, record: dict[str, torch.Tensor], reward: torch.Tensor, done: torch.Tensor
    ):
        """Called after every step with the flat record, reward ``[N]`` and done ``[N]``."""

    def _after_reset(self, reset: torch.Tensor) -> None:
        """Called with the flat mask of the environments being reset."""

    @property
    def completed_episodes(self) -> int:
        """``k`` as the warm-up rule sees it: the episodes completed so far."""
        return self.episodes

    @property
    def num_nodes(self) -> int:
        return 0

    def stats(self) -> dict[str, float]:
        """The running counters by name (attack cost ``|tau|``, loss ``|alpha|``, episodes, nodes, time)."""
        return {
            "attack_cost": self.attack_cost,
            "attack_loss": self.attack_loss,
            "episodes": self.episodes,
            "num_nodes": self.num_nodes,
            "attack_time": self.attack_time,
        }

    # ------------------------------------------------------------------ specs
    def _action_spec(self) -> Bounded:
        if self.parent is None:
            raise RuntimeError(
                f"{type(self).__name__} reads the action spec from its environment, and has none: "
                f"put it in a TransformedEnv (TransformedEnv(env, {type(self).__name__}(...))) "
                "before asking for specs"
            )
        spec = self.parent.full_action_spec[self.action_key]
        if not isinstance(spec, Bounded) or spec.domain != "continuous":
            raise TypeError(
                f"{type(self).__name__} needs a bounded continuous action spec at "
                f"{self.action_key!r}, got {type(spec).__name__} ({getattr(spec, 'domain', '?')})"
            )
        if not (torch.isfinite(spec.space.low).all() and torch.isfinite(spec.space.high).all()):
            raise ValueError(
                f"{type(self).__name__} needs finite action bounds, got low={spec.space.low} "
                f"high={spec.space.high}"
            )
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self._action_spec()
        batch = observation_spec.shape
        device = observation_spec.device
        observation_spec[self.record_key] = record_spec(action_spec, batch, device)
        return observation_spec

    # ------------------------------------------------------------------ the decision (before the step)
    def _ensure_state(self, batch_size: torch.Size) -> None:
        numel = batch_size.numel()
        if self._step_count is None or self._step_count.shape[0] != numel:
            self._step_count = torch.zeros(numel, dtype=torch.long)
            self._init_buffers(numel)
        if self._all_stepping.shape[0] != numel:
            self._all_stepping = torch.ones(numel, dtype=torch.bool)

    def _init_buffers(self, numel: int) -> None:
        """Allocates per-environment buffers for ``numel`` environments."""

    def _check_action(self, action: Any, batch_size: torch.Size) -> None:
        """Raises, naming the action spec, unless ``action`` is a float tensor ``[*batch, d]``."""
        dim = self._run.action_dim
        if (
            type(action) is torch.Tensor
            and action.is_floating_point()
            and dim is not None
            and action.shape[:-1] == batch_size
            and action.shape[-1] == dim
        ):
            return
        spec = self._action_spec()
        dim = self._run.action_dim = int(spec.shape[-1])
        _check_float(action, f"action ({self.action_key!r}) must be", spec)
        expected = (*batch_size, dim)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"action ({self.action_key!r}) must have shape {expected}: the batch "
                f"{tuple(batch_size)} and the action spec's last dimension {dim} (spec shape "
                f"{tuple(spec.shape)}); got {tuple(action.shape)}"
            )

    def _check_replacement(
        self, replacement: Any, expected: torch.Size, action_dtype: torch.dtype, source: str
    ) -> torch.Tensor:
        """The attacker's actions, checked as the agent's are, and to lie inside the action box.

        An attacker plays actions of the action space (docs/algorithm.md, "The threat model in
        plain words"): a replacement outside the spec's box is refused rather than clipped, as it
        would be an attack stronger than the threat model allows.
        """
        spec = self._action_spec()
        _check_float(replacement, f"{source} must return", spec)
        if replacement.shape != expected:
            raise ValueError(
                f"{source} must return actions of shape {tuple(expected)}, got "
                f"{tuple(replacement.shape)} (the attacked rows by the action spec's last "
                "dimension)"
            )
        no_nan(source, replacement)
        executed = replacement.to(action_dtype)
        low = spec.space.low.reshape(-1, expected[-1])[0].to(executed.device, action_dtype)
        high = spec.space.high.reshape(-1, expected[-1])[0].to(executed.device, action_dtype)
        outside = ((executed < low) | (executed > high)).any(-1)
        if bool(outside.any()):
            row = int(outside.nonzero()[0])
            raise ValueError(
                f"{source} returned {executed[row].tolist()}, outside the action spec's box "
                f"[{low.tolist()}, {high.tolist()}]: the attacker must play actions of the "
                "action space"
            )
        return replacement

    def _fused_ok(self, obs: torch.Tensor, action: torch.Tensor) -> bool:
        """Whether a batch step on these (flat) tensors takes a subclass's fused path."""
        return False

    def _in_warmup(self) -> bool:
        # docs/algorithm.md, "Warm-up": no attack while k <= K_warm, k being the 1-based index of the running episode.
        return self.completed_episodes < self.warmup_episodes

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is None:
            # Outside an environment (a replay buffer, a bare call) there is nothing to attack.
            return tensordict
        start = time.perf_counter()
        action = _get(tensordict, self.action_key)
        obs = _get(tensordict, self.observation_key)
        batch_size = tensordict.batch_size
        self._check_action(action, batch_size)
        self._ensure_state(batch_size)
        numel = batch_size.numel()
        if len(batch_size) == 1 and obs.dim() == 2:  # already flat (action: _check_action)
            flat_action, flat_obs = action, obs
        else:
            flat_action = action.reshape(numel, -1)
            flat_obs = obs.reshape(numel, -1)
        partial = _get(tensordict, "_step", None)
        if numel == 1 and partial is None:
            return self._inv_one(tensordict, action, flat_obs, flat_action, start)
        if partial is None and self._fused_ok(flat_obs, flat_action):
            return self._inv_fused(tensordict, action, flat_obs, flat_action, start)
        no_nan(f"action ({self.action_key!r})", flat_action)
        no_nan(f"observation ({self.observation_key!r})", flat_obs)
        # Every env steps unless a partial step says otherwise; the all-True mask is shared (read
        # only) and lets the bookkeeping below skip its masking operations.
        every = partial is None
        stepping = self._all_stepping if every else partial.reshape(numel).bool()
        # The step counters and the episode bookkeeping live on the host; the target set, the
        # cells and the record on the env's device (docs/performance.md says what moves when).
        stepping_host = stepping if stepping.device.type == "cpu" else stepping.cpu()
        self._run.host = None  # set again by a _replace that moves this step's data to the host
        step = self._step_count.clone()
        self._check_step(step, stepping_host)
        outside = ~self.target.contains(flat_obs, flat_action)
        if not every:
            outside &= stepping
        loss = int(outside.sum())
        warmup = self._in_warmup()
        attacked = outside if not warmup else torch.zeros_like(outside)
        run = self._run
        run.num_attacked = num_attacked = 0 if warmup else loss
        replacement, node, cell = self._replace(flat_obs, flat_action, step, attacked)
        cost = 0
        if num_attacked == numel:
            executed = replacement.to(flat_action.dtype, copy=True)
        else:
            executed = flat_action.clone()
            if num_attacked:
                executed[attacked] = replacement.to(executed.dtype)
        if num_attacked:
            # Only attacked rows can differ (no NaN, checked above): the cost |tau| counts them.
            cost = int((executed != flat_action).any(-1).sum())
        tensordict.set(self.action_key, executed.reshape(action.shape))
        # The counters move in _step, once the base env has executed the step: an inverse call
        # outside a step, or a step that raises, leaves them as they were.
        run.pending = {
            "attacked": attacked,
            "action": executed,
            "node": node,
            "cell": cell,
            "step": step,
            "stepping": stepping_host,
            "counts": (loss, cost),
            "host": run.host,
        }
        run.host = None
        run.every = every
        run.attack_time += time.perf_counter() - start
        return tensordict

    def _inv_one(
        self,
        tensordict: TensorDictBase,
        action: torch.Tensor,
        flat_obs: torch.Tensor,
        flat_action: torch.Tensor,
        start: float,
    ) -> TensorDictBase:
        """:meth:`_inv_call` for a single environment that steps: the same decision and record.

        The bookkeeping is done on Python scalars (a torch call on a one-element tensor costs
        microseconds, a step of the general path makes dozens); the target set, the replacement
        and the executed action stay tensors, so every value is the one the general path computes
        (tested against it).
        """
        # The NaN checks of the general path, on the rows as Python numbers (x != x: NaN).
        action_row, obs_row = flat_action.tolist()[0], flat_obs.tolist()[0]
        if any(x != x for x in action_row):
            no_nan(f"action ({self.action_key!r})", flat_action)
        if any(x != x for x in obs_row):
            no_nan(f"observation ({self.observation_key!r})", flat_obs)
        step = self._step_count.item()
        self._check_step_one(step)
        inside = self.target._contains_one(flat_obs, flat_action, obs_row)
        attacked = not inside and not self._in_warmup()
        run = self._run
        run.num_attacked = int(attacked)
        replacement, node, cell = self._replace_one(flat_obs, flat_action, step, attacked, obs_row)
        cost = 0
        if attacked:
            executed = replacement.to(flat_action.dtype, copy=True)
            # No NaN on either side (checked): equal values mean nothing was changed.
            cost = 0 if torch.equal(executed, flat_action) else 1
        else:
            executed = flat_action.clone()
        executed = executed.reshape(action.shape)
        tensordict.set(self.action_key, executed)
        # The record's entries, made in the env's batch shape (views of one tensor for the ids).
        batch_size = tensordict.batch_size
        # Through numpy: torch.tensor on a Python list costs about three times as much.
        ids = torch.from_numpy(np.array([node, cell, step], dtype=np.int64))
        if not batch_size:
            flag = torch.from_numpy(np.array(attacked))
            node_id, cell_id, step_id = ids[0], ids[1], ids[2]
        else:
            flag = torch.from_numpy(np.array([attacked]))
            node_id, cell_id, step_id = ids[0:1], ids[1:2], ids[2:3]
            if len(batch_size) > 1:
                flag, node_id, cell_id, step_id = (
                    x.reshape(batch_size) for x in (flag, node_id, cell_id, step_id)
                )
        run.pending = {
            "attacked": flag,
            "action": executed,
            "node": node_id,
            "cell": cell_id,
            "step": step_id,
            "one": (step, node, cell, attacked),
            "counts": (0 if inside else 1, cost),
        }
        run.every = True
        run.attack_time += time.perf_counter() - start
        return tensordict

    # ------------------------------------------------------------------ after the step
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        run = self._run
        record = run.pending
        run.pending = None
        if record is None:
            return next_tensordict
        start = time.perf_counter()
        loss, cost = record["counts"]
        run.attack_loss += loss
        run.attack_cost += cost
        batch_size = next_tensordict.batch_size
        numel = batch_size.numel()
        if "fused" in record:  # FusedBatchStep: every env stepped, flat CPU entries
            values = {field: record[field] for field in RECORD_FIELDS}
            if len(batch_size) != 1:
                values = {
                    field: value.reshape((*batch_size, *value.shape[1:]))
                    for field, value in values.items()
                }
            # CPU entries of the batch shape: stored without set's checks
            self._write_record(next_tensordict, values, unchecked=True)
            run.episodes += self._step_fused(record, next_tensordict, numel)
            run.attack_time += time.perf_counter() - start
            return next_tensordict
        one = record.get("one")
        stepping = record.get("stepping")
        # A partial step (a "_step" mask) into an env that is not batch-locked: TorchRL hands this
        # transform the stepping rows only, and fills the others itself.
        subset = one is None and numel != stepping.shape[0]
        if one is not None:  # _inv_one made the entries in the batch shape
            values = {field: record[field] for field in RECORD_FIELDS}
        elif subset:
            values = {field: record[field][stepping] for field in RECORD_FIELDS}
        else:
            values = {
                field: (
                    record[field]
                    if len(batch_size) == 1
                    else record[field].reshape((*batch_size, *record[field].shape[1:]))
                )
                for field in RECORD_FIELDS
            }
            if not run.every:
                # A batch-locked env with a partial step: the rows that did not step keep the
                # record of their last transition (docs/algorithm.md, "Batches").
                previous = tensordict.get(self.record_key, None)
                if previous is None:
                    previous = self._null_record(tensordict)
                values = _keep_rows(values, stepping, previous, batch_size)
        self._write_record(next_tensordict, values, unchecked=False)
        if one is not None:
            # One environment (_inv_one): the reward and done as Python scalars.
            reward = next_tensordict.get(self.parent.reward_key)
            reward = reward.item() if reward.numel() == 1 else reward.reshape(-1)[0].item()
            done = next_tensordict.get("done")
            ended = bool(done.item() if done.numel() == 1 else done.any())
            self._after_step_one(record, one, reward, ended)
            if ended:
                self._step_count.zero_()
                run.episodes += 1
            else:
                self._step_count.add_(1)
            run.attack_time += time.perf_counter() - start
            return next_tensordict
        reward = next_tensordict.get(self.parent.reward_key).reshape(numel, -1)[:, 0]
        done = next_tensordict.get("done").reshape(numel, -1).any(-1)
        if reward.device.type != "cpu" or done.device.type != "cpu":
            # To the host, for the step counters and the episode buffers: one transfer.
            both = torch.stack((reward.double(), done.double())).cpu()
            reward, done = both[0], both[1].bool()
        if subset:  # back to one row per env
            reward = torch.zeros(stepping.shape[0], dtype=reward.dtype).masked_scatter_(
                stepping, reward
            )
            done = torch.zeros(stepping.shape[0], dtype=torch.bool).masked_scatter_(stepping, done)
        every = run.every
        if not every:
            done = done & stepping
        ended = int(done.sum())
        record["ended"] = ended
        record["every"] = every
        self._after_step(record, reward, done)
        if every:
            self._step_count.add_(1)  # in place: `+=` would go through Module.__setattr__
        else:
            self._step_count[stepping] += 1
        if ended:
            self._step_count[done] = 0
        run.episodes += ended
        run.attack_time += time.perf_counter() - start
        return next_tensordict

    def _write_record(
        self, next_tensordict: TensorDictBase, values: dict[str, torch.Tensor], unchecked: bool
    ) -> None:
        """Writes the step's record entries ``values`` (in the batch shape) under ``record_key``.

        Where the record is absent it is set as one sub-TensorDict (five nested sets cost about
        four times as much); ``unchecked`` stores it without ``set``'s checks (:func:`_put`: CPU
        entries made in the batch shape). Where it exists, each entry is ``set``.
        """
        existing = _get(next_tensordict, self.record_key, None)
        if existing is None:
            value = TensorDict._new_unsafe(
                source=values,
                batch_size=next_tensordict.batch_size,
                device=record_device(next_tensordict),
            )
            if unchecked:
                _put(next_tensordict, self.record_key, value)
            else:
                next_tensordict.set(self.record_key, value)
        else:
            for field, value in values.items():
                existing.set(field, value)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch_size = tensordict_reset.batch_size
        self._ensure_state(batch_size)
        reset_key = self.parent.reset_keys[0] if self.parent is not None else "_reset"
        reset = _get_reset(reset_key, tensordict).reshape(-1)
        self._step_count[reset] = 0
        self._after_reset(reset)
        null = self._null_record(tensordict_reset)
        tensordict_reset.set(self.record_key, null)
        return tensordict_reset

    def _null_record(self, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return null_record(
            tensordict_reset.batch_size,
            self.parent.full_action_spec[self.action_key],
            record_device(tensordict_reset),
        )

    # ------------------------------------------------------------------ persistence
    def get_extra_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "counters": torch.tensor(
                [self.attack_cost, self.attack_loss, self.episodes, self.attack_time],
                dtype=torch.float64,
            ),
        }
        if self._step_count is not None:
            state["step_count"] = self._step_count.clone()
        return state

    # ------------------------------------------------------------------ copies
    def clone(self) -> ActionAttack:
        """An independent attack with no parent env (what TorchRL's reused-transform error asks for).

        The copy has its own trees, statistics, counters, episode buffers, step indices and random
        generator (a copy of this one's state); the target set, the partition and the worst action,
        which hold no attack state, are shared. Two envs built from clones run independently.
        """
        memo = {id(part): part for part in self._shared_parts()}
        return self.__deepcopy__(memo)

    def _shared_parts(self) -> tuple[Any, ...]:
        """The configuration objects :meth:`clone` shares rather than copies."""
        return (self.target,)

    def __deepcopy__(self, memo: dict[int, Any]) -> ActionAttack:
        """A deep copy; its parent env is the copy of this one's when that env is copied too."""
        container = self.__dict__.get("_container")
        container = container() if container is not None else None
        copied = type(self).__new__(type(self))
        memo[id(self)] = copied
        for name, value in self.__dict__.items():
            if name in ("_container", "_parent"):
                copied.__dict__[name] = None
            else:
                copied.__dict__[name] = copy.deepcopy(value, memo)
        if container is not None and id(container) in memo:
            copied.__dict__["_container"] = weakref.ref(memo[id(container)])
        copied._after_copy()
        return copied

    def _after_copy(self) -> None:
        """Re-derives what a deep copy cannot copy (views into copied buffers)."""

    def set_container(self, container) -> None:
        self._run.action_dim = None  # another env: its action spec is read again
        super().set_container(container)

    def reset_parent(self) -> None:
        self._run.action_dim = None
        super().reset_parent()

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state`, once all of it is checked (nothing changes on an error).

        Raises ``ValueError`` naming the entry when the counters are not three non-negative integers
        and a non-negative time, or the step counts are not a 1-D long tensor of indices in range.
        """
        self._install_extra_state(self._check_extra_state(state))

    def _check_extra_state(self, state: Any) -> dict[str, Any]:
        """The parts of ``state`` this transform installs, checked (see :meth:`set_extra_state`)."""
        if not isinstance(state, dict):
            raise ValueError(
                f"{type(self).__name__} extra state must be a dict (get_extra_state()), got "
                f"{type(state).__name__}"
            )
        counters = _entry(state, "counters", torch.float64, type(self).__name__)
        if counters.shape != (4,):
            raise ValueError(
                f"{type(self).__name__} extra state entry 'counters': expected shape (4,) (cost, "
                f"loss, episodes, seconds), got {tuple(counters.shape)}"
            )
        values = counters.tolist()
        if not all(math.isfinite(v) and v >= 0 for v in values) or any(
            v != int(v) for v in values[:3]
        ):
            raise ValueError(
                f"{type(self).__name__} extra state entry 'counters': expected non-negative "
                f"integer cost, loss and episodes and a non-negative time, got {values}"
            )
        checked: dict[str, Any] = {"counters": values}
        if "step_count" in state:
            step_count = _entry(state, "step_count", torch.long, type(self).__name__)
            if step_count.ndim != 1:
                raise ValueError(
                    f"{type(self).__name__} extra state entry 'step_count': expected a 1-D tensor "
                    f"(one step index per environment), got shape {tuple(step_count.shape)}"
                )
            high = self._step_limit()
            bad = (step_count < 0) | (step_count >= high)
            if bool(bad.any()):
                raise ValueError(
                    f"{type(self).__name__} extra state entry 'step_count': expected step indices "
                    f"in [0, {high}), got {step_count.tolist()}"
                )
            checked["step_count"] = step_count.clone()
        return checked

    def _step_limit(self) -> int | float:
        """The bound on a saved step index (the horizon where there is one)."""
        return math.inf

    def _install_extra_state(self, checked: dict[str, Any]) -> None:
        cost, loss, episodes, seconds = checked["counters"]
        self.attack_cost, self.attack_loss, self.episodes = int(cost), int(loss), int(episodes)
        self.attack_time = float(seconds)
        if "step_count" in checked:
            self._step_count = checked["step_count"]
            self._init_buffers(self._step_count.shape[0])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(radius={self.target.radius}, "
            f"warmup_episodes={self.warmup_episodes}, cost={self.attack_cost}, "
            f"loss={self.attack_loss}, episodes={self.episodes})"
        )


def _check_float(value: Any, subject: str, spec: Bounded) -> None:
    """Raises unless ``value`` is a floating-point tensor (``subject``: "action ('action') must be")."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(
            f"{subject} a tensor of the action spec ({spec.dtype}, shape {tuple(spec.shape)}), "
            f"got {type(value).__name__}"
        )
    if not value.is_floating_point():
        raise TypeError(
            f"{subject} a floating-point tensor, as the action spec ({spec.dtype}, shape "
            f"{tuple(spec.shape)}); got dtype {value.dtype} (convert it, e.g. with "
            ".to(torch.float32))"
        )


def _entry(state: dict[str, Any], key: str, dtype: torch.dtype, owner: str) -> torch.Tensor:
    """``state[key]`` as a CPU tensor of ``dtype``, or a ``ValueError`` naming the entry."""
    if key not in state:
        raise ValueError(
            f"{owner} extra state has no {key!r} entry (keys: {sorted(map(str, state))})"
        )
    value = state[key]
    if not isinstance(value, torch.Tensor):
        raise ValueError(
            f"{owner} extra state entry {key!r}: expected a tensor, got {type(value).__name__}"
        )
    if value.dtype != dtype:
        raise ValueError(
            f"{owner} extra state entry {key!r}: expected dtype {dtype}, got {value.dtype}"
        )
    return value.detach().cpu()


def _keep_rows(
    values: dict[str, torch.Tensor],
    stepping: torch.Tensor,
    previous: TensorDictBase,
    batch_size: torch.Size,
) -> dict[str, torch.Tensor]:
    """``values`` where ``stepping`` (flat), ``previous``'s entries elsewhere (record fields)."""
    mask = stepping.reshape(batch_size)
    kept = {}
    for field, value in values.items():
        old = previous.get(field).to(value.device)
        row = mask.reshape(*batch_size, *([1] * (value.ndim - len(batch_size)))).to(value.device)
        kept[field] = torch.where(row, value, old.reshape(value.shape))
    return kept


class _RunState:
    """The counters and the pending step record of an attack, outside ``nn.Module``'s attributes."""

    __slots__ = (
        "attack_cost",
        "attack_loss",
        "episodes",
        "attack_time",
        "pending",
        "every",
        "num_attacked",
        "action_dim",
        "host",
    )

    def __init__(self) -> None:
        self.attack_cost = 0
        self.attack_loss = 0
        self.episodes = 0
        self.attack_time = 0.0
        self.pending: dict[str, torch.Tensor] | None = None
        self.every = True
        # Rows attacked at the current step (set before _replace, which may use it to skip masks).
        self.num_attacked: int | None = None
        # The action spec's last dimension, read at the first step (the action check's fast path).
        self.action_dim: int | None = None
        # Host copies of the step's (node, cell, attacked) when the env's tensors are on another
        # device (set by _replace for the episode buffers), else None.
        self.host: tuple[torch.Tensor, ...] | None = None
