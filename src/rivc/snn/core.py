"""SNN data (θs of SPEC §1) and its file format.

An :class:`SNN` is plain data: per layer the weights on the chip's integer grid, the grid size,
and the network-wide σ, neuron variant and timesteps. Thresholds and scales are derived, not
stored, so they cannot disagree with the weights:

- Layer 1 receives the observation ``x`` (times ``input_scale``, and with a constant 1 appended
  when ``input_bias``) as a constant current every step,
  ``c = (W_1/n_1)·x`` in QNN units, and fires against ``ϑ_1 = 1``.
- Layer l ≥ 2 is simulated in its grid's integer units: current ``σ·W_l·s_{l−1}(t)`` with the
  integer weights ``W_l = n_l·Q(W_l)``, threshold ``ϑ_l = n_l`` (1 in QNN units).
- The output layer accumulates and decodes to the QNN's units:
  ``P_s = (σ/n_L)·(W_L·Σ_t s_{L−1}(t)) / timesteps``.

File format (``.safetensors``): tensors ``layers.<i>.weight`` (integers on a grid: int8 when
the grid fits, ``n ≤ 127``, i.e. k ≤ 7 bits, int32 otherwise; float32
for float weights) and the header metadata ``{"format": "rivc-snn", "format_version": "1",
"snn": <JSON of everything else>}``. No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor

NEURONS = ("paper", "rate-exact")
"""``paper``: fire when ``v > ϑ``, reset to 0, ``v(0) = 0`` (paper Eq. 17).
``rate-exact``: fire when ``v ≥ ϑ``, reset by subtraction, ``v(0) = ϑ/2``."""

FORMAT = "rivc-snn"
FORMAT_VERSION = "1"


def check_neuron(neuron: str) -> str:
    if neuron not in NEURONS:
        raise ValueError(f"neuron must be one of {NEURONS}, got {neuron!r}")
    return neuron


@dataclass(frozen=True)
class SNNLayer:
    """One layer of θs: integer-valued weights on a grid of ``grid`` steps (1 = float weights)."""

    kind: str
    """``linear`` (weight ``[out, in]``) or ``conv`` (weight ``[out, in, k, k]``)."""
    weight: Tensor
    grid: int
    stride: int = 1
    padding: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("linear", "conv"):
            raise ValueError(f"layer kind must be 'linear' or 'conv', got {self.kind!r}")
        want = 2 if self.kind == "linear" else 4
        if self.weight.dim() != want:
            raise ValueError(f"{self.kind} weight must have {want} dims, got {self.weight.dim()}")
        if not isinstance(self.grid, int) or self.grid < 1:
            raise ValueError(f"grid must be a positive integer, got {self.grid!r}")
        if not torch.isfinite(self.weight).all():
            raise ValueError("SNN weights must be finite")
        if self.grid > 1 and not torch.equal(self.weight, self.weight.round()):
            raise ValueError("weights on a grid must be integers")
        if self.grid > 1 and self.weight.abs().max() > self.grid:
            raise ValueError(f"grid weights must lie in [-{self.grid}, {self.grid}]")

    @property
    def fan_in(self) -> int:
        return self.weight[0].numel()


@dataclass(frozen=True)
class SNN:
    """An integrate-and-fire SNN policy; ``snn(obs[N, ...]) -> P_s[N, A]``."""

    layers: tuple[SNNLayer, ...]
    sigma: float
    neuron: str
    timesteps: int
    profile: str = "ideal"
    input_scale: float = 1.0
    """The observation is multiplied by this before layer 1 (1/255 for uint8 frames)."""
    input_bias: bool = False
    """Layer 1 reads one more input fixed at 1 (a first-layer bias as an input neuron)."""
    meta: dict = field(default_factory=dict, compare=False)
    """Free-form JSON-able facts (bits of the QNN, observation shape, ...)."""

    def __post_init__(self) -> None:
        check_neuron(self.neuron)
        if len(self.layers) < 2:
            raise ValueError("an SNN needs at least one hidden layer and an output layer")
        if not isinstance(self.timesteps, int) or self.timesteps < 1:
            raise ValueError(f"timesteps must be a positive integer, got {self.timesteps!r}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma!r}")
        if not self.input_scale > 0:
            raise ValueError(f"input_scale must be > 0, got {self.input_scale!r}")

    @property
    def n_actions(self) -> int:
        return self.layers[-1].weight.shape[0]

    @property
    def thresholds(self) -> tuple[float, ...]:
        """ϑ_l of each hidden layer in the units it is simulated in (1, then n_l)."""
        return (1.0,) + tuple(float(layer.grid) for layer in self.layers[1:-1])

    def __call__(self, obs: Tensor) -> Tensor:
        from rivc.snn.simulate import simulate

        return simulate(self, obs).p

    def spike_counts(self, obs: Tensor) -> list[Tensor]:
        """Spike count of every hidden neuron over the timesteps, layer by layer."""
        from rivc.snn.simulate import simulate

        return simulate(self, obs).counts

    # -- serialization -------------------------------------------------------------------
    def _parts(self) -> tuple[dict[str, Tensor], dict]:
        tensors = {}
        specs = []
        for i, layer in enumerate(self.layers):
            w = layer.weight.detach().cpu()
            tensors[f"layers.{i}.weight"] = (
                w.to(torch.float32) if layer.grid == 1
                else w.to(torch.int8 if layer.grid <= 127 else torch.int32)
            ).contiguous()
            specs.append(
                {"kind": layer.kind, "grid": layer.grid, "stride": layer.stride,
                 "padding": layer.padding}
            )
        spec = {
            "layers": specs,
            "sigma": self.sigma,
            "neuron": self.neuron,
            "timesteps": self.timesteps,
            "profile": self.profile,
            "input_scale": self.input_scale,
            "input_bias": self.input_bias,
            "meta": self.meta,
        }
        return tensors, spec

    def to_bytes(self) -> bytes:
        tensors, spec = self._parts()
        metadata = {"format": FORMAT, "format_version": FORMAT_VERSION,
                    "snn": json.dumps(spec, sort_keys=True)}
        return st_save(tensors, metadata=metadata)

    @classmethod
    def from_bytes(cls, data: bytes) -> SNN:
        metadata = read_safetensors_metadata(data)
        if metadata.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} file (format={metadata.get('format')!r})")
        if metadata.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"unsupported {FORMAT} format_version {metadata.get('format_version')!r}; "
                f"this rivc reads {FORMAT_VERSION!r}"
            )
        spec = json.loads(metadata["snn"])
        tensors = st_load(data)
        layers = tuple(
            SNNLayer(
                kind=s["kind"],
                weight=tensors[f"layers.{i}.weight"].to(torch.float32),
                grid=int(s["grid"]),
                stride=int(s["stride"]),
                padding=int(s["padding"]),
            )
            for i, s in enumerate(spec["layers"])
        )
        return cls(
            layers=layers,
            sigma=float(spec["sigma"]),
            neuron=spec["neuron"],
            timesteps=int(spec["timesteps"]),
            profile=spec["profile"],
            input_scale=float(spec.get("input_scale", 1.0)),
            input_bias=bool(spec.get("input_bias", False)),
            meta=spec.get("meta", {}),
        )

    def save(self, path: str | Path) -> Path:
        from rivc.io import atomic_write_bytes

        return atomic_write_bytes(Path(path), self.to_bytes())

    @classmethod
    def load(cls, path: str | Path) -> SNN:
        return cls.from_bytes(Path(path).read_bytes())

    def content_hash(self) -> str:
        """SHA-256 of the canonical content (sorted JSON of the spec, then each weight's dtype,
        shape and bytes in layer order): the identity of a policy artifact. Independent of the
        order safetensors writes its header in."""
        tensors, spec = self._parts()
        h = hashlib.sha256(json.dumps(spec, sort_keys=True).encode())
        for name, t in tensors.items():
            h.update(f"{name}:{t.dtype}:{list(t.shape)}".encode())
            h.update(t.numpy().tobytes())
        return h.hexdigest()


def read_safetensors_metadata(data: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors byte string (8-byte little-endian header length,
    then a JSON header), with a clear error for truncated or malformed input."""
    if len(data) < 8:
        raise ValueError("truncated safetensors data (shorter than its 8-byte header length)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise ValueError(f"truncated safetensors data: header says {n} bytes, {len(data) - 8} left")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"malformed safetensors header: {e}") from None
    meta = header.get("__metadata__", {}) if isinstance(header, dict) else {}
    return meta if isinstance(meta, dict) else {}
