"""Conversion θq → θs (SPEC §4): a pure function from a quantized network to SNN data."""

from __future__ import annotations

import torch
from torch import Tensor

from rivc.nets import QNet
from rivc.quant import FLOAT_BITS, QConv2d, grid_steps, weight_levels
from rivc.snn.chips import MAX_DEFAULT_TIMESTEP_BITS, get_profile
from rivc.snn.core import SNN, SNNLayer, check_neuron


def _grid_weight(w: Tensor, bits: int) -> tuple[Tensor, int]:
    """Integer weights ``n·Q(w) = 2j − n`` on a k-bit grid, or the float weights for k = 32."""
    if bits >= FLOAT_BITS:
        return w.detach().to(torch.float32).clone(), 1
    n = grid_steps(bits)
    with torch.no_grad():
        return (2 * weight_levels(w.detach(), bits) - n).to(torch.float32), n


def default_timesteps(activation_bits: int) -> int:
    """``2^k − 1`` for the activation bits, capped at ``2^8 − 1``."""
    return 2 ** min(activation_bits, MAX_DEFAULT_TIMESTEP_BITS) - 1


def convert(
    qnet: QNet,
    *,
    profile: str = "ideal",
    neuron: str = "rate-exact",
    timesteps: int | None = None,
) -> SNN:
    """Convert a bias-free quantized network to an integrate-and-fire SNN.

    Every layer's weights go onto the chip's integer grid: the QNN's own ``n·Q(W)`` when the
    profile allows the QNN's bits, otherwise ``θf`` re-quantized with the chip's bits (SPEC §4).
    Thresholds follow from the grid (``ϑ_1 = 1``, ``ϑ_l = n_l`` in integer units; see
    :mod:`rivc.snn.core`); nothing is tuned. ``timesteps`` defaults to ``2^k − 1`` for the
    activation bits (the QNN's, or fewer if the chip has fewer; at most 255).
    """
    if not isinstance(qnet, QNet):
        raise TypeError(f"convert() needs a rivc.nets.QNet, got {type(qnet).__name__}")
    if qnet.activation != "relu_q":
        raise ValueError(
            "convert() maps the clipped ReLU^q of a QNN; a plain-ReLU network needs "
            "data-based normalization first (activation was "
            f"{qnet.activation!r})"
        )
    chip = get_profile(profile)
    check_neuron(neuron)
    if timesteps is not None and (not isinstance(timesteps, int) or timesteps < 1):
        raise ValueError(f"timesteps must be a positive integer or None, got {timesteps!r}")
    layers = []
    for i, layer in enumerate(qnet.layers):
        limit = chip.input_weight_bits if i == 0 else chip.weight_bits
        bits = layer.bits if limit is None else min(layer.bits, limit)
        w, grid = _grid_weight(layer.weight, bits)
        if isinstance(layer, QConv2d):
            layers.append(SNNLayer("conv", w, grid, layer.stride, layer.padding))
        else:
            layers.append(SNNLayer("linear", w, grid))
    act_bits = qnet.bits if chip.activation_bits is None else min(qnet.bits, chip.activation_bits)
    return SNN(
        layers=tuple(layers),
        sigma=qnet.sigma,
        neuron=neuron,
        timesteps=timesteps if timesteps is not None else default_timesteps(act_bits),
        profile=chip.name,
        input_scale=qnet.input_scale,
        input_bias=qnet.input_bias,
        meta={"qnn_bits": qnet.bits},
    )


@torch.no_grad()
def agreement_rate(qnet: QNet, snn: SNN, states: Tensor, *, chunk: int = 4096) -> float:
    """``mean[argmax_a P(s, a; θq) == argmax_a P_s(s, a; θs)]`` over ``states`` (paper Fig. 10)."""
    if len(states) == 0:
        raise ValueError("agreement_rate needs at least one state")
    same = 0
    for start in range(0, len(states), chunk):
        s = states[start : start + chunk].to(torch.float32)
        same += int((qnet(s).argmax(-1) == snn(s).argmax(-1)).sum())
    return same / len(states)
