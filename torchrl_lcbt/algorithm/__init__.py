"""The LCBT algorithm: cover trees over the action box, per-cell statistics, the walks, the engines.

Nothing here knows about TorchRL transforms; :mod:`torchrl_lcbt.attacks` builds the attacks on it.
"""

from torchrl_lcbt.algorithm.cover_tree import CoverTrees
from torchrl_lcbt.algorithm.engine import numba_available
from torchrl_lcbt.algorithm.lcbt import LCBT
from torchrl_lcbt.algorithm.statistics import SparseStatistics

__all__ = ["LCBT", "CoverTrees", "SparseStatistics", "numba_available"]
