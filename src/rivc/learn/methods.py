"""The methods of the paper's comparison as data (docs/method.md §7).

A method only decides *what is trained, with which target, how it is converted and who
samples*; the loop, the SNN simulator and the outputs are the same for all of them.

| method         | trained    | activation     | target       | conversion          | samples |
|----------------|------------|----------------|--------------|---------------------|---------|
| rivc           | k-bit QNN  | ReLU^q         | CVI, α       | QNN grid mapping    | SNN     |
| rivc-no-gio    | k-bit QNN  | ReLU^q         | CVI, α = 0   | QNN grid mapping    | SNN     |
| rivc-no-quant  | fp32       | σ·clip(x,0,1)  | CVI, α       | float weights       | SNN     |
| drl2snn        | fp32       | ReLU           | DQN max      | max-act. normalized | SNN     |
| fpnn-cvi       | fp32 + b₁  | ReLU           | CVI, α       | max-act. normalized | FPNN    |
| r-stdp         | SNN itself | IF             | R-STDP       | none                | SNN     |

b₁: FPNN-CVI's first layer has a bias, as a constant input (see ``Method.input_bias``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    name: str
    quantized: bool
    """Train a k-bit QNN (weights Q(θf)); otherwise fp32 weights (k = 32)."""
    activation: str
    """``relu_q`` (ReLU^q; σ·clip for fp32) or ``relu`` (max(0, x))."""
    target: str
    """``cvi`` (docs/method.md §3) or ``dqn`` (``r + γ·max_a' Q(s', a')``)."""
    gio: bool
    """Use the config's α (gap-increasing operator); ``False`` forces α = 0."""
    conversion: str
    """``qnn``: the QNN's own grid (``rivc.learn.convert``); ``normalize``: data-based
    max-activation normalization of an fp32 ReLU net (``rivc.learn.normalize``)."""
    sampler: str
    """``snn``: the converted SNN collects the samples; ``fpnn``: the fp32 net itself."""
    description: str
    learner: str = "gradient"
    """``gradient`` (backpropagation on θf) or ``rstdp`` (the SNN's weights, no backprop)."""
    input_bias: bool = False
    """The network reads one more input fixed at 1, i.e. its first layer has a bias
    (:func:`rivc.runtime.inputs.append_constant_input`; converts to the SNN exactly). FPNN-CVI
    (the ordinary-network upper bound) and DRL2SNN (an ordinary DQN converted to an SNN, as in
    the paper); ``drl2snn-nobias`` keeps the bias-free variant. A bias-free plain-ReLU net is
    positively homogeneous,
    ``P(c·s) = c·P(s)`` for c > 0, so it cannot give the upright CartPole states near s = 0
    a value of ~30 and the states at the failure bounds ~1; with ReLU^q's clip (and the
    quantized methods) the saturation breaks the homogeneity, with plain ReLU nothing does."""


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("rivc", True, "relu_q", "cvi", True, "qnn", "snn",
               "RIVC: k-bit QNN, CVI with the gap-increasing operator, SNN samples"),
        Method("rivc-no-gio", True, "relu_q", "cvi", False, "qnn", "snn",
               "RIVC without GIO: α = 0 (soft value iteration with mellowmax)"),
        Method("rivc-no-quant", False, "relu_q", "cvi", True, "qnn", "snn",
               "RIVC without quantization: fp32 weights and σ·clip activation"),
        Method("drl2snn", False, "relu", "dqn", True, "normalize", "snn",
               "DRL2SNN: an ordinary fp32 ReLU DQN (first-layer bias), max-activation "
               "normalized SNN every iteration", input_bias=True),
        Method("drl2snn-nobias", False, "relu", "dqn", True, "normalize", "snn",
               "DRL2SNN bias-free: the same, without the first-layer bias (a positively "
               "homogeneous net; rivc's DRL2SNN before version 0.3)"),
        Method("fpnn-cvi", False, "relu", "cvi", True, "normalize", "fpnn",
               "FPNN-CVI (upper bound): fp32 CVI with a first-layer bias, the FPNN samples",
               input_bias=True),
        Method("r-stdp", False, "none", "rstdp", False, "none", "snn",
               "R-STDP: the SNN trained directly by reward-modulated STDP (rivc.learn.rstdp)",
               learner="rstdp"),
    )
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {sorted(METHODS)}") from None
