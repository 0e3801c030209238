"""Shapes of convolutions: the one place the output size is computed."""

from __future__ import annotations


def conv_hw(hw, kernel, stride: int, padding: int) -> tuple[int, ...]:
    """Spatial size after a convolution: ``(n + 2p − k) // s + 1`` per side, ``kernel`` an int
    (square) or one size per side. It can be ≤ 0 when the input is too small; callers say so."""
    ks = (kernel,) * len(hw) if isinstance(kernel, int) else tuple(kernel)
    return tuple((n + 2 * padding - k) // stride + 1 for n, k in zip(hw, ks))
