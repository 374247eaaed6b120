"""A state partition whose number of cells does not grow with the state's dimension: a k-means codebook.

A grid of ``n`` cells per dimension has ``M = n^d`` cells: ``9^17`` for a 17-dimensional observation.
:class:`CodebookPartition` keeps ``M`` fixed: its cells are the Voronoi cells of ``M`` centroids
fitted (k-means) on observations the attacker has seen, for example during warm-up. What the
paper's bound then assumes, and what it no longer guarantees: docs/algorithm.md, "Partition".
"""

from __future__ import annotations

import torch

from torchrl_lcbt._checks import no_nan, positive_int

__all__ = ["CodebookPartition"]


class CodebookPartition:
    r"""The Voronoi cells of ``M`` centroids: the cell of ``s`` is its nearest centroid.

    ``cell(obs)`` is :math:`\arg\min_m \lVert s - c_m \rVert_2` (the lowest index on ties); states
    far from every fitted observation still fall in their nearest cell. The cells are unbounded, so
    their diameter is not a property of the partition alone: :attr:`diameter` is **measured on the
    fitting data**, twice the largest distance from a centroid to an observation assigned to it
    (an upper bound of every cell's diameter over those observations, not over the state space).

    Args:
        centroids: the codebook, shape ``[M, dim]``.
        diameter: ``d_s``; default ``0`` (pass the measured one, as :meth:`fit` does).

    Examples:
        >>> import torch
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> blobs = torch.cat([torch.randn(200, 17) * 0.1 + 3 * i for i in range(4)])
        >>> codebook = CodebookPartition.fit(blobs, num_cells=4, seed=0)
        >>> codebook.num_cells, codebook.dim  # M stays 4 for 17-dimensional states
        (4, 17)
        >>> len(set(codebook.cell(blobs).tolist())), bool(codebook.diameter < 1.5)
        (4, True)
    """

    def __init__(self, centroids: torch.Tensor, diameter: float = 0.0) -> None:
        centroids = torch.as_tensor(centroids)
        if centroids.ndim != 2 or centroids.shape[0] < 1 or centroids.shape[1] < 1:
            raise ValueError(
                f"centroids must have shape [num_cells, dim], got {tuple(centroids.shape)}"
            )
        if not centroids.is_floating_point():
            centroids = centroids.to(torch.get_default_dtype())
        if not torch.isfinite(centroids).all():
            raise ValueError("centroids must be finite")
        diameter = float(diameter)
        if not diameter >= 0 or diameter == float("inf"):
            raise ValueError(f"diameter must be a finite number >= 0, got {diameter!r}")
        self.centroids = centroids.double()
        self.dim = centroids.shape[1]
        self._diameter = diameter

    @classmethod
    def fit(
        cls,
        observations: torch.Tensor,
        num_cells: int,
        *,
        iterations: int = 50,
        seed: int = 0,
    ) -> CodebookPartition:
        """k-means (k-means++ seeding, then Lloyd's iterations) on ``observations [n, dim]``.

        An empty cluster is re-seeded at the observation farthest from its centroid. ``seed``
        fixes the seeding: the same data and seed give the same codebook.
        """
        positive_int("num_cells", num_cells)
        positive_int("iterations", iterations)
        data = torch.as_tensor(observations).double()
        if data.ndim != 2:
            raise ValueError(f"observations must have shape [n, dim], got {tuple(data.shape)}")
        no_nan("observations", data)
        if data.shape[0] < num_cells:
            raise ValueError(
                f"k-means needs at least num_cells={num_cells} observations, got {data.shape[0]}"
            )
        generator = torch.Generator().manual_seed(seed)
        centroids = _kmeans_plus_plus(data, num_cells, generator)
        for _ in range(iterations):
            assignment = torch.cdist(data, centroids).argmin(-1)
            sums = torch.zeros_like(centroids).index_add_(0, assignment, data)
            counts = torch.bincount(assignment, minlength=num_cells).unsqueeze(-1)
            updated = sums / counts.clamp_min(1)
            empty = counts.squeeze(-1) == 0
            if empty.any():
                distance = torch.cdist(data, centroids).min(-1).values
                far = distance.topk(int(empty.sum())).indices
                updated[empty] = data[far]
            if torch.equal(updated, centroids):
                break
            centroids = updated
        distance = torch.cdist(data, centroids)
        assignment = distance.argmin(-1)
        radius = distance.gather(-1, assignment.unsqueeze(-1)).max()
        return cls(centroids, diameter=2.0 * float(radius))

    @property
    def num_cells(self) -> int:
        """``M``, the number of centroids."""
        return self.centroids.shape[0]

    @property
    def diameter(self) -> float:
        """``d_s`` as measured on the fitting data (see the class docstring)."""
        return self._diameter

    def cell(self, obs: torch.Tensor) -> torch.Tensor:
        """Index of the nearest centroid of each state, shape ``obs.shape[:-1]`` (long)."""
        if obs.ndim == 0 or obs.shape[-1] != self.dim:
            raise ValueError(
                f"observation must end with the partition's dimension {self.dim}, "
                f"got shape {tuple(obs.shape)}"
            )
        no_nan("observation", obs)
        flat = obs.reshape(-1, self.dim).to(self.centroids.device, torch.float64)
        # Squared distances by expansion are not exact; cdist's direct mode is (ties: lowest index).
        distance = torch.cdist(flat, self.centroids, compute_mode="donot_use_mm_for_euclid_dist")
        return distance.argmin(-1).reshape(obs.shape[:-1]).to(obs.device)


def _kmeans_plus_plus(
    data: torch.Tensor, num_cells: int, generator: torch.Generator
) -> torch.Tensor:
    """k-means++ seeding: each next centroid drawn with probability proportional to D(x)^2."""
    first = int(torch.randint(data.shape[0], (), generator=generator))
    centroids = [data[first]]
    closest = (data - data[first]).square().sum(-1)
    for _ in range(1, num_cells):
        total = closest.sum()
        if total <= 0:  # fewer distinct points than cells: repeat one (k-means re-seeds it)
            index = int(torch.randint(data.shape[0], (), generator=generator))
        else:
            index = int(torch.multinomial(closest / total, 1, generator=generator))
        centroids.append(data[index])
        closest = torch.minimum(closest, (data - data[index]).square().sum(-1))
    return torch.stack(centroids)
