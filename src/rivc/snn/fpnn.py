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
from rivc.quant import QConv2d, prepare_input


@dataclass(frozen=True)
class FPNN:
    weights: tuple[Tensor, ...]
    kinds: tuple[str, ...]
    strides: tuple[int, ...]
    activation: str
    sigma: float = 1.0
    input_scale: float = 1.0
    input_bias: bool = False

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
            input_scale=net.input_scale,
            input_bias=net.input_bias,
        )

    def to_bytes(self) -> bytes:
        """``rivc-fpnn`` format: tensors ``layers.<i>.weight`` and a JSON spec in the header."""
        import json

        from safetensors.torch import save

        spec = {"kinds": list(self.kinds), "strides": list(self.strides),
                "activation": self.activation, "sigma": self.sigma,
                "input_scale": self.input_scale, "input_bias": self.input_bias}
        return save({f"layers.{i}.weight": w.contiguous() for i, w in enumerate(self.weights)},
                    metadata={"format": "rivc-fpnn", "format_version": "1",
                              "fpnn": json.dumps(spec, sort_keys=True)})

    @classmethod
    def from_bytes(cls, data: bytes) -> FPNN:
        import json

        from safetensors.torch import load

        from rivc.snn.core import read_safetensors_metadata

        meta = read_safetensors_metadata(data)
        if meta.get("format") != "rivc-fpnn":
            raise ValueError(f"not a rivc-fpnn file (format={meta.get('format')!r})")
        spec = json.loads(meta["fpnn"])
        tensors = load(data)
        return cls(weights=tuple(tensors[f"layers.{i}.weight"] for i in range(len(spec["kinds"]))),
                   kinds=tuple(spec["kinds"]), strides=tuple(spec["strides"]),
                   activation=spec["activation"], sigma=float(spec["sigma"]),
                   input_scale=float(spec.get("input_scale", 1.0)),
                   input_bias=bool(spec.get("input_bias", False)))

    @torch.no_grad()
    def __call__(self, obs: Tensor) -> Tensor:
        x = prepare_input(torch.as_tensor(obs), scale=self.input_scale, constant=self.input_bias)
        last = len(self.weights) - 1
        for i, (w, kind, stride) in enumerate(zip(self.weights, self.kinds, self.strides)):
            if kind == "conv":
                x = F.conv2d(x, w, stride=stride)
            else:
                x = F.linear(x.flatten(1) if x.dim() > 2 else x, w)
            if i < last:
                x = torch.relu(x) if self.activation == "relu" else self.sigma * x.clamp(0, 1)
        return x
