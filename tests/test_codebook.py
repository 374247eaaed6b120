"""CodebookPartition: M cells whatever the state's dimension, nearest-centroid cells, measured diameter."""

import pytest
import torch
from drift_env import DriftEnv
from test_lcbt_attack import push_away, target_policy
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_lcbt import LCBT, CodebookPartition, LCBTAttack, TargetActionSet


def blobs(dim, count=4, per=100, spread=0.1, seed=0):
    generator = torch.Generator().manual_seed(seed)
    centers = torch.arange(count, dtype=torch.float64).unsqueeze(-1) * 3.0 * torch.ones(dim)
    points = centers.repeat_interleave(per, 0)
    return points + spread * torch.randn(count * per, dim, generator=generator, dtype=torch.float64)


@pytest.mark.parametrize("dim", [1, 5, 17, 100])
def test_codebook_keeps_num_cells_fixed_and_recovers_separated_clusters(dim):
    """M is the requested number of cells for any dimension; well-separated blobs get one cell each."""
    data = blobs(dim)
    codebook = CodebookPartition.fit(data, num_cells=4, seed=0)
    assert codebook.num_cells == 4 and codebook.dim == dim
    cells = codebook.cell(data).reshape(4, 100)
    assert all(len(set(row.tolist())) == 1 for row in cells)
    assert len(set(cells[:, 0].tolist())) == 4


def test_codebook_diameter_bounds_every_cell_of_the_fitting_data():
    """The measured diameter is at least the largest distance between two points of one cell."""
    data = blobs(3, spread=0.5, seed=1)
    codebook = CodebookPartition.fit(data, num_cells=6, seed=0)
    cells = codebook.cell(data)
    widest = max(
        float(torch.cdist(data[cells == m], data[cells == m]).max())
        for m in range(6)
        if (cells == m).sum() > 1
    )
    assert widest <= codebook.diameter


def test_codebook_cell_is_the_nearest_centroid_with_ties_to_the_lowest_index():
    """cell(s) is argmin_m ||s - c_m|| in any batch shape; equidistant states go to the lower index."""
    codebook = CodebookPartition(torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]))
    obs = torch.tensor([[[1.0, 0.0], [1.9, 0.1]], [[0.1, 1.7], [5.0, 5.0]]])
    assert codebook.cell(obs).tolist() == [[0, 1], [2, 1]]
    assert codebook.cell(torch.tensor([1.0, 1.0])).item() == 0  # equidistant to all three


def test_codebook_fit_is_deterministic_in_its_seed():
    """The same data and seed give the same codebook."""
    data = blobs(5, spread=1.0)
    first = CodebookPartition.fit(data, 7, seed=3)
    second = CodebookPartition.fit(data, 7, seed=3)
    assert torch.equal(first.centroids, second.centroids)
    assert first.diameter == second.diameter


def test_codebook_serves_lcbt_attack_in_an_env():
    """LCBTAttack runs with a codebook partition: records carry the codebook's cells."""
    codebook = CodebookPartition.fit(torch.linspace(0, 1, 50).unsqueeze(-1), num_cells=3)
    lcbt = LCBT([-1.0], [1.0], horizon=10, num_cells=3, cell_diameter=codebook.diameter)
    env = TransformedEnv(
        DriftEnv([10]), LCBTAttack(lcbt, codebook, TargetActionSet(target_policy, 0.2))
    )
    check_env_specs(env)
    data = env.rollout(10, push_away)
    assert torch.equal(data["next", "attack", "cell"], codebook.cell(data["observation"]))
    assert env.transform.lcbt.episodes == 1


def test_codebook_rejects_bad_input():
    """Misshapen centroids or data, too few observations and NaN are refused, named."""
    with pytest.raises(
        ValueError, match="centroids must have shape \\[num_cells, dim\\], got \\(3,\\)"
    ):
        CodebookPartition(torch.zeros(3))
    with pytest.raises(ValueError, match="at least num_cells=5 observations, got 3"):
        CodebookPartition.fit(torch.zeros(3, 2), 5)
    with pytest.raises(ValueError, match="observations contains NaN"):
        CodebookPartition.fit(torch.full((6, 2), float("nan")), 2)
    codebook = CodebookPartition(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="dimension 4, got shape \\(2, 3\\)"):
        codebook.cell(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="num_cells must be a positive integer, got 0"):
        CodebookPartition.fit(torch.zeros(3, 2), 0)
