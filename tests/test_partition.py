"""GridPartition: the spec's uniform grid (first dimension most significant, edges clamped)."""

import math

import pytest
import torch
from torchrl.data import Bounded, Unbounded

from torchrl_lcbt import GridPartition


def test_partition_cell_index_is_row_major_and_clamped():
    """b_i = clamp(floor((s_i - low_i) / width_i), 0, n - 1); index sum_i b_i n^(dim-1-i)."""
    grid = GridPartition([0.0, -1.0], [8.0, 1.0], cells_per_dim=[4, 2])
    obs = torch.tensor(
        [[0.0, -1.0], [1.99, 0.5], [2.0, -0.5], [8.0, 1.0], [-5.0, 3.0], [7.9, -0.01]]
    )
    assert grid.cell(obs).tolist() == [0, 1, 2, 7, 1, 6]
    assert grid.num_cells == 8


def test_partition_covers_env3_with_59049_cells():
    """Env 3's grid: 9 cells per dimension over [0, 8]^5, M = 59049, every index reachable."""
    grid = GridPartition([0.0] * 5, [8.0] * 5, 9)
    assert grid.num_cells == 59049
    assert grid.diameter == pytest.approx(math.sqrt(5) * 8 / 9)
    corners = torch.tensor([[0.0] * 5, [8.0] * 5])
    assert grid.cell(corners).tolist() == [0, 59048]


def test_partition_from_a_bounded_spec():
    """from_spec reads the box of a (possibly batched) Bounded observation spec."""
    grid = GridPartition.from_spec(Bounded(-1.0, 1.0, shape=(3, 1)), 16)
    assert grid.num_cells == 16 and grid.cell(torch.tensor([[0.0]])).item() == 8
    with pytest.raises(TypeError, match="needs a Bounded observation spec, got Unbounded"):
        GridPartition.from_spec(Unbounded(shape=(1,)), 4)


def test_partition_rejects_bad_input():
    """Wrong observation dimension, NaN states and bad grids raise with the expected values."""
    grid = GridPartition([0.0, 0.0], [1.0, 1.0], 3)
    with pytest.raises(ValueError, match="partition's dimension 2, got shape \\(4, 3\\)"):
        grid.cell(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="observation contains NaN"):
        grid.cell(torch.tensor([[0.0, math.nan]]))
    with pytest.raises(ValueError, match="cells_per_dim must be a positive integer, got 0"):
        GridPartition([0.0], [1.0], 0)
    with pytest.raises(ValueError, match="one entry per observation dimension \\(2\\), got 3"):
        GridPartition([0.0, 0.0], [1.0, 1.0], [2, 2, 2])
