"""What the first layer reads: the observation, scaled, with an optional constant input.

The QNN (learner), its SNN and the FPNN runtime (edge) all call :func:`prepare_input`, so they
see the same float32 values.
"""

from __future__ import annotations

import torch
from torch import Tensor


def prepare_input(x: Tensor, *, scale: float = 1.0, constant: bool = False) -> Tensor:
    """``x·scale`` (e.g. 1/255 for uint8 camera frames), then, with ``constant``, one more input
    fixed at 1 (:func:`append_constant_input`)."""
    x = x.to(torch.float32)
    if scale != 1.0:
        x = x * scale
    return append_constant_input(x) if constant else x


def append_constant_input(x: Tensor) -> Tensor:
    """``x`` with one more input that is always 1: a feature ``[N, D] → [N, D+1]``, or a
    channel of ones ``[N, C, H, W] → [N, C+1, H, W]``.

    A first-layer bias realized as an input neuron: its weight column is the bias, and it
    converts to an SNN exactly (the first layer's current is constant anyway). Used by the
    methods whose network may have a bias (``Method.input_bias``); the chip methods stay
    bias-free.
    """
    if x.dim() in (2, 4):
        return torch.cat([x, torch.ones_like(x[:, :1])], dim=1)
    raise ValueError(f"a constant input needs [N, D] or [N, C, H, W] inputs, got {tuple(x.shape)}")
