"""The state partition: ``M`` disjoint cells covering the observation box (docs/algorithm.md, "Partition")."""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import numpy as np
import torch
from torchrl.data import Bounded, TensorSpec

from torchrl_lcbt._checks import as_box, check_box, no_nan, positive_int

__all__ = ["GridPartition"]


class GridPartition:
    r"""A uniform grid with ``n_i`` cells along observation dimension ``i``.

    The cell of ``s`` has grid coordinates
    :math:`b_i = \mathrm{clamp}(\lfloor (s_i - low_i) / ((high_i - low_i) / n_i) \rfloor, 0, n_i - 1)`
    and index :math:`\sum_i b_i \prod_{j > i} n_j` (first dimension most significant). States outside
    the box fall in the nearest edge cell.

    Args:
        low: lower corner of the observation box, shape ``[dim]``.
        high: upper corner of the observation box, shape ``[dim]``.
        cells_per_dim: cells along each dimension, an int (the same for all) or one per dimension.

    Examples:
        >>> import torch
        >>> grid = GridPartition(low=[0.0, 0.0], high=[8.0, 8.0], cells_per_dim=9)
        >>> grid.num_cells
        81
        >>> grid.cell(torch.tensor([[0.0, 0.0], [0.0, 1.0], [8.0, 8.0], [-3.0, 100.0]])).tolist()
        [0, 1, 80, 8]
        >>> round(grid.diameter, 4)  # sqrt(2) * 8 / 9
        1.2571
    """

    def __init__(
        self,
        low: torch.Tensor | Sequence[float],
        high: torch.Tensor | Sequence[float],
        cells_per_dim: int | Sequence[int],
    ) -> None:
        low = as_box("low", low)
        high = as_box("high", high, dtype=low.dtype)
        check_box(low, high, "observation box")
        self.low, self.high = low, high
        self.dim = low.shape[0]
        if isinstance(cells_per_dim, int):
            cells_per_dim = [cells_per_dim] * self.dim
        cells_per_dim = [positive_int("cells_per_dim", n) for n in cells_per_dim]
        if len(cells_per_dim) != self.dim:
            raise ValueError(
                f"cells_per_dim must have one entry per observation dimension ({self.dim}), "
                f"got {len(cells_per_dim)}"
            )
        self.cells_per_dim = torch.tensor(cells_per_dim, dtype=torch.long)
        self.width = (high - low) / self.cells_per_dim
        strides = torch.ones(self.dim, dtype=torch.long)
        for i in range(self.dim - 2, -1, -1):
            strides[i] = strides[i + 1] * self.cells_per_dim[i + 1]
        self._strides = strides
        # low, width, the last grid coordinate and the strides per (device, dtype) of observations.
        self._constants: dict = {}
        # The same as Python numbers, per dtype, for _cell_one.
        self._row_constants: dict = {}

    @classmethod
    def from_spec(cls, spec: TensorSpec, cells_per_dim: int | Sequence[int]) -> GridPartition:
        """Builds the grid over a bounded observation spec (its last dimension is the state)."""
        if not isinstance(spec, Bounded):
            raise TypeError(
                f"GridPartition.from_spec needs a Bounded observation spec, got {type(spec).__name__}"
            )
        low = spec.space.low.reshape(-1, spec.shape[-1])[0]
        high = spec.space.high.reshape(-1, spec.shape[-1])[0]
        return cls(low, high, cells_per_dim)

    @property
    def num_cells(self) -> int:
        """``M``, the number of cells."""
        return int(self.cells_per_dim.prod())

    @property
    def diameter(self) -> float:
        """``d_s``, the Euclidean diameter of one cell."""
        return float(torch.linalg.vector_norm(self.width.double()))

    def cell(self, obs: torch.Tensor) -> torch.Tensor:
        """Cell index of each state, shape ``obs.shape[:-1]`` (long)."""
        if obs.ndim == 0 or obs.shape[-1] != self.dim:
            raise ValueError(
                f"observation must end with the partition's dimension {self.dim}, "
                f"got shape {tuple(obs.shape)}"
            )
        no_nan("observation", obs)
        return self._cell(obs)

    def _cell(self, obs: torch.Tensor) -> torch.Tensor:
        """:meth:`cell` without the checks, for callers that have made them (the attack transforms).

        CPU float32/float64 observations go through numpy, whose elementwise subtraction, division
        and floor are the same IEEE operations as torch's, at a fraction of the per-call cost.
        """
        low, width, last, strides, arrays = self._constants_for(obs.device, obs.dtype)
        if arrays is not None and not obs.requires_grad:
            low_np, width_np, last_np, strides_np = arrays
            # Clamped before the integer cast: casting inf or a quotient beyond int64 is undefined
            # (it gives INT64_MIN, cell 0), so the nearest edge cell is chosen in floating point.
            quotient = np.floor((obs.numpy() - low_np) / width_np)
            coords = np.minimum(np.maximum(quotient, 0), last_np).astype(np.int64)
            return torch.from_numpy((coords * strides_np).sum(-1))
        quotient = torch.floor((obs - low) / width)
        coords = torch.minimum(quotient.clamp_min(0), last.to(quotient.dtype)).long()
        return (coords * strides).sum(-1)

    def _constants_for(self, device: torch.device, dtype: torch.dtype) -> tuple:
        """``(low, width, last, strides, arrays)`` for observations on ``device`` of ``dtype``.

        ``low`` and ``width`` in ``dtype``, ``last`` (the last grid coordinate per dimension) and
        ``strides`` as longs, all on ``device``; ``arrays`` the same four as numpy arrays for CPU
        float32 and float64 observations (``None`` otherwise). Made once per device and dtype.
        """
        key = (device, dtype)
        constants = self._constants.get(key)
        if constants is None:
            tensors = (
                self.low.to(device, dtype),
                self.width.to(device, dtype),
                self.cells_per_dim.to(device) - 1,
                self._strides.to(device),
            )
            numpy_path = device.type == "cpu" and dtype in (torch.float32, torch.float64)
            arrays = tuple(t.numpy() for t in tensors) if numpy_path else None
            constants = self._constants[key] = (*tensors, arrays)
        return constants

    def _cell_one(self, row: list[float], dtype: torch.dtype) -> int | None:
        """The cell of one state given as Python numbers (of dtype ``dtype``), or ``None``.

        The same IEEE operations as :meth:`_cell`: for float64 they are Python's; for float32 each
        subtraction and division is done in float64 and rounded to float32, which gives the
        correctly rounded float32 result (float64 has more than twice float32's precision, so the
        double rounding cannot differ). ``None`` (use :meth:`_cell`) for other dtypes and for
        values that are not finite or do not fit a float32 (:meth:`_cell` puts those in the nearest
        edge cell too).
        """
        constants = self._row_constants.get(dtype)
        if constants is None:
            if dtype not in (torch.float32, torch.float64):
                return None
            constants = self._row_constants[dtype] = tuple(
                zip(
                    self.low.to(dtype).tolist(),
                    self.width.to(dtype).tolist(),
                    (self.cells_per_dim - 1).tolist(),
                    self._strides.tolist(),
                )
            )
        single = dtype == torch.float32
        index = 0
        try:
            for value, (low, width, last, stride) in zip(row, constants):
                if single:
                    offset = _F32.unpack(_F32.pack(value - low))[0]
                    quotient = _F32.unpack(_F32.pack(offset / width))[0]
                else:
                    quotient = (value - low) / width
                if not math.isfinite(quotient):
                    return None
                coord = math.floor(quotient)
                index += (0 if coord < 0 else last if coord > last else coord) * stride
        except (OverflowError, TypeError):
            return None
        return index


_F32 = struct.Struct("f")
