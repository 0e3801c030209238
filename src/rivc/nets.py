"""Bias-free quantized networks (SPEC §2, §6): the QNN whose θf the learner trains.

Layer ``l`` computes ``x_l = ReLU^q( Q(W_l) · x_{l−1} )`` for the hidden layers and
``P = Q(W_L) · x_{L−1}`` (linear, no activation) at the output (paper Eq. 10). The first layer
reads the observation unquantized.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rivc.quant import QConv2d, QLinear, check_bits, relu_q

ACTIVATIONS = ("relu_q", "relu")
"""``relu_q``: ReLU^q of SPEC §2 (σ·clip for k = 32); ``relu``: plain max(0, x) (fp32 baselines)."""


class QNet(nn.Module):
    """A chain of bias-free :class:`QLinear` / :class:`QConv2d` layers.

    ``parameters()`` are exactly the fp32 weights θf, layer by layer. Convolutions come first;
    their output is flattened before the first fully connected layer.
    """

    def __init__(
        self,
        layers: list[QLinear | QConv2d],
        *,
        bits: int,
        sigma: float = 1.0,
        activation: str = "relu_q",
    ) -> None:
        super().__init__()
        if not layers:
            raise ValueError("a QNet needs at least one layer")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
        relu_q(torch.zeros(1), check_bits(bits), sigma)  # validates sigma
        self.layers = nn.ModuleList(layers)
        self.bits = bits
        self.sigma = float(sigma)
        self.activation = activation

    def act(self, z: Tensor) -> Tensor:
        """The hidden-layer activation applied to a pre-activation ``z``."""
        if self.activation == "relu":
            return torch.relu(z)
        return relu_q(z, self.bits, self.sigma)

    def forward(
        self, x: Tensor, *, noise: bool = False, generator: torch.Generator | None = None
    ) -> Tensor:
        """``P(s, ·; θq)``; ``noise=True`` uses the update-step weights of Eq. 13."""
        return self.pre_activations(x, noise=noise, generator=generator)[-1]

    def pre_activations(
        self, x: Tensor, *, noise: bool = False, generator: torch.Generator | None = None
    ) -> list[Tensor]:
        """Every layer's pre-activation ``Q(W_l)·x_{l−1}``; the last one is P."""
        zs = []
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if isinstance(layer, QLinear) and x.dim() > 2:
                x = x.flatten(1)
            z = layer(x, noise=noise, generator=generator)
            zs.append(z)
            if i < last:
                x = self.act(z)
        return zs


def mlp(
    in_dim: int,
    hidden: tuple[int, ...],
    n_actions: int,
    *,
    bits: int,
    sigma: float = 1.0,
    activation: str = "relu_q",
) -> QNet:
    """The bias-free quantized MLP ``in_dim → hidden... → n_actions``.

    CartPole in the paper: 4 → 256 → 256 → 2. See :func:`equal_output_rows` for the output
    layer's initialization.
    """
    dims = [in_dim, *hidden, n_actions]
    layers = [
        QLinear(in_features=i, out_features=o, bits=bits) for i, o in zip(dims[:-1], dims[1:])
    ]
    return equal_output_rows(QNet(layers, bits=bits, sigma=sigma, activation=activation))


@torch.no_grad()
def equal_output_rows(net: QNet) -> QNet:
    """Start every action's output row from the same weights, so the first policy is uniform.

    The quantizer is scale-invariant (``Q`` divides by ``max|tanh W|``), so the output layer
    cannot be initialized "small": a random one gives P gaps of several units between actions
    and ``softmax(β·P)`` with β = 1 then takes one action almost always — some seeds never try
    the other and never learn. With equal rows ``P(s, a)`` is the same for every ``a`` at the
    start; the gradient of the taken action's row breaks the symmetry at once.
    """
    w = net.layers[-1].weight
    w.copy_(w[:1].expand_as(w))
    return net
