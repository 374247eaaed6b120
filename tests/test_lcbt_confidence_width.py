"""LCBT's confidence_width option scales beta in the bounds and the expansion rule, and only there."""

import math

import pytest
import torch

from torchrl_lcbt import LCBT


def one_episode(lcbt):
    lcbt.update_episode(
        cell=torch.tensor([0, 1]),
        node=torch.tensor([1, 2]),
        reward=torch.tensor([0.5, 1.0], dtype=torch.float64),
        attacked=torch.tensor([True, True]),
    )
    return lcbt


@pytest.mark.parametrize("width", [0.1, 0.5, 2.0])
def test_lcbt_confidence_width_scales_beta_in_the_lower_bound(width):
    """L = Q_hat - c beta_h(T) - L_s d_s - nu1 rho^D, the same Q_hat and tree as the default."""
    default = one_episode(
        LCBT([-1.0], [1.0], horizon=2, num_cells=2, cell_diameter=0.0, engine="python")
    )
    scaled = one_episode(
        LCBT(
            [-1.0],
            [1.0],
            horizon=2,
            num_cells=2,
            cell_diameter=0.0,
            confidence_width=width,
            engine="python",
        )
    )
    size = 2.0 * 2.0**-1  # nu1 rho^D at D = 1
    for lcbt, scale in ((default, 1.0), (scaled, width)):
        lower, _ = lcbt.bounds(0, 0)
        # h = 1, T = 1, k = 1, with the node count as it stands (a narrow width expands sooner).
        beta = 2 / math.sqrt(2) * math.sqrt(math.log(2 * 2 * 1 * lcbt.num_nodes / 0.05))
        # Q_hat = 0.5: step 2 was attacked, so its reward does not continue step 1's return.
        assert lower[1].item() == pytest.approx(0.5 - scale * beta - size, rel=1e-12)
    assert default.num_nodes == 6


def test_lcbt_confidence_width_expands_earlier_when_narrower():
    """A narrower width meets nu1 rho^D >= c beta_h(T) after fewer visits: the trees grow sooner."""
    sizes = {}
    for width in (1.0, 0.05):
        lcbt = LCBT(
            [-1.0],
            [1.0],
            horizon=1,
            num_cells=1,
            cell_diameter=0.0,
            confidence_width=width,
            engine="python",
        )
        for _ in range(20):
            node, _ = lcbt.select(torch.tensor([0]), torch.tensor([0]))
            lcbt.update_episode(
                torch.tensor([0]),
                node,
                torch.tensor([0.0], dtype=torch.float64),
                torch.tensor([True]),
            )
        sizes[width] = lcbt.num_nodes
    assert sizes[0.05] > sizes[1.0] > 3


def test_lcbt_confidence_width_engines_and_checks():
    """auto picks the Python engine for c != 1, compiled refuses it, and c <= 0 is refused."""
    pytest.importorskip("numba")
    assert (
        LCBT([-1.0], [1.0], horizon=2, num_cells=2, cell_diameter=0.0, confidence_width=0.5).engine
        == "python"
    )
    assert LCBT([-1.0], [1.0], horizon=2, num_cells=2, cell_diameter=0.0).engine == "compiled"
    with pytest.raises(ValueError, match="implements confidence_width=1 only, got 0.5"):
        LCBT(
            [-1.0],
            [1.0],
            horizon=2,
            num_cells=2,
            cell_diameter=0.0,
            confidence_width=0.5,
            engine="compiled",
        )
    with pytest.raises(ValueError, match="confidence_width must be > 0, got 0.0"):
        LCBT(
            [-1.0],
            [1.0],
            horizon=2,
            num_cells=2,
            cell_diameter=0.0,
            confidence_width=0.0,
            engine="python",
        )
