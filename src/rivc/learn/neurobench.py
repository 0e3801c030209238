"""NeuroBench's metrics of θs, computed by the ``neurobench`` package (the ``neurobench`` extra),
beside rivc's own counts (``rivc deploy report``, docs/deploy.md).

NeuroBench (neurobench 2.3.0) measures a torch model through forward hooks: a pre-hook on
every ``nn.Linear`` / ``nn.Conv{1,2,3}d`` (``SynapticOperations``: for each call, the binarized
input times the binarized weights — one *AC* per non-zero input and non-zero weight when every
input is 0 or ±1, one *MAC* otherwise) and a hook on every activation module, i.e.
``nn.ReLU``, ``nn.Sigmoid`` and, in an :class:`neurobench.models.SNNTorchModel`, every
``snntorch.SpikingNeuron`` (``ActivationSparsity``: zero outputs over all outputs;
``MembraneUpdates``: the neurons whose ``mem`` changed in a call, all of them in the first).
``Footprint`` and ``ConnectionSparsity`` read the parameters (and buffers). An
``SNNTorchModel`` runs the network once per timestep on data ``[N, T, ...]``.

:func:`snn_view` is θs as such a network, one call = one timestep:

- layer 1: ``nn.Linear`` / ``nn.Conv2d`` with the float32 weight ``W_1/n_1`` the simulator
  multiplies, fed the prepared observation (:meth:`InputEncoding.prepare`: scale, levels,
  constant input) at every step, so its output is the constant current ``c``;
- layer l ≥ 2: weight ``σ·W_l`` (integers), against the threshold ``n_l``;
- the readout: weight ``σ·W_L/n_L``, its per-step outputs averaged over the T steps (``P_s``);
- each hidden layer's neurons: :class:`IFNeurons`, a ``snntorch.SpikingNeuron`` with rivc's
  IF rule (``>`` or ``≥``, reset to zero or by subtraction, ``v(0) = v0·ϑ``) and its membrane
  in float64, where ``v0 + t·c − k`` (layer 1) and the integer sums of later layers are exact.

:func:`neurobench_metrics` runs ``neurobench.benchmarks.Benchmark`` on it over observations
(the run's policy states) and checks, in a NeuroBench workload metric of its own
(:func:`_spike_check`), that the spikes NeuroBench's hooks saw are rivc's simulator's:
each hidden layer's spike count of every observation equals ``snn.spike_counts`` (and the
decoded ``P_s`` equals ``snn(obs)`` up to float32 rounding); otherwise it raises.

Where NeuroBench's numbers differ from rivc's own (:data:`NOTES`):

- ``Effective_MACs``: layer 1 runs every timestep here, so NeuroBench counts its products T
  times and only the non-zero ones (non-zero weight × non-zero input); rivc counts layer 1's
  dense MACs once (its input is a constant current: one product, then a closed form).
- ``Effective_ACs``: the events of the spiking layers times their *non-zero* outgoing
  synapses; rivc's synaptic operations count every synapse an event reaches, zero weights
  included. Over the non-zero synapses rivc's count is the same number
  (:func:`rivc_counts`'s ``nonzero_synaptic_ops``).
- ``Dense``: T passes over every synapse (padded taps excluded); rivc's FPNN MACs are one pass
  (padded taps included).
- ``ActivationSparsity``: zero outputs of the hidden IF layers over all their outputs (every
  neuron, every step): ``1 − Σ spikes / (T · hidden neurons)``, rivc's count exactly.
- ``MembraneUpdates``: a membrane counts once per step in which its value changed (all in the
  first step); rivc's simulator updates every hidden membrane every step (T · neurons).
- ``Footprint``: bytes of the view's float32 parameters plus the snnTorch neurons' buffers
  (threshold, graded-spike factor, reset mechanism: 16 bytes a layer); rivc's count is the
  weights at their grid's bits (``⌈log2(2n+1)⌉``, 4 bits for the akd1000 profile's n = 7).
- ``ConnectionSparsity``: zero weights over all weights, rounded to 4 places by NeuroBench;
  rivc's count exactly.

The closed-loop score (:func:`closed_loop_score`) is NeuroBench's CartPole example's
``RewardScore`` (``neurobench/metrics/workload/closed_loop_metrics.py`` on NeuroBench's
``2025_GC`` branch; not in the 2.3.0 release): over the episodes, the mean return, its
(population) standard deviation and the *risk*, the mean of the lowest 5 % of returns
(``int(0.05·n)`` episodes, so at least 20). neurobench 2.3.0 has no closed-loop metric to call;
rivc computes it with that definition.
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from rivc.extras import MissingExtra, require
from rivc.runtime.snn import SNN, SNNLayer

if TYPE_CHECKING:
    from collections.abc import Sequence

PURPOSE = "NeuroBench's metrics (rivc deploy report, rivc train --neurobench)"

BATCH = 16
"""Observations per NeuroBench batch: its hooks keep every layer's input of every timestep of
a batch until the metrics have read them."""

NOTES = {
    "Effective_MACs": "layer 1 counted every timestep (T ×) and only its non-zero products; "
                      "rivc counts layer 1's dense MACs once (a constant current)",
    "Effective_ACs": "events × non-zero outgoing synapses; rivc counts every synapse an "
                     "event reaches (zero weights included)",
    "Dense": "T passes over every synapse, padded taps excluded; rivc's FPNN MACs are one "
             "pass",
    "ActivationSparsity": "zero outputs of the hidden IF layers over all (every step): the "
                          "same definition",
    "MembraneUpdates": "a membrane counts in a step only when its value changed; rivc's "
                       "simulator updates every hidden membrane every step",
    "Footprint": "float32 parameters and snnTorch's neuron buffers (16 B a layer); rivc: the "
                 "weights at their grid's bits",
    "ConnectionSparsity": "zero weights over all weights (NeuroBench rounds to 4 places): the "
                          "same definition",
}
"""One line per NeuroBench metric: how its definition relates to rivc's count beside it."""


def _packages():
    """neurobench and snnTorch (and tqdm, which its Benchmark imports), or a
    :class:`MissingExtra` that also says how to install them beside this torch."""
    try:
        nb = require("neurobench", "neurobench", purpose=PURPOSE)
        snntorch = require("snntorch", "neurobench", purpose=PURPOSE)
        require("tqdm", "neurobench", purpose=PURPOSE)
    except MissingExtra as err:
        raise MissingExtra(f"{err} (to keep this torch: pip install --no-deps neurobench "
                           "snntorch tqdm, docs/deploy.md)") from None
    return nb, snntorch


@functools.cache
def _if_neurons_class():
    """:class:`IFNeurons`, built on first use (snnTorch is the extra's, imported lazily)."""
    _, snntorch = _packages()

    class IFNeurons(snntorch.SpikingNeuron):
        """rivc's IF rule as a snnTorch neuron: ``forward(current) -> (spikes, mem)``, the
        membrane float64; ``mem`` is a new tensor each step (NeuroBench's hooks keep them)."""

        def __init__(self, threshold: float, rule) -> None:
            super().__init__(threshold=threshold, reset_mechanism=rule.reset)
            # snnTorch lists every neuron for its init_hidden resets, which this one does not use
            snntorch.SpikingNeuron.instances.remove(self)
            self.theta = float(threshold)
            self.strict, self.v0 = rule.strict, float(rule.v0)
            self.subtract = rule.reset == "subtract"
            self.mem = None

        def reset_mem(self) -> None:
            self.mem = None

        def forward(self, current: Tensor) -> tuple[Tensor, Tensor]:
            i = current.to(torch.float64)
            v = (torch.full_like(i, self.v0 * self.theta) if self.mem is None else self.mem) + i
            s = (v > self.theta) if self.strict else (v >= self.theta)
            s = s.to(torch.float64)
            v = v - self.theta * s if self.subtract else v * (1.0 - s)
            self.mem = v
            return s.to(torch.float32), v

    return IFNeurons


def _layer_module(layer: SNNLayer, weight: Tensor) -> torch.nn.Module:
    w = weight.to(torch.float32)
    if layer.kind == "conv":
        m = torch.nn.Conv2d(w.shape[1], w.shape[0], w.shape[2], stride=layer.stride,
                            padding=layer.padding, bias=False)
    else:
        m = torch.nn.Linear(w.shape[1], w.shape[0], bias=False)
    with torch.no_grad():
        m.weight.copy_(w)
    m.weight.requires_grad_(False)
    return m


class SNNView(torch.nn.Module):
    """θs as a torch network for NeuroBench: ``layers`` (``nn.Linear`` / ``nn.Conv2d``),
    ``neurons`` (one :class:`IFNeurons` per hidden layer); ``forward(x)`` is one timestep on
    the prepared observation ``x`` and returns ``(readout, last hidden membrane)``, as an
    snnTorch network does for :class:`neurobench.models.SNNTorchModel`."""

    def __init__(self, snn: SNN) -> None:
        super().__init__()
        IFNeurons = _if_neurons_class()
        first, hidden, out = snn.layers[0], snn.layers[1:-1], snn.layers[-1]
        weights = ([first.weight / first.grid] + [snn.sigma * la.weight for la in hidden]
                   + [(snn.sigma / out.grid) * out.weight])
        self.layers = torch.nn.ModuleList(_layer_module(la, w)
                                          for la, w in zip(snn.layers, weights))
        self.neurons = torch.nn.ModuleList(IFNeurons(th, snn.neuron) for th in snn.thresholds)
        self.timesteps = snn.timesteps

    def reset(self) -> None:
        for n in self.neurons:
            n.reset_mem()

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        s, mem = x, None
        for layer, neuron in zip(self.layers, self.neurons):
            if isinstance(layer, torch.nn.Linear) and s.dim() > 2:
                s = s.flatten(1)
            s, mem = neuron(layer(s))
        if s.dim() > 2:
            s = s.flatten(1)
        return self.layers[-1](s), mem


def snn_view(snn: SNN) -> SNNView:
    """θs as a NeuroBench-readable torch network (see the module docstring)."""
    if not isinstance(snn, SNN):
        raise ValueError(f"NeuroBench's metrics need an SNN (rivc-snn) policy, got "
                         f"{type(snn).__name__}")
    return SNNView(snn)


def _steps(snn: SNN):
    """NeuroBench preprocessor: the observations prepared as layer 1 reads them, repeated over
    the T timesteps (``[N, T, ...]``)."""
    def pre(data):
        x = snn.inputs.prepare(torch.as_tensor(data[0]))
        return x.unsqueeze(1).expand(-1, snn.timesteps, *x.shape[1:]), data[1]
    return pre


def _decode(preds: Tensor) -> Tensor:
    """NeuroBench postprocessor: ``P_s``, the readout averaged over the timesteps."""
    return preds.mean(1)


def _spike_check(snn: SNN):
    """A NeuroBench workload metric (a class, as its manager wants) that compares the spikes
    its hooks recorded with rivc's simulator on the same observations: ``compute()`` gives
    ``{"checked", "differ", "p_max_diff"}``."""
    _packages()
    from neurobench.metrics.abstract.workload_metric import AccumulatedMetric

    class RivcSpikeCheck(AccumulatedMetric):
        def __init__(self) -> None:
            super().__init__(requires_hooks=True)
            self.reset()

        def reset(self) -> None:
            self.checked, self.differ, self.p_diff = 0, 0, 0.0

        def __call__(self, model, preds, data):
            obs = torch.as_tensor(data[0])
            sim = snn.spike_counts(obs)
            hooks = model.activation_hooks
            same = torch.ones(len(obs), dtype=torch.bool)
            if len(hooks) != len(sim):
                same[:] = False
            for hook, want in zip(hooks, sim):
                got = torch.stack(hook.activation_outputs).sum(0).reshape(want.shape)
                same &= (got == want).flatten(1).all(1)
            self.checked += len(obs)
            self.differ += int((~same).sum())
            self.p_diff = max(self.p_diff, float((preds - snn(obs)).abs().max()))
            return self.compute()

        def compute(self):
            return {"checked": self.checked, "differ": self.differ, "p_max_diff": self.p_diff}

    return RivcSpikeCheck


def neurobench_metrics(snn: SNN, obs: Tensor, *, batch: int = BATCH) -> dict:
    """NeuroBench's ``Footprint``, ``ConnectionSparsity``, ``ActivationSparsity``,
    ``SynapticOperations`` (``Effective_MACs``, ``Effective_ACs``, ``Dense``, per observation)
    and ``MembraneUpdates`` (per observation) of ``snn`` on the observations ``obs[N, ...]``,
    from ``neurobench.benchmarks.Benchmark`` on :func:`snn_view`; raises when the view's spikes
    are not rivc's or a NeuroBench metric failed."""
    _packages()
    from neurobench.benchmarks import Benchmark
    from neurobench.metrics.static import ConnectionSparsity, Footprint
    from neurobench.metrics.workload import (
        ActivationSparsity,
        MembraneUpdates,
        SynapticOperations,
    )
    from neurobench.models import SNNTorchModel

    obs = torch.as_tensor(obs)
    data = torch.utils.data.TensorDataset(obs, torch.zeros(len(obs)))
    loader = torch.utils.data.DataLoader(data, batch_size=batch, shuffle=False)
    check = _spike_check(snn)
    model = SNNTorchModel(snn_view(snn))
    bench = Benchmark(model, loader, [_steps(snn)], [_decode],
                      [[Footprint, ConnectionSparsity],
                       [ActivationSparsity, SynapticOperations, MembraneUpdates, check]])
    said = io.StringIO()
    with torch.no_grad(), contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
        results = bench.run(quiet=False)
    bench.workload_metric_manager.cleanup_hooks(model)
    errors = [line for line in said.getvalue().splitlines() if line.startswith("Error running")]
    if errors:
        raise RuntimeError(f"NeuroBench: {errors[0]}")
    checked = results.pop("RivcSpikeCheck")
    if checked["checked"] != len(obs) or checked["differ"]:
        raise RuntimeError(f"the NeuroBench view's spikes differ from rivc's simulator on "
                           f"{checked['differ']} of {len(obs)} observations")
    if checked["p_max_diff"] > 1e-4 * max(1.0, float(snn(obs[:batch]).abs().max())):
        raise RuntimeError(f"the NeuroBench view's P_s differs from rivc's by "
                           f"{checked['p_max_diff']:.3g}")
    import neurobench

    ops = results.pop("SynapticOperations")
    return {"version": neurobench.__version__, "states": len(obs), "timesteps": snn.timesteps,
            "Footprint": int(results["Footprint"]),
            "ConnectionSparsity": float(results["ConnectionSparsity"]),
            "ActivationSparsity": float(results["ActivationSparsity"]),
            "Effective_MACs": float(ops["Effective_MACs"]),
            "Effective_ACs": float(ops["Effective_ACs"]),
            "Dense": float(ops["Dense"]),
            "MembraneUpdates": float(results["MembraneUpdates"])}


ITERATION_KEYS = {"ActivationSparsity": "nb_activation_sparsity",
                  "Effective_ACs": "nb_effective_acs", "Effective_MACs": "nb_effective_macs",
                  "MembraneUpdates": "nb_membrane_updates", "Footprint": "nb_footprint",
                  "ConnectionSparsity": "nb_connection_sparsity"}
"""NeuroBench metric → its key in a run's metrics row (``rivc train --neurobench N``)."""

ITERATION_STATES = 256
"""At most this many of an iteration's collected states are measured (evenly spaced)."""


def check_available() -> None:
    """Raise :class:`MissingExtra` now, before a run starts, when the extra is missing."""
    _packages()


def iteration_metrics(snn, states, *, limit: int = ITERATION_STATES) -> dict:
    """NeuroBench's metrics of the iteration's θs on (up to ``limit``, evenly spaced) states it
    collected, under the metrics-row keys of :data:`ITERATION_KEYS` (per observation, as in
    :func:`neurobench_metrics`); every key ``None`` for a policy that is not a converted SNN
    (R-STDP's net)."""
    if not isinstance(snn, SNN) or len(states) == 0:
        return dict.fromkeys(ITERATION_KEYS.values())
    obs = torch.as_tensor(states)
    if len(obs) > limit:
        obs = obs[torch.linspace(0, len(obs) - 1, limit).round().long()]
    m = neurobench_metrics(snn, obs)
    return {key: m[name] for name, key in ITERATION_KEYS.items()}


def _neurons(snn: SNN, obs: Tensor) -> list[int]:
    """Hidden neurons of each layer (per observation)."""
    return [c[0].numel() for c in snn.spike_counts(obs[:1])]


def grid_bits(layer: SNNLayer, bound: int | None = None) -> int:
    """Bits of one weight of ``layer``: ``⌈log2(2n+1)⌉`` for integers in ``[−n, n]``, 32 for
    float weights. ``n`` is a QNN layer's grid, or ``bound``: the chip's range ``m`` of a
    post-quantized layer, whose grid is its scale (:mod:`rivc.learn.ptq`)."""
    if layer.grid == 1 and not torch.equal(layer.weight, layer.weight.round()):
        return 32
    top = int(layer.weight.abs().max())
    n = max(bound, top) if bound is not None else max(int(layer.grid), top)
    return math.ceil(math.log2(2 * n + 1))


def _weight_bits(snn: SNN) -> list[int]:
    ranges = snn.meta.get("weight_range") if snn.meta.get("post_quantized") else None
    if not isinstance(ranges, list) or len(ranges) != len(snn.layers):
        ranges = [None] * len(snn.layers)
    return [grid_bits(la, b if isinstance(b, int) else None) for la, b in zip(snn.layers, ranges)]


def _nonzero_ops(layer: SNNLayer, counts: Tensor) -> Tensor:
    """Σ events × non-zero outgoing synapses into ``layer``, per observation."""
    mask = (layer.weight != 0).to(torch.float64)
    c = counts.to(torch.float64)
    if layer.kind == "conv":
        return F.conv2d(c, mask, stride=layer.stride, padding=layer.padding).flatten(1).sum(1)
    return F.linear(c.flatten(1), mask).sum(1)


def rivc_counts(snn: SNN, obs: Tensor) -> dict:
    """rivc's own counts beside NeuroBench's, per observation, from the simulation:
    layer 1's dense MACs (once) and its non-zero products over the T steps, the synaptic
    operations over every and over the non-zero synapses, the FPNN's MACs, activation
    sparsity, membrane updates (T · hidden neurons), weights at their grid's bits (bytes)
    and the share of zero weights."""
    from rivc.learn.costs import macs, snn_ops

    obs = torch.as_tensor(obs)
    counts = snn.spike_counts(obs)
    ops = snn_ops(snn, obs)
    x = snn.inputs.prepare(obs)
    first = snn.layers[0]
    nz_first = _nonzero_ops(first, (x != 0).to(torch.float64)) * snn.timesteps
    nz = sum(_nonzero_ops(la, c) for la, c in zip(snn.layers[1:], counts))
    neurons = _neurons(snn, obs)
    spikes = sum(float(c.sum()) for c in counts)
    weights = sum(la.weight.numel() for la in snn.layers)
    zeros = sum(int((la.weight == 0).sum()) for la in snn.layers)
    return {"input_macs": ops["input_macs"], "input_nonzero_products": float(nz_first.mean()),
            "synaptic_ops": ops["synaptic_ops"], "nonzero_synaptic_ops": float(nz.mean()),
            "fpnn_macs": macs(snn, tuple(obs.shape[1:])),
            "activation_sparsity": 1.0 - spikes / (len(obs) * snn.timesteps * sum(neurons)),
            "membrane_updates": snn.timesteps * sum(neurons),
            "weight_bytes": sum(la.weight.numel() * b
                                for la, b in zip(snn.layers, _weight_bits(snn))) / 8,
            "weight_bits": _weight_bits(snn),
            "connection_sparsity": zeros / weights}


SCORE_SOURCE = ("NeuroBench's CartPole example, RewardScore (neurobench/metrics/workload/"
                "closed_loop_metrics.py, branch 2025_GC; not in neurobench 2.3.0): mean, "
                "population std and risk = mean of the lowest 5 % of episode returns")


def closed_loop_score(returns: Sequence[float]) -> dict:
    """NeuroBench's CartPole example's ``RewardScore`` of episode returns: ``avg`` (mean),
    ``std`` (population), ``risk`` (mean of the lowest ``int(0.05·n)`` returns; ``None`` with
    fewer than 20 episodes, where that is none), and ``episodes``."""
    r = sorted(float(v) for v in returns)
    if not r:
        raise ValueError("a closed-loop score needs at least one episode")
    n = len(r)
    avg = sum(r) / n
    std = math.sqrt(sum((v - avg) ** 2 for v in r) / n)
    low = r[: int(n * 0.05)]
    return {"episodes": n, "avg": avg, "std": std,
            "risk": sum(low) / len(low) if low else None}


def comparison_rows(nb: dict, own: dict) -> list[dict]:
    """The report's rows: NeuroBench's value, rivc's beside it, and the note between them."""
    T = nb["timesteps"]
    rows = [
        ("Effective_MACs", nb["Effective_MACs"],
         f"{own['input_macs']:,} MACs once; T × non-zero products = "
         f"{own['input_nonzero_products']:,.0f}"),
        ("Effective_ACs", nb["Effective_ACs"],
         f"{own['synaptic_ops']:,.0f} synaptic ops; over non-zero synapses "
         f"{own['nonzero_synaptic_ops']:,.0f}"),
        ("Dense", nb["Dense"], f"{own['fpnn_macs']:,} FPNN MACs (T = {T} passes: "
                               f"{T * own['fpnn_macs']:,})"),
        ("ActivationSparsity", nb["ActivationSparsity"], f"{own['activation_sparsity']:.4f}"),
        ("MembraneUpdates", nb["MembraneUpdates"],
         f"{own['membrane_updates']:,} (T × hidden neurons)"),
        ("Footprint", nb["Footprint"],
         f"{own['weight_bytes']:,.0f} B at {'/'.join(map(str, own['weight_bits']))}-bit "
         "weights"),
        ("ConnectionSparsity", nb["ConnectionSparsity"], f"{own['connection_sparsity']:.4f}"),
    ]
    return [{"metric": m, "neurobench": v, "rivc": r, "note": NOTES[m]} for m, v, r in rows]
