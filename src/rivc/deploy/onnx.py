"""ONNX export of the FPNN / QNN: the edge CPU baseline (docs/deploy.md).

:func:`export_onnx` writes one ``.onnx`` file whose graph takes the raw observation batch
``obs`` ``[N, *obs_shape]`` (float32, N dynamic) and returns ``P`` ``[N, A]``:

- an :class:`~rivc.runtime.fpnn.FPNN` as it is (its fp32 weights, ReLU or ``σ·clip(x, 0, 1)``);
- a :class:`~rivc.learn.nets.QNet` as θq at inference: every layer's ``Q(W)`` computed once,
  without noise, by the QNN's own quantizer and baked in as a constant; ``ReLU^q`` as
  ``Clip(0, 1) → Mul(n) → Round → Mul(σ/n)`` (ONNX ``Round`` rounds half to even, as
  :func:`torch.round` does).

Both read the observation as :func:`rivc.runtime.inputs.prepare_input` does: times
``input_scale``; for a net with ``input_bounds`` (flat observations), quantized to
``clip(round(x·L/b), −L, L)/L`` with the same float32 ops; and, with ``input_bias``, one more
input (a channel for images) fixed at 1, zero-padded by a padded first convolution like the
other channels.

The graph is built node by node with ``onnx.helper`` (MatMul, Conv, Flatten, Relu, Clip, Mul,
Round, Div, Concat, Shape, ConstantOfShape; opset 17, IR version 8) rather than traced with
``torch.onnx.export``: the weights are constants and the graph is a straight chain, so
nothing needs tracing. torch's default (dynamo) exporter needs ``onnxscript`` (one more
dependency), the TorchScript one (``dynamo=False``) is deprecated, and either would trace the
QNN's quantizer (custom autograd functions, a Python-side max) instead of baking ``Q(W)``.
The ops are the ones torch runs, in the same order, so ONNX Runtime and torch differ only by
float32 summation order (tests/unit/test_deploy_onnx.py bounds and measures it).

Intermediate tensors have stable names, for debugging and the tests: ``layers.{i}.pre`` (the
pre-activation of layer ``i``) and, for ``ReLU^q`` with k < 32 bits, ``layers.{i}.level`` (its
integer activation level ``round(n·clip(z, 0, 1))`` as float).

The file's ``metadata_props`` hold JSON values: ``format`` (``rivc-onnx``),
``format_version``, ``source`` (``fpnn`` / ``qnn``), ``bits`` (the activation bits, 32 for an
FPNN), ``weight_bits``, ``activation``, ``sigma``, ``input_scale``, ``input_bias``,
``obs_shape``, ``n_actions`` and, for a net that quantizes its input, ``input_bounds`` and
``input_levels``.

onnx and onnxruntime are the ``onnx`` extra, imported only inside the functions that need them
(:func:`rivc.extras.require`).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from rivc.deploy.shapes import check_obs_shape
from rivc.extras import require
from rivc.learn.nets import QNet
from rivc.learn.quant import FLOAT_BITS, QConv2d, QLinear, grid_steps
from rivc.runtime.fpnn import FPNN
from rivc.runtime.geometry import conv_hw

FORMAT = "rivc-onnx"
FORMAT_VERSION = "1"
OPSET = 17
"""ONNX opset of the exported graph (onnx >= 1.12, every onnxruntime of the extra)."""
IR_VERSION = 8
"""The lowest ONNX IR version that carries opset 17, so older runtimes read the file too."""
INPUT = "obs"
OUTPUT = "P"


@dataclass(frozen=True)
class _Layer:
    kind: str  # "linear" | "conv"
    weight: np.ndarray  # float32, [out, in] or [out, in, kh, kw]
    stride: int = 1
    padding: int = 0


@dataclass(frozen=True)
class _Plan:
    """What the graph computes, from either net type."""

    source: str
    layers: tuple[_Layer, ...]
    activation: str
    bits: int
    weight_bits: tuple[int, ...]
    sigma: float
    input_scale: float
    input_bias: bool
    input_bounds: tuple[float, ...] | None = None
    input_levels: int = 15


def _as_array(w: Tensor) -> np.ndarray:
    return np.ascontiguousarray(w.detach().cpu().to(torch.float32).numpy())


def _input_quantization(net) -> dict:
    """``input_bounds`` / ``input_levels`` of nets that quantize their input (none: {})."""
    bounds = getattr(net, "input_bounds", None)
    if bounds is None:
        return {}
    return {"input_bounds": tuple(float(b) for b in bounds),
            "input_levels": int(net.input_levels)}


def _plan(net: FPNN | QNet) -> _Plan:
    """The layers, weights and activation of ``net``; θq for a QNet (``Q(W)``, no noise)."""
    if isinstance(net, FPNN):
        layers = tuple(_Layer(k, _as_array(w), int(s), int(p)) for w, k, s, p in
                       zip(net.weights, net.kinds, net.strides, net.paddings))
        return _Plan("fpnn", layers, net.activation, FLOAT_BITS, (FLOAT_BITS,) * len(layers),
                     float(net.sigma), float(net.input_scale), bool(net.input_bias),
                     **_input_quantization(net))
    if isinstance(net, QNet):
        layers = []
        with torch.no_grad():
            for la in net.layers:
                w = _as_array(la.quantized_weight(noise=False))
                if isinstance(la, QConv2d):
                    layers.append(_Layer("conv", w, la.stride, la.padding))
                elif isinstance(la, QLinear):
                    layers.append(_Layer("linear", w))
                else:
                    raise TypeError(f"a QNet layer must be QLinear or QConv2d, got "
                                    f"{type(la).__name__}")
        return _Plan("qnn", tuple(layers), net.activation, int(net.bits),
                     tuple(int(la.bits) for la in net.layers), float(net.sigma),
                     float(net.input_scale), bool(net.input_bias), **_input_quantization(net))
    raise TypeError(f"export_onnx needs a rivc FPNN (rivc.runtime.fpnn) or QNet "
                    f"(rivc.learn.nets), got {type(net).__name__}")


def _check_obs_shape(obs_shape, plan: _Plan) -> tuple[int, ...]:
    """``obs_shape`` as a tuple of positive ints that the first layer reads, else ValueError."""
    shape = check_obs_shape(obs_shape, input_bias=plan.input_bias)
    if plan.input_bounds is not None and shape != (len(plan.input_bounds),):
        raise ValueError(f"the net quantizes {len(plan.input_bounds)} input features "
                         f"(input_bounds), got obs_shape {shape}")
    feat = (shape[0] + int(plan.input_bias), *shape[1:])
    for i, layer in enumerate(plan.layers):
        feat = _layer_output(feat, layer, i, shape)
    return shape


def _layer_output(feat: tuple[int, ...], layer: _Layer, i: int, obs_shape) -> tuple[int, ...]:
    """The per-sample shape after ``layer``; ValueError naming ``obs_shape`` if it cannot read
    ``feat``."""
    w = layer.weight
    where = f"obs_shape {obs_shape} does not fit layer {i} ({layer.kind}, weight {w.shape})"
    if layer.kind == "linear":
        if math.prod(feat) != w.shape[1]:
            raise ValueError(f"{where}: it gets {math.prod(feat)} inputs")
        return (w.shape[0],)
    if len(feat) != 3 or feat[0] != w.shape[1]:
        raise ValueError(f"{where}: it gets an input of shape {list(feat)}, not [C, H, W] "
                         f"with C = {w.shape[1]}")
    p, s = layer.padding, layer.stride
    hw = conv_hw(feat[1:], tuple(w.shape[2:]), s, p)
    if min(hw) < 1:
        raise ValueError(f"{where}: no pixels are left of a {feat[1]}x{feat[2]} input")
    return (w.shape[0], *hw)


class _Graph:
    """A straight-line ONNX graph under construction: nodes and constant initializers."""

    def __init__(self, onnx) -> None:
        self.onnx = onnx
        self.nodes: list = []
        self.inits: list = []

    def const(self, name: str, value, dtype=np.float32) -> str:
        arr = np.ascontiguousarray(np.asarray(value, dtype=dtype))
        self.inits.append(self.onnx.numpy_helper.from_array(arr, name))
        return name

    def node(self, op: str, inputs: list[str], out: str, **attrs) -> str:
        self.nodes.append(self.onnx.helper.make_node(op, inputs, [out], name=out, **attrs))
        return out


def _append_ones(g: _Graph, x: str, shape: tuple[int, ...]) -> str:
    """``x`` with one more input (channel) fixed at 1 along axis 1, for any batch size."""
    n = g.node("Shape", [x], "input.batch", start=0, end=1)
    rest = g.const("input.ones_dims", [1, *shape[1:]], np.int64)
    dims = g.node("Concat", [n, rest], "input.ones_shape", axis=0)
    one = g.onnx.numpy_helper.from_array(np.ones(1, np.float32), "one")
    ones = g.node("ConstantOfShape", [dims], "input.ones", value=one)
    return g.node("Concat", [x, ones], "input.with_constant", axis=1)


def _quantize_input(g: _Graph, x: str, plan: _Plan) -> str:
    """``clip(round(x·L/b), −L, L)/L`` per feature, in torch's order of float32 ops."""
    lv = float(plan.input_levels)
    x = g.node("Mul", [x, g.const("input.levels", lv)], "input.times_levels")
    x = g.node("Div", [x, g.const("input.bounds", plan.input_bounds)], "input.over_bounds")
    x = g.node("Round", [x], "input.level")
    x = g.node("Clip", [x, g.const("input.level_min", -lv), g.const("input.level_max", lv)],
               "input.level_clipped")
    return g.node("Div", [x, g.const("input.levels_div", lv)], "input.quantized")


def _activation(g: _Graph, z: str, plan: _Plan, i: int) -> str:
    """The hidden activation of layer ``i``, the same ops in the same order as torch's."""
    name = f"layers.{i}"
    if plan.activation == "relu":
        return g.node("Relu", [z], f"{name}.act")
    lo, hi = g.const(f"{name}.clip_min", 0.0), g.const(f"{name}.clip_max", 1.0)
    c = g.node("Clip", [z, lo, hi], f"{name}.clip")
    if plan.bits >= FLOAT_BITS:  # σ·clip(z, 0, 1)
        return g.node("Mul", [c, g.const(f"{name}.sigma", plan.sigma)], f"{name}.act")
    n = grid_steps(plan.bits)  # σ/n · round(n·clip(z, 0, 1))
    scaled = g.node("Mul", [c, g.const(f"{name}.n", float(n))], f"{name}.scaled")
    level = g.node("Round", [scaled], f"{name}.level")
    return g.node("Mul", [level, g.const(f"{name}.step", plan.sigma / n)], f"{name}.act")


def _build_graph(onnx, plan: _Plan, obs_shape: tuple[int, ...]):
    g = _Graph(onnx)
    x, rank = INPUT, 1 + len(obs_shape)
    if plan.input_scale != 1.0:
        x = g.node("Mul", [x, g.const("input.scale", plan.input_scale)], "input.scaled")
    if plan.input_bounds is not None:
        x = _quantize_input(g, x, plan)
    if plan.input_bias:
        x = _append_ones(g, x, obs_shape)
    last = len(plan.layers) - 1
    for i, layer in enumerate(plan.layers):
        w = g.const(f"layers.{i}.weight", layer.weight if layer.kind == "conv" else
                    layer.weight.T)
        out = OUTPUT if i == last else f"layers.{i}.pre"
        if layer.kind == "conv":
            p = layer.padding
            x = g.node("Conv", [x, w], out, kernel_shape=list(layer.weight.shape[2:]),
                       strides=[layer.stride] * 2, pads=[p] * 4)
        else:
            if rank > 2:
                x, rank = g.node("Flatten", [x], f"layers.{i}.flat", axis=1), 2
            x = g.node("MatMul", [x, w], out)
        if i < last:
            x = _activation(g, x, plan, i)
    h = onnx.helper
    inp = h.make_tensor_value_info(INPUT, onnx.TensorProto.FLOAT, ["N", *obs_shape])
    n_actions = int(plan.layers[-1].weight.shape[0])
    outp = h.make_tensor_value_info(OUTPUT, onnx.TensorProto.FLOAT, ["N", n_actions])
    return h.make_graph(g.nodes, f"rivc_{plan.source}", [inp], [outp], initializer=g.inits)


def _metadata(plan: _Plan, obs_shape: tuple[int, ...]) -> dict[str, str]:
    values = {"format": FORMAT, "format_version": FORMAT_VERSION, "source": plan.source,
              "bits": plan.bits, "weight_bits": list(plan.weight_bits),
              "activation": plan.activation, "sigma": plan.sigma,
              "input_scale": plan.input_scale, "input_bias": plan.input_bias,
              "obs_shape": list(obs_shape), "n_actions": int(plan.layers[-1].weight.shape[0])}
    if plan.input_bounds is not None:
        values.update(input_bounds=list(plan.input_bounds), input_levels=plan.input_levels)
    return {k: json.dumps(v) for k, v in values.items()}


def export_onnx(net: FPNN | QNet, path: str | Path, *, obs_shape: tuple[int, ...]) -> Path:
    """Write ``net`` (an FPNN, or a QNet's θq) to the ONNX file ``path``, atomically.

    The graph maps ``obs`` ``[N, *obs_shape]`` (float32 raw observations, N dynamic) to ``P``
    ``[N, A]``; see the module docstring. Raises ``TypeError`` for another net type and
    ``ValueError`` for an ``obs_shape`` the first layer cannot read. Returns the path.
    """
    onnx = require("onnx", "onnx", purpose="ONNX export")
    from rivc import __version__
    from rivc.io import atomic_write_bytes

    plan = _plan(net)
    obs_shape = _check_obs_shape(obs_shape, plan)
    model = onnx.helper.make_model(
        _build_graph(onnx, plan, obs_shape), producer_name="rivc", producer_version=__version__,
        opset_imports=[onnx.helper.make_opsetid("", OPSET)], ir_version=IR_VERSION,
        doc_string=f"rivc {plan.source} policy: obs [N, *obs_shape] -> P [N, A]")
    onnx.helper.set_model_props(model, _metadata(plan, obs_shape))
    onnx.checker.check_model(model, full_check=True)
    return atomic_write_bytes(Path(path), model.SerializeToString())


class OnnxPolicy:
    """An exported policy run by ONNX Runtime on the CPU: ``policy(obs) -> P``.

    ``obs`` is a batch ``[N, *obs_shape]`` (a tensor or array of any real dtype; it is cast to
    float32 as :func:`~rivc.runtime.inputs.prepare_input` does) and ``P`` a float32 tensor
    ``[N, A]``. ``threads`` is ONNX Runtime's intra-op thread count (1: one core, as on an
    edge CPU next to other work). ``metadata`` is the file's metadata, JSON-decoded.
    """

    def __init__(self, path: str | Path, *, threads: int = 1) -> None:
        ort = require("onnxruntime", "onnx", purpose="running an ONNX policy")
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.path = Path(path)
        self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                            providers=["CPUExecutionProvider"])
        raw = self.session.get_modelmeta().custom_metadata_map
        if raw.get("format") != json.dumps(FORMAT):
            raise ValueError(f"{self.path} is not a {FORMAT} file (format "
                             f"{raw.get('format')!r})")
        self.metadata = {k: json.loads(v) for k, v in raw.items()}
        self.obs_shape = tuple(self.metadata["obs_shape"])
        self.n_actions = int(self.metadata["n_actions"])

    def as_input(self, obs) -> np.ndarray:
        """``obs`` as the graph's float32 input, after checking its shape."""
        x = torch.as_tensor(obs)
        if x.dim() != 1 + len(self.obs_shape) or tuple(x.shape[1:]) != self.obs_shape:
            raise ValueError(f"this policy reads observation batches [N, *{list(self.obs_shape)}],"
                             f" got shape {list(x.shape)}")
        return np.ascontiguousarray(x.detach().cpu().to(torch.float32).numpy())

    def run(self, x: np.ndarray) -> np.ndarray:
        """P for an input already prepared by :meth:`as_input`."""
        return self.session.run([OUTPUT], {INPUT: x})[0]

    def __call__(self, obs) -> Tensor:
        return torch.from_numpy(self.run(self.as_input(obs)))


def load_onnx(path: str | Path, *, threads: int = 1) -> OnnxPolicy:
    """The :class:`OnnxPolicy` of an exported file."""
    return OnnxPolicy(path, threads=threads)


def onnx_latency(path: str | Path, obs, repeats: int = 100, *, threads: int = 1) -> float:
    """Median seconds of one ONNX Runtime call at batch 1 (after 3 warm-up calls).

    ``obs`` is one observation ``obs_shape`` or a batch whose first row is used. The input is
    prepared once, so the time is the session's call alone, what an edge loop pays per step.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
    policy = OnnxPolicy(path, threads=threads)
    x = torch.as_tensor(obs)
    x = policy.as_input(x[None] if tuple(x.shape) == policy.obs_shape else x[:1])
    for _ in range(3):
        policy.run(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.run(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
