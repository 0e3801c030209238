"""What an action costs on each target: operation counts, energy per operation, latency.

Shared by ``rivc deploy report`` (:mod:`rivc.deploy.report`) and the chip backends' own rows of
it (:mod:`rivc.learn.backends`). Energy per action is ``ops × energy per op`` (arithmetic only —
memory traffic, which dominates on real hardware, is not in it): an estimate to compare the
targets' arithmetic, not a measurement.
"""

from __future__ import annotations

import statistics
import time

import torch
import torch.nn.functional as F
from torch import Tensor

from rivc.runtime.geometry import conv_hw

ENERGY_PJ = {"fp32_mac": 3.7 + 0.9, "fp32_add": 0.9, "int8_add": 0.03, "int8_mac": 0.2 + 0.03}
"""Energy per operation (pJ), 45 nm CMOS: M. Horowitz, "Computing's energy problem (and what we
can do about it)", ISSCC 2014 — fp32 multiply 3.7 pJ, fp32 add 0.9 pJ, 8-bit integer multiply
0.2 pJ, 8-bit integer add 0.03 pJ."""
ENERGY_SOURCE = ("M. Horowitz, ISSCC 2014, 45 nm: fp32 mult 3.7 pJ, fp32 add 0.9 pJ, int8 mult "
                 "0.2 pJ, int8 add 0.03 pJ (arithmetic only, no memory access)")

def median_latency(fn, obs: Tensor, repeats: int) -> float:
    """Median seconds of ``fn(obs)`` over ``repeats`` calls after 3 warm-up calls."""
    for _ in range(3):
        fn(obs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(obs)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def layer_geometry(layers, obs_shape) -> list[tuple[str, Tensor, int, int, int]]:
    """(kind, weight, stride, padding, number of outputs) of each layer."""
    hw = tuple(obs_shape[1:]) if len(obs_shape) == 3 else None
    out = []
    for kind, w, stride, pad in layers:
        if kind == "conv":
            k = w.shape[-1]
            hw = conv_hw(hw, k, stride, pad)
            out.append((kind, w, stride, pad, w.shape[0] * hw[0] * hw[1]))
        else:
            out.append((kind, w, 1, 0, w.shape[0]))
    return out


def fan_out_ops(kind: str, w: Tensor, stride: int, pad: int, counts: Tensor) -> Tensor:
    """``Σ events × outgoing synapses`` into a layer, per observation, for input event counts
    ``counts[N, ...]``: every event at an input position reaches each output whose receptive
    field holds it (exactly, borders included)."""
    c = counts.to(torch.float64)
    if kind == "linear":
        return c.flatten(1).sum(1) * w.shape[0]
    ones = torch.ones((1, *w.shape[1:]), dtype=torch.float64)
    return F.conv2d(c, ones, stride=stride, padding=pad).flatten(1).sum(1) * w.shape[0]


def report_row(target: str, latency_s: float | None, ops: str, energy_nj: float | None,
         note: str = "", power_mw: float | None = None) -> dict:
    return {"target": target, "latency_ms": None if latency_s is None else latency_s * 1e3,
            "ops": ops, "energy_nj": energy_nj, "power_mw": power_mw, "note": note}


def _snn_layers(snn) -> list:
    return [(la.kind, la.weight, la.stride, la.padding) for la in snn.layers]


def macs(snn, obs_shape) -> int:
    """Multiply-accumulates of one dense forward pass of the network (FPNN / QNN)."""
    return sum(n_out * w[0].numel() for _, w, _, _, n_out in
               layer_geometry(_snn_layers(snn), obs_shape))


def snn_ops(snn, obs: Tensor) -> dict:
    """Per action: layer 1's MACs and the synaptic operations of the later layers (mean over
    ``obs``), from the simulation's spike counts."""
    geo = layer_geometry(_snn_layers(snn), tuple(obs.shape[1:]))
    counts = snn.spike_counts(obs)
    first = geo[0][4] * geo[0][1][0].numel()
    syn = torch.zeros(len(obs), dtype=torch.float64)
    for (kind, w, stride, pad, _), c in zip(geo[1:], counts):
        if kind == "linear" and c.dim() > 2:
            c = c.flatten(1)
        syn += fan_out_ops(kind, w, stride, pad, c)
    return {"input_macs": int(first), "synaptic_ops": float(syn.mean())}
