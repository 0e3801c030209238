"""The fp32 network as a runtime the edge can sample from (FPNN-CVI's behaviour policy).

Plain data: the weight tensors and the activation; ``fpnn(obs) -> P``. The edge runs it
without importing any training code, as it does an :class:`~rivc.snn.core.SNN`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from rivc.nets import QNet
from rivc.quant import QConv2d


@dataclass(frozen=True)
class FPNN:
    weights: tuple[Tensor, ...]
    kinds: tuple[str, ...]
    strides: tuple[int, ...]
    activation: str
    sigma: float = 1.0

    @classmethod
    def from_net(cls, net: QNet) -> FPNN:
        if net.bits < 32:
            raise ValueError("FPNN.from_net needs an fp32 network (bits = 32)")
        return cls(
            weights=tuple(layer.weight.detach().cpu().clone() for layer in net.layers),
            kinds=tuple("conv" if isinstance(la, QConv2d) else "linear" for la in net.layers),
            strides=tuple(getattr(la, "stride", 1) for la in net.layers),
            activation=net.activation,
            sigma=net.sigma,
        )

    @torch.no_grad()
    def __call__(self, obs: Tensor) -> Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32)
        last = len(self.weights) - 1
        for i, (w, kind, stride) in enumerate(zip(self.weights, self.kinds, self.strides)):
            if kind == "conv":
                x = F.conv2d(x, w, stride=stride)
            else:
                x = F.linear(x.flatten(1) if x.dim() > 2 else x, w)
            if i < last:
                x = torch.relu(x) if self.activation == "relu" else self.sigma * x.clamp(0, 1)
        return x
