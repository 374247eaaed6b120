"""GridPartition: docs/algorithm.md's uniform grid (first dimension most significant, edges clamped)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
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


@settings(max_examples=200, deadline=None)
@given(
    data=st.data(),
    dim=st.integers(1, 3),
    cells=st.integers(1, 9),
    double=st.booleans(),
)
def test_partition_one_state_path_matches_the_tensor_paths(data, dim, cells, double):
    """_cell_one (Python numbers, used by the attacks for one env) gives the tensor paths' cell.

    States are drawn on and a few ulps around the grid lines, inside and outside the box, where a
    float32 rounding difference would move a state to the neighbouring cell.
    """
    dtype = torch.float64 if double else torch.float32
    np_dtype = np.float64 if double else np.float32
    bounds = st.floats(-10.0, 10.0, allow_nan=False, width=32)
    low = data.draw(st.lists(bounds, min_size=dim, max_size=dim))
    size = data.draw(st.lists(st.floats(0.125, 20.0, width=32), min_size=dim, max_size=dim))
    grid = GridPartition(low, [a + b for a, b in zip(low, size)], cells_per_dim=cells)
    width = grid.width.to(dtype).numpy()
    row = []
    for i in range(dim):
        line = np_dtype(
            grid.low.to(dtype).numpy()[i] + data.draw(st.integers(-2, cells + 2)) * width[i]
        )
        for _ in range(data.draw(st.integers(-3, 3)) % 7):
            line = np.nextafter(line, np_dtype(np.inf if data.draw(st.booleans()) else -np.inf))
        row.append(float(line))
    obs = torch.tensor([row], dtype=dtype)
    expected = int(grid.cell(obs)[0])
    assert grid._cell_one(obs.tolist()[0], dtype) == expected
    torch_path = grid._cell(obs.clone().requires_grad_())  # the torch (non-numpy) branch
    assert int(torch_path[0]) == expected


def test_partition_one_state_path_declines_what_it_cannot_compute_exactly():
    """Non-finite states, states beyond float32's range and other dtypes go to the tensor path."""
    grid = GridPartition([0.0], [1.0], cells_per_dim=4)
    assert grid._cell_one([math.inf], torch.float32) is None
    assert grid._cell_one([1e39], torch.float32) is None
    assert grid._cell_one([0.5], torch.float16) is None
    assert grid._cell_one([0.5], torch.float64) == 2
