"""Argument checks shared by the library: each error names the argument, what was expected and what came."""

from __future__ import annotations

import math

import torch


def as_box(name: str, value, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A 1-D finite float tensor (a corner of a box)."""
    tensor = torch.as_tensor(value, dtype=dtype)
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.get_default_dtype())
    if tensor.ndim == 0:
        tensor = tensor.reshape(1)
    if tensor.ndim != 1:
        raise ValueError(f"{name} must be a 1-D tensor, got shape {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} must be finite, got {tensor.tolist()}")
    return tensor


def check_box(low: torch.Tensor, high: torch.Tensor, what: str) -> None:
    if low.shape != high.shape:
        raise ValueError(
            f"low and high of the {what} must have the same shape, got {tuple(low.shape)} "
            f"and {tuple(high.shape)}"
        )
    if not (low < high).all():
        raise ValueError(
            f"low must be strictly below high in every dimension of the {what}, got low={low.tolist()} "
            f"high={high.tolist()}"
        )


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def positive_float(name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def nonnegative_float(name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return value


def open_unit(name: str, value) -> float:
    value = float(value)
    if not 0 < value < 1:
        raise ValueError(f"{name} must lie in (0, 1), got {value!r}")
    return value


def no_nan(name: str, tensor: torch.Tensor) -> None:
    # The sum is NaN whenever an element is (and otherwise only for inf - inf): one reduction
    # screens the tensor, the exact test runs only when the sum is NaN.
    if not tensor.is_floating_point():
        return
    total = tensor.sum()
    if math.isnan(total.detach() if total.requires_grad else total) and bool(
        torch.isnan(tensor).any()
    ):
        raise ValueError(f"{name} contains NaN: {tensor}")
