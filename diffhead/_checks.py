"""Input validation shared by the core modules: errors say what was expected and what came."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_tensor(name: str, x: object, shape: Sequence[int | str]) -> torch.Tensor:
    """Check that `x` is a finite floating torch tensor of `shape` and return it.

    `shape` lists one entry per dimension: an int must match exactly, a str (e.g. "B") is free.
    """
    expected = "(" + ", ".join(str(s) for s in shape) + ")"
    if not isinstance(x, torch.Tensor):
        got = type(x).__name__
        raise TypeError(f"{name} must be a torch.Tensor of shape {expected}, got {got}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor of shape {expected}, got {x.dtype}")
    if x.dim() != len(shape) or any(
        isinstance(s, int) and n != s for n, s in zip(x.shape, shape, strict=True)
    ):
        raise ValueError(f"{name} must have shape {expected}, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite, got NaN or inf entries")
    return x
