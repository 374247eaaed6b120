"""The compiled LCBT engine: flat state arrays, numba kernels, and their (de)serialisation.

Imported only when ``LCBT(engine="compiled")`` (or ``"auto"`` with numba installed) builds one; it
needs numba (``pip install "torchrl-lcbt[fast]"``).
"""

from torchrl_lcbt.algorithm.compiled.lcbt import CompiledLCBT

__all__ = ["CompiledLCBT"]
